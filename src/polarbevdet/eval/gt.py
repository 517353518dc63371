"""Ground truth and ego positions of the evaluated samples, from the tables (spec §2, §4.1).

GT boxes come from `polarbevdet.data.nuscenes.annotations.load_annotations` (category mapping, attributes, the
devkit's velocity rule, table order); here they are flattened into one `BoxArrays` in sample order, with
`num_pts = num_lidar_pts + num_radar_pts` and score -1, plus the bicycle racks of each sample. A GT box with a
size <= 0 is a one-line error naming its token (the devkit refuses it too).

Ego position: the ego pose of each sample's key-frame LIDAR_TOP `sample_data` (the devkit's
`sample['data']['LIDAR_TOP']`: of several key-frame records of one channel the last in table order wins); its
rotation too where `--eval-fov` needs the key ego frame (`lidar_ego_poses`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from polarbevdet.data.nuscenes.annotations import load_annotations_flat
from polarbevdet.data.classes import ATTRIBUTES, CLASS_INDEX, LIDAR_CHANNEL
from polarbevdet.data.nuscenes.tables import NuScenesTables
from polarbevdet.errors import UserError
from polarbevdet.eval.boxes import NO_ATTRIBUTE, BoxArrays

_ATTR_INDEX = {name: i for i, name in enumerate(ATTRIBUTES)}
_ATTR_INDEX[""] = NO_ATTRIBUTE


@dataclass
class Racks:
    """Bicycle racks of the evaluated samples (all of them, unfiltered)."""

    sample: np.ndarray  # R int64
    translation: np.ndarray  # R, 3
    size: np.ndarray  # R, 3  w, l, h
    rotation: np.ndarray  # R, 4


def load_ground_truth(tables: NuScenesTables, sample_tokens: Sequence[str]) -> tuple[BoxArrays, Racks]:
    """GT boxes (10 classes) and bicycle racks of `sample_tokens`; `sample` indexes `sample_tokens`."""
    if len(set(sample_tokens)) != len(sample_tokens):
        raise ValueError("sample_tokens must be unique")
    a = load_annotations_flat(tables, sample_tokens)
    n = len(a.tokens)
    bad = ~np.all(np.asarray(a.size_wlh, dtype=np.float64) > 0, axis=1) if n else np.zeros(0, dtype=bool)
    if bad.any():  # the devkit refuses such GT too ("sample_annotation sizes must be >0"); its scale IoU divides by it
        i = int(np.flatnonzero(bad)[0])
        raise UserError(f"sample_annotation {a.tokens[i]}: size {[float(x) for x in a.size_wlh[i]]} (w, l, h): every "
                        f"size must be > 0 ({int(bad.sum())} such box(es) among the evaluated samples)")
    gt = BoxArrays(
        sample=a.sample,
        label=np.fromiter(map(CLASS_INDEX.__getitem__, a.detection_names), dtype=np.int64, count=n),
        translation=a.translation, size=a.size_wlh, rotation=a.rotation, velocity=a.velocity,
        attribute=np.fromiter(map(_ATTR_INDEX.__getitem__, a.attribute_names), dtype=np.int64, count=n),
        score=np.full(n, -1.0), num_pts=a.num_lidar_pts + a.num_radar_pts,
    )
    return gt, Racks(a.rack_sample, a.rack_translation, a.rack_size_wlh, a.rack_rotation)


def lidar_ego_translations(tables: NuScenesTables, sample_tokens: Sequence[str]) -> np.ndarray:
    """Global ego position at each sample's key-frame LIDAR_TOP. Shape S, 3."""
    return lidar_ego_poses(tables, sample_tokens, rotation=False)[0]


def lidar_ego_poses(tables: NuScenesTables, sample_tokens: Sequence[str], *, rotation: bool = True
                    ) -> tuple[np.ndarray, np.ndarray | None]:
    """Global ego pose at each sample's key-frame LIDAR_TOP: translation (S, 3) and, with `rotation`, the
    quaternion (S, 4) (w, x, y, z; `--eval-fov` needs the heading), else None."""
    want = {t: i for i, t in enumerate(sample_tokens)}
    channel_of_cs: dict[str, str] = {}
    sensors = {tables.field("sensor", s, "token"): s for s in tables.table("sensor")}
    for cs in tables.table("calibrated_sensor"):
        stok = tables.field("calibrated_sensor", cs, "sensor_token")
        sensor = sensors.get(stok) if isinstance(stok, str) else None
        if sensor is None:
            tables.follow("calibrated_sensor", cs, "sensor_token", "sensor")
        channel_of_cs[cs["token"]] = tables.field("sensor", sensor, "channel")
    lidar_sd: list[dict | None] = [None] * len(sample_tokens)
    for sd in tables.table("sample_data"):
        try:
            if not sd["is_key_frame"]:
                continue
            s = want.get(sd["sample_token"])
        except (KeyError, TypeError):
            missing = "is_key_frame" if "is_key_frame" not in sd else "sample_token"
            raise UserError(f"table sample_data: record {sd.get('token', '?')} has no field '{missing}'") from None
        if s is None:
            continue
        cs_tok = tables.field("sample_data", sd, "calibrated_sensor_token")
        channel = channel_of_cs.get(cs_tok) if isinstance(cs_tok, str) else None
        if channel is None:
            tables.follow("sample_data", sd, "calibrated_sensor_token", "calibrated_sensor")
        if channel == LIDAR_CHANNEL:
            lidar_sd[s] = sd  # the last key frame of the channel wins, as in the devkit's reverse index
    out = np.empty((len(sample_tokens), 3), dtype=np.float64)
    quat = np.empty((len(sample_tokens), 4), dtype=np.float64) if rotation else None
    for s, sd in enumerate(lidar_sd):
        if sd is None:
            raise UserError(f"table sample_data: sample {sample_tokens[s]} has no key-frame {LIDAR_CHANNEL} record "
                            "(needed for the ego position of the range filter)")
        pose = tables.follow("sample_data", sd, "ego_pose_token", "ego_pose")
        t = tables.field("ego_pose", pose, "translation")
        if not (isinstance(t, list) and len(t) == 3 and all(isinstance(x, (int, float)) for x in t)):
            raise UserError(f"table ego_pose: record {pose.get('token', '?')} field 'translation' = {t!r}: "
                            "expected 3 numbers")
        out[s] = t
        if quat is not None:
            q = tables.field("ego_pose", pose, "rotation")
            if not (isinstance(q, list) and len(q) == 4 and all(isinstance(x, (int, float)) for x in q)):
                raise UserError(f"table ego_pose: record {pose.get('token', '?')} field 'rotation' = {q!r}: "
                                "expected 4 numbers (w, x, y, z)")
            quat[s] = q
    return out, quat

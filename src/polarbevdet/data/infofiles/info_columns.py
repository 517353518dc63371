"""Sample records as columns: the in-memory form of an info file (layout: docs/info_format.md).

`InfoColumns` holds the arrays of the info format (per sample `S`, per camera slot `S, N` for the N cameras of
the rig `camera_channels`, per GT box `M` grouped by `box_offsets`; strings as fixed-width UTF-8 bytes or codes
into a vocabulary) and is what
`samples.load_sample_columns` builds, `prepare-data` subsets per split, `infos.save_infos` writes and
`infos.load_infos` maps back. `RecordBuilder` turns rows into `SampleRecord`s (for `load_samples` and
`InfoSet[i]`); `columns_from_records` goes the other way, for records built elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import chain
from typing import Any, Sequence

import numpy as np

from polarbevdet.data.classes import CAMERA_CHANNELS, CLASS_INDEX
from polarbevdet.data.infofiles.records import CameraRecord, GTBoxes, LidarRecord, SampleRecord
from polarbevdet.errors import UserError

_NC = "N"  # in a trailing shape: the number of cameras of the rig (`camera_channels`)

# name -> (leading axis, dtype kind, trailing shape); leading axis S (per sample), S+1, or M (per box); "N" in a
# trailing shape is the rig's number of cameras (`trailing_shape`).
SCHEMA: dict[str, tuple[str, str, tuple[int | str, ...]]] = {
    "sample_token": ("S", "S", ()), "scene_token": ("S", "S", ()), "scene_name": ("S", "S", ()),
    "timestamp": ("S", "i8", ()), "prev": ("S", "S", ()), "next": ("S", "S", ()),
    "lidar_path": ("S", "S", ()), "lidar_timestamp": ("S", "i8", ()), "lidar_sd_token": ("S", "S", ()),
    "ego_T_lidar": ("S", "f8", (4, 4)), "global_T_ego": ("S", "f8", (4, 4)),
    "cam_present": ("S", "?", (_NC,)), "cam_path": ("S", "S", (_NC,)), "cam_timestamp": ("S", "i8", (_NC,)),
    "cam_intrinsics": ("S", "f8", (_NC, 3, 3)), "cam_ego_T_cam": ("S", "f8", (_NC, 4, 4)),
    "cam_global_T_ego": ("S", "f8", (_NC, 4, 4)), "cam_width": ("S", "i4", (_NC,)),
    "cam_height": ("S", "i4", (_NC,)), "cam_sd_token": ("S", "S", (_NC,)),
    "box_offsets": ("S+1", "i8", ()),
    "box_center_ego": ("M", "f8", (3,)), "box_size_lwh": ("M", "f8", (3,)), "box_yaw_ego": ("M", "f8", ()),
    "box_velocity_ego": ("M", "f8", (2,)), "box_center_global": ("M", "f8", (3,)),
    "box_rotation_global": ("M", "f8", (4,)), "box_velocity_global": ("M", "f8", (2,)),
    "box_label": ("M", "i2", ()), "box_attribute": ("M", "i2", ()), "box_num_lidar_pts": ("M", "i4", ()),
    "box_num_radar_pts": ("M", "i4", ()), "box_visibility": ("M", "i2", ()),
    "box_instance_token": ("M", "S", ()), "box_token": ("M", "S", ()),
}


def trailing_shape(tail: tuple[int | str, ...], cameras: int) -> tuple[int, ...]:
    """A `SCHEMA` trailing shape with "N" replaced by the rig's number of cameras."""
    return tuple(cameras if d == _NC else int(d) for d in tail)


@dataclass
class InfoColumns:
    """The arrays of `SCHEMA`, the vocabularies of the coded string columns ({"attribute", "visibility"}) and the
    rig: the camera channel of each camera slot (the `cam_*` columns' axis N)."""

    arrays: dict[str, np.ndarray]
    vocab: dict[str, list[str]]
    camera_channels: tuple[str, ...] = CAMERA_CHANNELS

    @property
    def num_samples(self) -> int:
        return int(self.arrays["box_offsets"].shape[0]) - 1

    @property
    def num_boxes(self) -> int:
        return int(self.arrays["box_offsets"][-1])

    def subset(self, rows: np.ndarray | Sequence[int]) -> "InfoColumns":
        """The samples `rows` (in that order) with their boxes; vocabularies kept."""
        rows = np.asarray(rows, dtype=np.int64)
        off = self.arrays["box_offsets"]
        lo, hi = off[rows], off[rows + 1]
        counts = hi - lo
        box_rows = np.repeat(lo - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) + np.arange(counts.sum())
        out: dict[str, np.ndarray] = {}
        for name, (axis, _, _) in SCHEMA.items():
            if axis == "S":
                out[name] = self.arrays[name][rows]
            elif axis == "M":
                out[name] = self.arrays[name][box_rows]
        out["box_offsets"] = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        return InfoColumns(out, {k: list(v) for k, v in self.vocab.items()}, tuple(self.camera_channels))


def bytes_array(strings: Sequence[str], shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Strings -> fixed-width UTF-8 bytes (numpy 'S'). Trailing NULs would not survive, so they are refused."""
    strings = list(strings)
    try:
        n_chars = sum(map(len, strings))
        arr = np.array(strings, dtype="S") if strings else np.zeros(0, dtype="S1")
        n_bytes = n_chars
    except (TypeError, UnicodeEncodeError):
        bad = next((s for s in strings if not isinstance(s, str)), None)
        if bad is not None:
            raise UserError(f"info file: {bad!r} is not storable (expected a string)") from None
        encoded = [s.encode("utf-8") for s in strings]
        n_bytes = sum(map(len, encoded))
        arr = np.array(encoded, dtype="S")
    if arr.ndim != 1 or int(np.char.str_len(arr).sum()) != n_bytes:  # a trailing NUL was dropped
        bad = next(s for s in strings if not isinstance(s, str) or s.endswith("\x00"))
        raise UserError(f"info file: {bad!r} is not storable (expected a string not ending with NUL)")
    return arr.reshape(shape) if shape is not None else arr


def trimmed_bytes(arr: np.ndarray) -> np.ndarray:
    """An 'S' array at the width `bytes_array` gives its strings (the longest one's, at least 1); the array itself
    when it has that width already."""
    return arr.astype(f"S{max(1, int(np.char.str_len(arr).max(initial=0)))}", copy=False)


def codes(values: Sequence[str]) -> tuple[np.ndarray, list[str]]:
    """(int16 codes, vocabulary in first-seen order) of a string column."""
    vocab = list(dict.fromkeys(values))
    index = {v: i for i, v in enumerate(vocab)}
    return np.fromiter(map(index.__getitem__, values), dtype=np.int16, count=len(values)), vocab


def decode(arr: np.ndarray) -> list[str]:
    """A bytes ('S') column -> its strings."""
    return list(map(bytes.decode, arr.reshape(-1).tolist()))


@dataclass
class CodedAnnotations:
    """The GT boxes of `FlatAnnotations` (no racks) with their strings coded as the info files store them:
    class indices, attribute / visibility codes into vocabularies in first-seen order, tokens as UTF-8 bytes."""

    sample: np.ndarray  # N int64  index into the requested samples (non-decreasing)
    label: np.ndarray  # N int16  index into DETECTION_CLASSES
    translation: np.ndarray  # N, 3
    size_wlh: np.ndarray  # N, 3
    rotation: np.ndarray  # N, 4
    velocity: np.ndarray  # N, 2
    attribute: np.ndarray  # N int16  index into attribute_vocab
    attribute_vocab: list[str]
    visibility: np.ndarray  # N int16  index into visibility_vocab
    visibility_vocab: list[str]
    num_lidar_pts: np.ndarray  # N int64
    num_radar_pts: np.ndarray  # N int64
    instance_token: np.ndarray  # N 'S'
    token: np.ndarray  # N 'S'

    @staticmethod
    def from_flat(fa: Any) -> "CodedAnnotations":
        """From `annotations.FlatAnnotations` (its racks are not part of the info files)."""
        attribute, attribute_vocab = codes(fa.attribute_names)
        visibility, visibility_vocab = codes(fa.visibility_tokens)
        return CodedAnnotations(
            sample=fa.sample, label=np.fromiter(map(CLASS_INDEX.__getitem__, fa.detection_names), dtype=np.int16,
                                                count=len(fa.detection_names)),
            translation=fa.translation, size_wlh=fa.size_wlh, rotation=fa.rotation, velocity=fa.velocity,
            attribute=attribute, attribute_vocab=attribute_vocab, visibility=visibility,
            visibility_vocab=visibility_vocab, num_lidar_pts=fa.num_lidar_pts, num_radar_pts=fa.num_radar_pts,
            instance_token=bytes_array(fa.instance_tokens), token=bytes_array(fa.tokens))


# -- records -> columns ---------------------------------------------------------------------------------------
def records_rig(samples: Sequence[SampleRecord]) -> tuple[str, ...]:
    """The camera slots of records built elsewhere: the channels they name, nuScenes cameras first in
    `CAMERA_CHANNELS` order (all six of them whenever every channel is a nuScenes one, as the info files always
    had), then other channels in the order they first appear."""
    names = list(dict.fromkeys(c.channel for r in samples for c in r.cameras))
    if all(ch in CAMERA_CHANNELS for ch in names):
        return CAMERA_CHANNELS
    return tuple([c for c in CAMERA_CHANNELS if c in names] + [c for c in names if c not in CAMERA_CHANNELS])


def columns_from_records(samples: Sequence[SampleRecord],
                         camera_channels: Sequence[str] | None = None) -> InfoColumns:
    """The columns of `SampleRecord`s built elsewhere (e.g. by hand in tests); `camera_channels`: the rig's slots
    (default `records_rig`)."""
    rig = tuple(camera_channels) if camera_channels is not None else records_rig(samples)
    slot_of = {ch: i for i, ch in enumerate(rig)}
    nc = len(rig)
    s = len(samples)
    a: dict[str, np.ndarray] = {}
    for name, get in (("sample_token", lambda r: r.token), ("scene_token", lambda r: r.scene_token),
                      ("scene_name", lambda r: r.scene_name), ("prev", lambda r: r.prev), ("next", lambda r: r.next),
                      ("lidar_path", lambda r: r.lidar.path), ("lidar_sd_token", lambda r: r.lidar.sample_data_token)):
        a[name] = bytes_array([get(r) for r in samples])
    a["timestamp"] = np.array([r.timestamp for r in samples], dtype=np.int64).reshape(s)
    a["lidar_timestamp"] = np.array([r.lidar.timestamp for r in samples], dtype=np.int64).reshape(s)
    a["ego_T_lidar"] = np.array([r.lidar.ego_T_lidar for r in samples], dtype=np.float64).reshape(s, 4, 4)
    a["global_T_ego"] = np.array([r.lidar.global_T_ego for r in samples], dtype=np.float64).reshape(s, 4, 4)

    cams = [(i, c) for i, r in enumerate(samples) for c in r.cameras]
    try:
        flat_idx = [i * nc + slot_of[c.channel] for i, c in cams]
    except KeyError as exc:
        raise ValueError(f"unknown camera channel {exc.args[0]!r}") from None
    idx = np.asarray(flat_idx, dtype=np.int64)
    if np.unique(idx).size != idx.size:
        raise ValueError("a sample lists the same camera channel twice")
    cam = [c for _, c in cams]
    a.update(scatter_cameras(
        s, idx, cameras=nc, paths=[c.image_path for c in cam], sd_tokens=[c.sample_data_token for c in cam],
        timestamps=np.array([c.timestamp for c in cam], dtype=np.int64),
        intrinsics=np.array([c.intrinsics for c in cam], dtype=np.float64).reshape(-1, 3, 3),
        ego_T_cam=np.array([c.ego_T_cam for c in cam], dtype=np.float64).reshape(-1, 4, 4),
        global_T_ego=np.array([c.global_T_ego for c in cam], dtype=np.float64).reshape(-1, 4, 4),
        width=np.array([c.width for c in cam], dtype=np.int32), height=np.array([c.height for c in cam], dtype=np.int32)))

    gts = [r.gt for r in samples]
    counts = np.array([len(g) for g in gts], dtype=np.int64)
    a["box_offsets"] = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def cat(name: str, tail: tuple[int, ...], dtype: str) -> np.ndarray:
        parts = [np.asarray(getattr(g, name)).reshape(-1, *tail) for g in gts]
        return np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros((0, *tail), dtype=dtype)

    for name, field, tail, dt in (("box_center_ego", "center_ego", (3,), "f8"), ("box_size_lwh", "size_lwh", (3,), "f8"),
                                  ("box_yaw_ego", "yaw_ego", (), "f8"), ("box_velocity_ego", "velocity_ego", (2,), "f8"),
                                  ("box_center_global", "center_global", (3,), "f8"),
                                  ("box_rotation_global", "rotation_global", (4,), "f8"),
                                  ("box_velocity_global", "velocity_global", (2,), "f8"), ("box_label", "labels", (), "i2"),
                                  ("box_num_lidar_pts", "num_lidar_pts", (), "i4"),
                                  ("box_num_radar_pts", "num_radar_pts", (), "i4")):
        a[name] = cat(field, tail, dt)
    flat = lambda name: list(chain.from_iterable(getattr(g, name) for g in gts))  # noqa: E731
    a["box_attribute"], vocab_attr = codes(flat("attributes"))
    a["box_visibility"], vocab_vis = codes(flat("visibility"))
    a["box_instance_token"] = bytes_array(flat("instance_tokens"))
    a["box_token"] = bytes_array(flat("annotation_tokens"))
    m = int(a["box_offsets"][-1])
    if any(len(a[k]) != m for k, (axis, _, _) in SCHEMA.items() if axis == "M"):
        raise ValueError("GT boxes: the per-box fields of a sample have different lengths")
    return InfoColumns(a, {"attribute": vocab_attr, "visibility": vocab_vis}, rig)


def scatter_cameras(s: int, slot: np.ndarray, *, cameras: int, paths: Sequence[str] | np.ndarray,
                    sd_tokens: Sequence[str] | np.ndarray, timestamps: np.ndarray, intrinsics: np.ndarray,
                    ego_T_cam: np.ndarray, global_T_ego: np.ndarray, width: np.ndarray,
                    height: np.ndarray) -> dict[str, np.ndarray]:
    """The `cam_*` columns (S, N, ...) of a rig of N = `cameras` cameras from K camera records at flat slots
    `slot` = sample * N + camera index; absent slots hold zeros, identity transforms and empty strings."""
    nc = int(cameras)

    def fill(values: np.ndarray, tail: tuple[int, ...], dtype, empty) -> np.ndarray:
        out = np.empty((s * nc, *tail), dtype=dtype)
        out[...] = empty
        out[slot] = values
        return out.reshape(s, nc, *tail)

    def strings(values: Sequence[str] | np.ndarray) -> np.ndarray:  # as bytes_array of all slots, "" where absent
        present = trimmed_bytes(values) if isinstance(values, np.ndarray) else bytes_array(values)
        out = np.zeros(s * nc, dtype=present.dtype)
        out[slot] = present
        return out.reshape(s, nc)

    present = np.zeros(s * nc, dtype=bool)
    present[slot] = True
    return {"cam_present": present.reshape(s, nc), "cam_timestamp": fill(timestamps, (), np.int64, 0),
            "cam_intrinsics": fill(intrinsics, (3, 3), np.float64, 0.0),
            "cam_ego_T_cam": fill(ego_T_cam, (4, 4), np.float64, np.eye(4)),
            "cam_global_T_ego": fill(global_T_ego, (4, 4), np.float64, np.eye(4)),
            "cam_width": fill(width, (), np.int32, 0), "cam_height": fill(height, (), np.int32, 0),
            "cam_path": strings(paths), "cam_sd_token": strings(sd_tokens)}


# -- columns -> records ---------------------------------------------------------------------------------------
class RecordBuilder:
    """`SampleRecord`s from info columns. `copy=True`: every record owns writable copies (`InfoSet[i]`);
    `copy=False`: arrays are read-only views into the columns (`load_samples`). `camera_channels`: the channel of
    each camera slot (the rig)."""

    def __init__(self, arrays: dict[str, np.ndarray], vocab: dict[str, list[str]], *, copy: bool,
                 camera_channels: Sequence[str] = CAMERA_CHANNELS) -> None:
        self.a, self.copy = arrays, copy
        self.channels = tuple(camera_channels)
        self.attr, self.vis = list(vocab["attribute"]), list(vocab["visibility"])
        self._strings: dict[str, list[str]] = {}

    def _f(self, x: np.ndarray, dtype=np.float64) -> np.ndarray:
        if self.copy:
            return np.array(x, dtype=dtype)
        out = x.astype(dtype, copy=False).view()
        out.flags.writeable = False
        return out

    def _str(self, name: str, lo: int, hi: int) -> list[str]:
        if name in self._strings:
            return self._strings[name][lo:hi]
        return decode(self.a[name][lo:hi])

    def prepare_all(self) -> "RecordBuilder":
        """Decode the string columns once (for building every record) and freeze the numeric ones."""
        for name in ("box_instance_token", "box_token", "sample_token", "scene_token", "scene_name", "prev", "next",
                     "lidar_path", "lidar_sd_token"):
            self._strings[name] = decode(self.a[name])
        if not self.copy:  # one dtype conversion for all records, then read-only views
            self.a = dict(self.a)
            for name, dt in (("box_label", np.int64), ("box_num_lidar_pts", np.int64),
                             ("box_num_radar_pts", np.int64)):
                self.a[name] = self.a[name].astype(dt)
            for v in self.a.values():
                v.flags.writeable = False
        return self

    def boxes(self, i: int) -> GTBoxes:
        a = self.a
        lo, hi = int(a["box_offsets"][i]), int(a["box_offsets"][i + 1])
        f = lambda name: self._f(a[name][lo:hi])  # noqa: E731
        g = lambda name: self._f(a[name][lo:hi], np.int64)  # noqa: E731
        return GTBoxes(
            center_ego=f("box_center_ego"), size_lwh=f("box_size_lwh"), yaw_ego=f("box_yaw_ego"),
            velocity_ego=f("box_velocity_ego"), center_global=f("box_center_global"),
            rotation_global=f("box_rotation_global"), velocity_global=f("box_velocity_global"),
            labels=g("box_label"), attributes=[self.attr[c] for c in a["box_attribute"][lo:hi].tolist()],
            num_lidar_pts=g("box_num_lidar_pts"), num_radar_pts=g("box_num_radar_pts"),
            visibility=[self.vis[c] for c in a["box_visibility"][lo:hi].tolist()],
            instance_tokens=self._str("box_instance_token", lo, hi), annotation_tokens=self._str("box_token", lo, hi),
        )

    def record(self, i: int) -> SampleRecord:
        a = self.a
        s = lambda name: self._str(name, i, i + 1)[0]  # noqa: E731
        cams = []
        for j in np.flatnonzero(a["cam_present"][i]).tolist():
            cams.append(CameraRecord(
                channel=self.channels[j], image_path=a["cam_path"][i, j].decode("utf-8"),
                timestamp=int(a["cam_timestamp"][i, j]), intrinsics=self._f(a["cam_intrinsics"][i, j]),
                ego_T_cam=self._f(a["cam_ego_T_cam"][i, j]), global_T_ego=self._f(a["cam_global_T_ego"][i, j]),
                width=int(a["cam_width"][i, j]), height=int(a["cam_height"][i, j]),
                sample_data_token=a["cam_sd_token"][i, j].decode("utf-8")))
        lidar = LidarRecord(path=s("lidar_path"), timestamp=int(a["lidar_timestamp"][i]),
                            ego_T_lidar=self._f(a["ego_T_lidar"][i]), global_T_ego=self._f(a["global_T_ego"][i]),
                            sample_data_token=s("lidar_sd_token"))
        return SampleRecord(token=s("sample_token"), scene_token=s("scene_token"), scene_name=s("scene_name"),
                            timestamp=int(a["timestamp"][i]), prev=s("prev"), next=s("next"), lidar=lidar,
                            cameras=cams, gt=self.boxes(i))

    def all(self) -> list[SampleRecord]:
        self.prepare_all()
        return [self.record(i) for i in range(int(self.a["box_offsets"].shape[0]) - 1)]

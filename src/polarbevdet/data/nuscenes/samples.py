"""nuScenes tables -> one `SampleRecord` per key frame (self-contained; no nuscenes-devkit at run time).

For each key-frame sample of the chosen scenes (sample-table order):
- the key-frame `sample_data` of LIDAR_TOP and of the rig's N cameras (`selection.camera_rig`: the camera
  channels of table sensor, or a chosen list; `selection.KeyFrames`: the devkit's
  `sample['data']`: the key-frame record of each channel; if a channel has several, the last in table order);
- the calibration (`calibrated_sensor`: sensor -> ego, intrinsics) and the ego pose of *each* record at
  its own timestamp (`ego_pose`), as `nusc.get_sample_data` uses them;
- the GT of the 10 detection classes from `polarbevdet.data.nuscenes.annotations` (the one implementation of the
  category mapping, attributes and the devkit velocity rule, shared with the metric), moved into the key
  frame's ego frame: centre `R^T (c - t)`, yaw of the box's +x axis in ego, velocity rotated by `R^T`
  (as mmdetection3d's converter and the devkit's `Box.rotate` do).

Everything per record is gathered in one pass over each table, then converted with vectorised numpy
(quaternions -> matrices for all poses and boxes at once) into the info columns (`load_sample_columns`,
`polarbevdet.data.infofiles.info_columns`), which `prepare-data` writes as they are; `load_samples` builds the records as
read-only views into them.
File names are checked lexically (`tables.check_relative_name`) and, with `check_files`, for existence.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from polarbevdet.data.nuscenes.annotations import load_annotations_flat

if TYPE_CHECKING:  # the columnar fast path is optional
    from polarbevdet.data.nuscenes.fast.annotation_columns import AnnotationColumns
from polarbevdet.data.infofiles.info_columns import (CodedAnnotations, InfoColumns, RecordBuilder, bytes_array, decode,
                                                    scatter_cameras, trimmed_bytes)
from polarbevdet.data.infofiles.records import SampleRecord
from polarbevdet.data.nuscenes.selection import (MAX_MISSING_LISTED, KeyFrames, RecordNames, Selection, float_rows,
                                                 reference_key_frames, select_samples)
from polarbevdet.data.nuscenes.tables import NuScenesTables, gc_paused
from polarbevdet.errors import UserError
from polarbevdet.geometry.transforms import quat_to_matrix, quat_x_axis
from polarbevdet.utils.progress import ProgressSteps


def _rotations(quats: np.ndarray, what: list[str], field: str) -> np.ndarray:
    """(n, 4) w, x, y, z -> (n, 3, 3); zero quaternions are bad input."""
    norm = np.linalg.norm(quats, axis=-1)
    bad = np.flatnonzero(norm < 1e-9)
    if bad.size:
        raise UserError(f"{what[bad[0]]} field '{field}' = {quats[bad[0]].tolist()}: not a rotation quaternion")
    return quat_to_matrix(quats)


def _transforms(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """(n, 3, 3), (n, 3) -> (n, 4, 4) homogeneous transforms."""
    out = np.zeros((rot.shape[0], 4, 4))
    out[:, :3, :3] = rot
    out[:, :3, 3] = trans
    out[:, 3, 3] = 1.0
    return out


SUMMARY_COLUMNS = ("box_offsets", "box_label", "box_num_lidar_pts", "box_num_radar_pts")  # what a summary counts


def gt_arrays(tables: NuScenesTables, tokens: list[str], key_global_T_ego: np.ndarray,
              columns: "AnnotationColumns | None" = None, *,
              sink: Callable[[dict[str, np.ndarray]], None] | None = None,
              ) -> tuple[dict[str, np.ndarray], dict[str, list[str]]]:
    """The `box_*` info columns of the samples `tokens` (GT in each key-frame ego frame, vectorised over all
    boxes) and the attribute / visibility vocabularies. With `sink`, each column goes to it as soon as it is
    computed (in the order of the full result) and only SUMMARY_COLUMNS are returned: a column is freed once the
    sink is done with it (`infos.InfoWriter` writes them while the next ones are computed)."""
    # sample-major; `tokens` are unique, so the samples are `tokens`
    fa = columns.select_coded(tables, tokens) if columns is not None else \
        CodedAnnotations.from_flat(load_annotations_flat(tables, tokens))
    counts = np.bincount(fa.sample, minlength=len(tokens)).astype(np.int64)
    trans = fa.translation.reshape(-1, 3)
    size_wlh, rot, vel = fa.size_wlh.reshape(-1, 3), fa.rotation.reshape(-1, 4), fa.velocity.reshape(-1, 2)

    norm = np.linalg.norm(rot, axis=1)
    if (norm < 1e-9).any() or not (np.isfinite(trans).all() and np.isfinite(size_wlh).all()):
        i = int(np.flatnonzero((norm < 1e-9) | ~np.isfinite(trans).all(1) | ~np.isfinite(size_wlh).all(1))[0])
        tok = fa.token[i].decode()
        raise UserError(f"table sample_annotation: record {tok}: translation {trans[i].tolist()}, size "
                        f"{size_wlh[i].tolist()}, rotation {rot[i].tolist()}: expected finite numbers and a rotation")
    del norm
    arrays: dict[str, np.ndarray] = {}

    def emit(name: str, array: np.ndarray) -> None:
        if sink is None or name in SUMMARY_COLUMNS:
            arrays[name] = array
        if sink is not None:
            sink({name: array})

    emit("box_offsets", np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))
    ego = _boxes_in_ego(key_global_T_ego, np.repeat(np.arange(len(tokens)), counts), trans, rot, vel)
    emit("box_center_ego", ego[0])
    emit("box_size_lwh", np.take(size_wlh, [1, 0, 2], axis=1))
    emit("box_yaw_ego", ego[1])
    emit("box_velocity_ego", ego[2])
    del ego, size_wlh  # each large column is dropped here once emitted (the sink may still hold it)
    emit("box_center_global", trans)
    emit("box_rotation_global", rot)
    emit("box_velocity_global", vel)
    del trans, rot, vel
    emit("box_label", fa.label)
    emit("box_attribute", fa.attribute)
    emit("box_visibility", fa.visibility)
    emit("box_num_lidar_pts", fa.num_lidar_pts.astype(np.int32))
    emit("box_num_radar_pts", fa.num_radar_pts.astype(np.int32))
    emit("box_instance_token", fa.instance_token)
    emit("box_token", fa.token)
    return arrays, {"attribute": fa.attribute_vocab, "visibility": fa.visibility_vocab}


BOX_BLOCK = 1 << 16  # boxes per block of `_boxes_in_ego`: its per-box rotations stay in the cache


def _boxes_in_ego(global_T_ego: np.ndarray, box_sample: np.ndarray, center: np.ndarray, rotation: np.ndarray,
                  velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Global boxes in the ego frame of their sample: centre `R^T (c - t)`, yaw of the box's +x axis, velocity
    rotated by `R^T` (not translated). (S, 4, 4), (M,), (M, 3), (M, 4) w, x, y, z, (M, 2) -> (M, 3), (M,), (M, 2).
    In blocks of boxes, so that no (M, 3, 3) array of per-box rotations is made."""
    m = len(box_sample)
    center_ego, x_ego, velocity_ego = np.empty((m, 3)), np.empty((m, 3)), np.empty((m, 2))
    ego_R_global = np.swapaxes(global_T_ego[:, :3, :3], 1, 2)  # S, 3, 3
    for lo in range(0, m, BOX_BLOCK):
        b = slice(lo, lo + BOX_BLOCK)
        s = box_sample[b]
        r = ego_R_global[s]  # B, 3, 3
        np.einsum("mij,mj->mi", r, center[b] - global_T_ego[s, :3, 3], out=center_ego[b])
        np.einsum("mij,mj->mi", r, quat_x_axis(rotation[b]), out=x_ego[b])  # box +x: global -> ego
        np.einsum("mij,mj->mi", r[:, :2, :2], velocity[b], out=velocity_ego[b])  # v_z = 0
    return center_ego, np.arctan2(x_ego[:, 1], x_ego[:, 0]), velocity_ego


def _missing_files_error(root: Path, missing: list[str], total: int) -> UserError:
    listed = ", ".join(missing[:MAX_MISSING_LISTED])
    more = f" and {len(missing) - MAX_MISSING_LISTED} more" if len(missing) > MAX_MISSING_LISTED else ""
    return UserError(f"{len(missing)} of {total} sensor files named by the tables are missing under {root}: "
                     f"{listed}{more} (prepare-data --tables-only prepares GT, poses and calibration without them)")


def load_samples(
    dataroot: str | os.PathLike,
    version: str,
    *,
    scenes: Sequence[str] | None = None,
    check_files: bool = True,
    tables: NuScenesTables | None = None,
    annotations: "AnnotationColumns | Callable[[], AnnotationColumns | None] | None" = None,
    cameras: Sequence[str] | None = None,
) -> list[SampleRecord]:
    """Key-frame samples of the given scene names (all scenes if None), in sample-table order.

    The arrays of the records are read-only views into the columns of `load_sample_columns`; copy them before
    editing in place. Every sample needs a key-frame LIDAR_TOP record; the rig's cameras (`cameras`, default
    every camera channel of table sensor: `selection.camera_rig`) are required too unless `check_files=False`
    (evaluation-only dataroots may hold LIDAR_TOP alone), in which case a record lists the cameras present, in
    the rig's order. With `check_files`, sensor files the tables name but the disk lacks are a `UserError`
    listing the first few. `tables` reuses already parsed tables; `annotations`: the `annotation_columns` of
    these tables (or a function returning them or None, called when the GT is needed), so that table
    `sample_annotation` is not read here.
    """
    cols = load_sample_columns(dataroot, version, scenes=scenes, check_files=check_files, tables=tables,
                               annotations=annotations, cameras=cameras)
    return RecordBuilder(cols.arrays, cols.vocab, copy=False, camera_channels=cols.camera_channels).all()


def load_sample_columns(
    dataroot: str | os.PathLike,
    version: str,
    *,
    scenes: Sequence[str] | None = None,
    check_files: bool = True,
    tables: NuScenesTables | None = None,
    annotations: "AnnotationColumns | Callable[[], AnnotationColumns | None] | None" = None,
    cameras: Sequence[str] | None = None,
) -> InfoColumns:
    """The samples of `load_samples` as info columns (docs/info_format.md), without building any record."""
    with gc_paused(), ProgressSteps(total=5, description="building samples (stages)") as bar:
        # millions of acyclic records: the cyclic collector would only rescan them
        if tables is None:
            tables = NuScenesTables(dataroot, version)
        base = sample_arrays(tables, scenes, check_files=check_files, bar=bar, cameras=cameras)
        columns = annotations() if callable(annotations) else annotations
        box_arrays, vocab = gt_arrays(tables, base.tokens, base.key_pose, columns)
        bar.advance()
        return InfoColumns({**base.arrays, **box_arrays}, vocab, base.camera_channels)


@dataclass
class SampleArrays:
    """The per-sample info columns (all but `box_*`) of the chosen samples, with what their GT needs."""

    arrays: dict[str, np.ndarray]  # SCHEMA name -> (S, ...)
    tokens: list[str]  # S sample tokens, sample-table order
    scene_names: list[str]  # S
    key_pose: np.ndarray  # S, 4, 4  global_T_ego of each sample's LIDAR_TOP record
    camera_channels: tuple[str, ...]  # N  the rig: the channel of each camera slot

    def subset(self, rows: Sequence[int]) -> "SampleArrays":
        idx = np.asarray(rows, dtype=np.int64)
        return SampleArrays({k: v[idx] for k, v in self.arrays.items()}, [self.tokens[i] for i in rows],
                            [self.scene_names[i] for i in rows], self.key_pose[idx], self.camera_channels)


def sample_arrays(tables: NuScenesTables, scenes: Sequence[str] | None, *, check_files: bool,
                  bar: ProgressSteps | None = None,
                  fast: "Callable[[NuScenesTables, Selection, bool], KeyFrames | None] | None" = None,
                  cameras: Sequence[str] | None = None) -> SampleArrays:
    """The per-sample columns of the key frames of `scenes` (all if None), sample-table order (4 `bar` steps),
    for the rig `selection.camera_rig(tables, cameras)`.
    Only tables sample, scene, sensor, calibrated_sensor, sample_data and ego_pose are read. `fast`: the key
    frames from columns (`key_frames.KeyFrameTables.key_frames`; None from it: the dict tables decide)."""
    bar = bar or ProgressSteps(total=0)  # not entered: advancing it does nothing
    root = tables.dataroot
    sel = select_samples(tables, scenes, cameras)
    num_slots, num_cameras = sel.num_slots, len(sel.camera_channels)
    if check_files and not num_cameras:
        raise UserError(f"table sensor of {tables.table_dir} has no camera (modality 'camera' with a "
                        f"calibrated_sensor record); --tables-only prepares GT, poses and calibration without images")
    bar.advance()
    n = len(sel.sample_recs)
    kf = fast(tables, sel, check_files) if fast is not None else None
    if kf is None:  # the general path: dict tables, every problem named
        kf = reference_key_frames(tables, sel, check_files)

    # Calibration: one record per sensor and scene (or log), shared by many sample_data -> convert once.
    cs_rows, cs_of_a = np.unique(kf.calibrated_sensor_rows, return_inverse=True)  # cs_of_a: K  into the unique ones
    cs_table = tables.table("calibrated_sensor")
    cs_uniq = [cs_table[i] for i in cs_rows.tolist()]
    cs_what = RecordNames("calibrated_sensor", cs_uniq)
    ego_T_sensor_u = _transforms(
        _rotations(float_rows([tables.field("calibrated_sensor", c, "rotation") for c in cs_uniq], 4, cs_what,
                               "rotation"), cs_what, "rotation"),
        float_rows([tables.field("calibrated_sensor", c, "translation") for c in cs_uniq], 3, cs_what, "translation"))
    global_T_ego = _transforms(_rotations(kf.ego_rotation, kf.ego_what, "rotation"), kf.ego_translation)
    names = kf.filenames
    intr_u = np.zeros((len(cs_uniq), 3, 3))
    slots_a = kf.slots
    cam_u = np.unique(cs_of_a[slots_a % num_slots != 0]).tolist()
    if cam_u:
        ks = [cs_uniq[i].get("camera_intrinsic") for i in cam_u]
        try:
            arr = np.array(ks, dtype=np.float64)
            ok = arr.shape == (len(ks), 3, 3) and np.isfinite(arr).all()
        except (TypeError, ValueError):
            ok = False
        if not ok:
            for i, k in zip(cam_u, ks):
                if np.asarray(k, dtype=object).shape != (3, 3):
                    raise UserError(f"{cs_what[i]} field 'camera_intrinsic' = {k!r}: expected a 3x3 matrix")
            raise UserError("table calibrated_sensor: field 'camera_intrinsic' holds non-numbers")
        intr_u[cam_u] = arr

    bar.advance()
    if check_files:
        missing = [nm for nm in decode(names) if not os.path.isfile(os.path.join(root, nm))]
        if missing:
            raise _missing_files_error(root, missing, len(names))
    bar.advance()

    # Key-frame ego pose per sample = that of its LIDAR_TOP record (the first of each row).
    starts = np.searchsorted(slots_a // num_slots, np.arange(n + 1))
    key_pose = global_T_ego[starts[:-1]] if n else np.zeros((0, 4, 4))
    tokens = [r["token"] for r in sel.sample_recs]
    k0 = starts[:-1]  # the LIDAR_TOP record of each sample
    cam_k = np.flatnonzero(slots_a % num_slots != 0)
    sd_tok = kf.tokens
    recs = sel.sample_recs
    arrays: dict[str, np.ndarray] = {
        "sample_token": bytes_array(tokens), "scene_token": bytes_array([r["scene_token"] for r in recs]),
        "scene_name": bytes_array(sel.scene_names),
        "timestamp": np.array([r["timestamp"] for r in recs], dtype=np.int64).reshape(n),
        "prev": bytes_array([r["prev"] for r in recs]), "next": bytes_array([r["next"] for r in recs]),
        "lidar_path": trimmed_bytes(names[k0]), "lidar_timestamp": kf.timestamps[k0].reshape(n),
        "lidar_sd_token": trimmed_bytes(sd_tok[k0]),
        "ego_T_lidar": ego_T_sensor_u[cs_of_a[k0]].reshape(n, 4, 4), "global_T_ego": key_pose.reshape(n, 4, 4),
        **scatter_cameras(
            n, (slots_a[cam_k] // num_slots) * num_cameras + slots_a[cam_k] % num_slots - 1, cameras=num_cameras,
            paths=names[cam_k], sd_tokens=sd_tok[cam_k], timestamps=kf.timestamps[cam_k],
            intrinsics=intr_u[cs_of_a[cam_k]], ego_T_cam=ego_T_sensor_u[cs_of_a[cam_k]],
            global_T_ego=global_T_ego[cam_k], width=kf.widths[cam_k].astype(np.int32),
            height=kf.heights[cam_k].astype(np.int32)),
    }
    bar.advance()
    return SampleArrays(arrays, tokens, list(sel.scene_names), key_pose.reshape(n, 4, 4), sel.camera_channels)

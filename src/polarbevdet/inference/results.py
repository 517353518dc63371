"""BEV detections -> nuScenes results format (spec `nuscenes_detection_eval.md` §3).

Frames (docs/conventions.md): BEV --ego_T_bev--> key ego --global_T_ego--> global, both applied with
`polarbevdet.data.loading.augment.transform_boxes` (the data layer's own box transform: rotations about z, flips,
uniform scale, translations — BDA and the origin shift), in float64 numpy:
- translation: the box's geometric centre mapped through both transforms (nuScenes `translation` is the
  centre, so no bottom-centre shift);
- size: (w, l, h) — nuScenes order — times the linear scale |det R|^(1/3) of the transforms (1 for rigid);
- heading: the heading vector (cos yaw, sin yaw, 0) mapped through the rotations; the global box is upright,
  its `rotation` is the yaw-only quaternion (w, x, y, z) of the mapped heading's azimuth (GT boxes are yaw-only
  too; the metric reads the yaw only);
- velocity: (vx, vy, 0) mapped by the linear parts, (vx, vy) global;
- attribute: the rule of `polarbevdet.data.nuscenes.attributes.attribute_for` from the speed ‖v‖ (moving above 0.2 m/s;
  a still bus is vehicle.stopped, any other still vehicle vehicle.parked, as mmdet3d's nuScenes output).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from polarbevdet.data.nuscenes.attributes import MOVING_SPEED, attribute_for
from polarbevdet.data.loading.augment import transform_boxes
from polarbevdet.data.classes import DETECTION_CLASSES
from polarbevdet.errors import UserError
from polarbevdet.geometry.transforms import quat_from_yaw
from polarbevdet.model.heads.decode import Detections
from polarbevdet.utils.atomic import write_json_atomic

__all__ = ["DEFAULT_META", "MOVING_SPEED", "attribute_for", "batch_to_nuscenes", "detections_to_nuscenes",
           "results_document", "write_results"]


def _numpy(values: Any, dtype) -> np.ndarray:
    """A torch tensor (any device, float32 → float64 exactly) or a numpy array as a numpy array of `dtype`."""
    if hasattr(values, "detach"):
        values = values.detach().cpu()
        values = values.double() if dtype == np.float64 else values
        values = values.numpy()
    return np.asarray(values).astype(dtype, copy=False)


def detections_to_nuscenes(det: Detections, *, sample_token: str, ego_T_bev: np.ndarray,
                           global_T_ego: np.ndarray) -> list[dict[str, Any]]:
    """One sample's detections (BEV frame) -> list of nuScenes result boxes (global frame). `det`: the head's
    `Detections` (torch) or `deploy.decode_numpy.NumpyDetections` (numpy, the ONNX Runtime path)."""
    boxes = _numpy(det.boxes, np.float64)
    scores = _numpy(det.scores, np.float64)
    labels = _numpy(det.labels, np.int64)
    g = transform_boxes(transform_boxes(boxes, ego_T_bev), global_T_ego)  # K, 9 in global
    quats = quat_from_yaw(g[:, 6])
    out = []
    for i in range(len(g)):
        name = DETECTION_CLASSES[int(labels[i])]
        vx, vy = float(g[i, 7]), float(g[i, 8])
        out.append({
            "sample_token": sample_token,
            "translation": [float(v) for v in g[i, :3]],
            "size": [float(g[i, 4]), float(g[i, 3]), float(g[i, 5])],  # w, l, h
            "rotation": [float(v) for v in quats[i]],
            "velocity": [vx, vy],
            "detection_name": name,
            "detection_score": float(scores[i]),
            "attribute_name": attribute_for(name, float(np.hypot(vx, vy))),
        })
    return out


DEFAULT_META = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
                "use_external": False}


def results_document(per_sample: dict[str, list[dict[str, Any]]],
                     meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """{"meta", "results"} document of a nuScenes results file; checks the 500-boxes-per-sample limit."""
    for token, boxes in per_sample.items():
        if len(boxes) > 500:
            raise UserError(f"results for sample {token}: {len(boxes)} boxes, the nuScenes limit is 500")
    return {"meta": dict(DEFAULT_META if meta is None else meta), "results": per_sample}


def write_results(path: str, per_sample: dict[str, list[dict[str, Any]]],
                  meta: dict[str, Any] | None = None) -> None:
    """Write a nuScenes results JSON atomically."""
    write_json_atomic(path, results_document(per_sample, meta), indent=None)


def batch_to_nuscenes(dets: Sequence[Detections], *, sample_tokens: Sequence[str], ego_T_bev: Any,
                      global_T_ego: Any) -> dict[str, list[dict[str, Any]]]:
    """Detections of a batch (B) -> {sample_token: boxes}. ego_T_bev, global_T_ego: (B, 4, 4) array/tensor."""
    to_np = lambda t: t.detach().double().cpu().numpy() if hasattr(t, "detach") else np.asarray(t, float)  # noqa: E731
    e_T_b, g_T_e = to_np(ego_T_bev), to_np(global_T_ego)
    return {tok: detections_to_nuscenes(d, sample_token=tok, ego_T_bev=e_T_b[i], global_T_ego=g_T_e[i])
            for i, (tok, d) in enumerate(zip(sample_tokens, dets))}

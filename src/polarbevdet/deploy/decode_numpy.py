"""Decoding the head's maps into BEV boxes in numpy (float32): the twin of `model.heads.decode.decode_maps`.

1. top-k over classes × cells of the heatmap logits (no max-pool suppression, as the authors); equal logits by
   ascending flat index (class-major), exactly as `decode_maps` of the model; scores = sigmoid of the chosen logits;
2. gather the regression maps at the k cells and invert the box parameterisation (`decode_boxes`: the formulas of
   `model.heads.box_coder`, polar or Cartesian);
3. keep score > threshold, centres inside `post_center_range`, finite x..yaw (velocity may be NaN);
4. rotated BEV scale-NMS (`nms_numpy`).

The ONNX Runtime path (`polarbev eval --onnx`) decodes with it; `tests/deploy/test_decode_numpy.py` shows it keeps
the boxes of the PyTorch decoder on real and adversarial maps. No torch: a runtime needs numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from polarbevdet.deploy.nms_numpy import NMSSpec, scale_nms
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid

REGRESSION = ("reg", "height", "dim", "rot", "vel")


@dataclass(frozen=True)
class DecodeSpec:
    """export.json `decoding` (`model.heads.decode.DecodeConfig`); nms None = no NMS."""

    score_threshold: float
    top_k: int
    post_center_range: tuple[float, ...]
    nms: NMSSpec | None

    @staticmethod
    def from_dict(doc: Mapping[str, Any]) -> "DecodeSpec":
        n = doc["nms"]
        nms = None if n is None else NMSSpec(iou_threshold=float(n["iou_threshold"]),
                                             pre_max_size=int(n["pre_max_size"]),
                                             post_max_size=int(n["post_max_size"]),
                                             class_agnostic=bool(n["class_agnostic"]),
                                             class_scale=tuple(float(v) for v in n["class_scale"]))
        return DecodeSpec(score_threshold=float(doc["score_threshold"]), top_k=int(doc["top_k"]),
                          post_center_range=tuple(float(v) for v in doc["post_center_range"]), nms=nms)


@dataclass
class NumpyDetections:
    """Detected boxes of one sample in the BEV frame, by descending score (as `model.heads.decode.Detections`)."""

    boxes: np.ndarray  # K, 9 float32  x, y, z, l, w, h, yaw, vx, vy
    scores: np.ndarray  # K float32
    labels: np.ndarray  # K int64

    def __len__(self) -> int:
        return int(self.scores.shape[0])


def _wrap(a: np.ndarray) -> np.ndarray:
    """Wrap angles to [-π, π), as `box_coder.wrap_angle`."""
    return np.remainder(a + np.float32(math.pi), np.float32(2 * math.pi)) - np.float32(math.pi)


def decode_boxes(grid: PolarGrid | CartesianGrid, row: np.ndarray, col: np.ndarray, reg: np.ndarray,
                 height: np.ndarray, dim: np.ndarray, rot: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """Cell indices (...) and gathered channels (..., c) -> boxes (..., 9) float32 (`BoxCoder.decode`)."""
    f = np.float32
    yaw = np.arctan2(rot[..., 0], rot[..., 1])
    size = np.exp(dim)  # ..., 3
    if isinstance(grid, PolarGrid):
        theta = (col.astype(f) + reg[..., 0]) * f(grid.azimuth_step) + f(grid.theta_min)
        r = f(grid.r_min) + (row.astype(f) + reg[..., 1]) * f(grid.radius_step)
        cos_t, sin_t = np.cos(theta), np.sin(theta)
        x, y = r * cos_t, r * sin_t
        yaw = _wrap(yaw + theta)
        vx = vel[..., 0] * cos_t - vel[..., 1] * sin_t
        vy = vel[..., 0] * sin_t + vel[..., 1] * cos_t
    elif isinstance(grid, CartesianGrid):
        x = f(grid.x_min) + (col.astype(f) + reg[..., 0]) * f(grid.x_step)
        y = f(grid.y_min) + (row.astype(f) + reg[..., 1]) * f(grid.y_step)
        yaw = _wrap(yaw)
        vx, vy = vel[..., 0], vel[..., 1]
    else:
        raise TypeError(f"no box decoding for grid type {type(grid).__name__}")
    return np.stack([x, y, height[..., 0], size[..., 0], size[..., 1], size[..., 2], yaw, vx, vy],
                    axis=-1).astype(f)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        return (np.float32(1.0) / (np.float32(1.0) + np.exp(-x))).astype(np.float32)


def top_k(scores: np.ndarray, k: int) -> np.ndarray:
    """(M,) -> indices of the k largest, by descending value, equal values by ascending index
    (`model.heads.decode.top_k_by_index`)."""
    k = min(int(k), scores.shape[0])
    if k <= 0:
        return np.zeros(0, dtype=np.int64)
    if k < scores.shape[0]:
        kth = np.partition(scores, scores.shape[0] - k)[scores.shape[0] - k]  # the k-th largest value
        cand = np.nonzero(scores >= kth)[0]  # every index scoring at least it (ties included), ascending
    else:
        cand = np.arange(scores.shape[0])
    order = np.argsort(-scores[cand], kind="stable")  # stable: ties keep ascending index
    return cand[order][:k].astype(np.int64)


def decode_maps(maps: Mapping[str, np.ndarray], grid: PolarGrid | CartesianGrid,
                spec: DecodeSpec) -> list[NumpyDetections]:
    """Head outputs (heatmap logits and regression maps, (B, ·, rows, cols)) -> per-sample detections."""
    logits = np.asarray(maps["heatmap"], dtype=np.float32)  # B, K, R, W
    b, k, rows, cols = logits.shape
    cells = rows * cols
    lo = np.asarray(spec.post_center_range[:3], dtype=np.float32)
    hi = np.asarray(spec.post_center_range[3:], dtype=np.float32)
    out = []
    for i in range(b):
        idx = top_k(logits[i].reshape(-1), spec.top_k)  # top
        scores = _sigmoid(logits[i].reshape(-1)[idx])
        labels = idx // cells
        cell = idx - labels * cells
        row, col = cell // cols, cell % cols
        g = {name: np.asarray(maps[name][i], dtype=np.float32).reshape(-1, cells)[:, cell].T for name in REGRESSION}
        boxes = decode_boxes(grid, row, col, g["reg"], g["height"], g["dim"], g["rot"], g["vel"])  # top, 9
        with np.errstate(invalid="ignore"):
            keep = scores > np.float32(spec.score_threshold)
            keep &= ((boxes[:, :3] >= lo) & (boxes[:, :3] <= hi)).all(axis=1)
        keep &= np.isfinite(boxes[:, :7]).all(axis=1)
        bx, sc, lb = boxes[keep], scores[keep], labels[keep].astype(np.int64)
        if spec.nms is not None:
            kept = scale_nms(bx, sc, lb, spec.nms)
            bx, sc, lb = bx[kept], sc[kept], lb[kept]
        out.append(NumpyDetections(boxes=bx, scores=sc, labels=lb))
    return out

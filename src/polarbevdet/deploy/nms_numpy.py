"""Rotated BEV IoU and the authors' scale-NMS in numpy (float32), the twin of `model.heads.nms`.

The same algorithm as the PyTorch version, so that both backends keep the same boxes (tests compare them):
the intersection of two rotated rectangles is the convex polygon of (a) the corners of A inside B, (b) the corners
of B inside A and (c) the crossings of the 16 edge pairs, ordered by angle about their mean, area by the
shoelace formula; coordinates relative to the first box's centre; only pairs whose bounding circles overlap are
computed. NMS is greedy by descending score (stable), class-agnostic unless configured, on dims scaled per class.
No torch: a runtime needs numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class NMSSpec:
    """export.json `decoding.nms` (`model.heads.nms.NMSConfig`)."""

    iou_threshold: float
    pre_max_size: int
    post_max_size: int
    class_agnostic: bool
    class_scale: tuple[float, ...]


def rotated_corners(boxes: np.ndarray) -> np.ndarray:
    """(P, 5) x, y, l, w, yaw -> (P, 4, 2) corners, counter-clockwise."""
    dt = boxes.dtype
    sx = np.array([0.5, -0.5, -0.5, 0.5], dtype=dt)
    sy = np.array([0.5, 0.5, -0.5, -0.5], dtype=dt)
    lx, ly = boxes[:, 2:3] * sx, boxes[:, 3:4] * sy  # P, 4
    c, s = np.cos(boxes[:, 4:5]), np.sin(boxes[:, 4:5])
    return np.stack([boxes[:, 0:1] + lx * c - ly * s, boxes[:, 1:2] + lx * s + ly * c], axis=-1)


def _inside(points: np.ndarray, rect: np.ndarray, eps: float) -> np.ndarray:
    """points (P, k, 2) inside (closed, with tolerance) rectangles given by corners rect (P, 4, 2)."""
    a, b, d = rect[:, 0:1], rect[:, 1:2], rect[:, 3:4]  # P, 1, 2
    ab, ad = b - a, d - a
    ap = points - a
    t_ab = (ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-30)
    t_ad = (ap * ad).sum(-1) / np.maximum((ad * ad).sum(-1), 1e-30)
    return (t_ab >= -eps) & (t_ab <= 1 + eps) & (t_ad >= -eps) & (t_ad <= 1 + eps)


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def rotated_intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Elementwise intersection area of rotated rectangles a, b (P, 5) x, y, l, w, yaw -> (P,)."""
    origin = a[:, :2].copy()
    a = np.concatenate([a[:, :2] - origin, a[:, 2:]], axis=1)
    b = np.concatenate([b[:, :2] - origin, b[:, 2:]], axis=1)
    ca, cb = rotated_corners(a), rotated_corners(b)  # P, 4, 2
    eps = 1e-6 if a.dtype == np.float32 else 1e-10
    in_a, in_b = _inside(ca, cb, eps), _inside(cb, ca, eps)  # P, 4
    p, r = ca[:, :, None], (np.roll(ca, -1, axis=1) - ca)[:, :, None]  # P, 4, 1, 2
    q, s = cb[:, None], (np.roll(cb, -1, axis=1) - cb)[:, None]  # P, 1, 4, 2
    denom = _cross(r, s)  # P, 4, 4
    qp = q - p
    ok = np.abs(denom) > 1e-12
    safe = np.where(ok, denom, np.ones_like(denom))
    t, u = _cross(qp, s) / safe, _cross(qp, r) / safe
    hit = ok & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)  # P, 4, 4
    xing = (p + t[..., None] * r).reshape(-1, 16, 2)  # P, 16, 2
    pts = np.concatenate([ca, cb, xing], axis=1)  # P, 24, 2
    valid = np.concatenate([in_a, in_b, hit.reshape(-1, 16)], axis=1)  # P, 24
    n_valid = valid.sum(1)
    w = valid.astype(pts.dtype)
    centre = (pts * w[..., None]).sum(1) / np.maximum(n_valid, 1)[:, None].astype(pts.dtype)  # P, 2
    rel = pts - centre[:, None]
    ang = np.where(valid, np.arctan2(rel[..., 1], rel[..., 0]), np.asarray(10.0, dtype=pts.dtype))  # invalid last
    order = np.argsort(ang, axis=1, kind="stable")
    pts = np.take_along_axis(pts, order[..., None], axis=1)
    valid = np.take_along_axis(valid, order, axis=1)
    pts = np.where(valid[..., None], pts, pts[:, :1])  # invalid -> the first vertex (zero-length edges)
    area = 0.5 * _cross(pts, np.roll(pts, -1, axis=1)).sum(1)
    return np.where(n_valid >= 3, np.abs(area), np.zeros_like(area))


def rotated_iou_matrix(boxes: np.ndarray, chunk: int = 65536, *, upper: bool = False) -> np.ndarray:
    """Pairwise BEV IoU (P, P) of (P, 5) rotated boxes; only pairs whose bounding circles overlap computed.
    `upper`: only i < j (the entries greedy NMS reads), each computed with box i as the first box (`torch`'s row)."""
    out = np.zeros((boxes.shape[0], boxes.shape[0]), dtype=boxes.dtype)
    rad = 0.5 * np.hypot(boxes[:, 2], boxes[:, 3])
    dist = np.hypot(boxes[:, None, 0] - boxes[None, :, 0], boxes[:, None, 1] - boxes[None, :, 1])  # P, P
    near = dist <= rad[:, None] + rad[None, :]
    if upper:
        near = np.triu(near, k=1)
    i, j = np.nonzero(near)
    # a huge box (an exp() of a large size logit) overflows float32 products to inf / nan, as in torch, where it
    # passes silently: the same values, without numpy's warnings (tests/deploy/test_decode_numpy.py)
    with np.errstate(over="ignore", invalid="ignore"):
        for s in range(0, i.size, chunk):
            ii, jj = i[s:s + chunk], j[s:s + chunk]
            inter = rotated_intersection_area(boxes[ii], boxes[jj])
            union = boxes[ii, 2] * boxes[ii, 3] + boxes[jj, 2] * boxes[jj, 3] - inter
            out[ii, jj] = inter / np.maximum(union, 1e-12)
    return out


def nms_rotated(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS of (P, 5) rotated boxes: kept indices (into `boxes`) by descending score."""
    if boxes.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-scores, kind="stable")
    overlap = rotated_iou_matrix(boxes[order], upper=True) > iou_threshold  # P, P in score order, i < j only
    removed = np.zeros(overlap.shape[0], dtype=bool)
    keep = []
    for k in range(overlap.shape[0]):
        if removed[k]:
            continue
        keep.append(k)
        removed |= overlap[k]
    return order[np.asarray(keep, dtype=np.int64)]


def scale_nms(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, cfg: NMSSpec) -> np.ndarray:
    """The authors' NMS on (K, ≥ 7) BEV boxes x, y, z, l, w, h, yaw, ...: kept indices by descending score."""
    order = np.argsort(-scores, kind="stable")[: cfg.pre_max_size]
    if order.size == 0:
        return order.astype(np.int64)
    b = boxes[order]
    scale = np.asarray(cfg.class_scale, dtype=boxes.dtype)[labels[order]]  # K
    bev = np.stack([b[:, 0], b[:, 1], b[:, 3] * scale, b[:, 4] * scale, b[:, 6]], axis=1)  # K, 5
    if cfg.class_agnostic:
        keep = nms_rotated(bev, scores[order], cfg.iou_threshold)
    else:  # NMS within each class, positions in `order` back in descending-score order
        lab = labels[order]
        parts = [idx[nms_rotated(bev[idx], scores[order][idx], cfg.iou_threshold)]
                 for idx in (np.nonzero(lab == c)[0] for c in np.unique(lab))]
        keep = np.sort(np.concatenate(parts))
    return order[keep][: cfg.post_max_size]

"""Rotated-box BEV IoU and NMS in plain PyTorch (no compiled ops; CPU and CUDA).

Intersection of two rotated rectangles, exactly: the intersection polygon is convex and its vertices are
among (a) the corners of A inside B, (b) the corners of B inside A and (c) the crossings of the 16 edge
pairs. For every pair of boxes these ≤ 24 candidates are computed at once (vectorised over pairs), the
valid ones are ordered by angle about their mean and the shoelace formula gives the area (invalid slots are
replaced by the first valid vertex, so they add zero-length edges). Coordinates are taken relative to the
first box's centre to keep float32 accurate far from the origin. Tested against shapely (tests/test_nms.py).

NMS (official_implementation_facts §5): greedy, by descending score, class-agnostic by default (the authors
run one task with all classes), on dims scaled per class ("scale-NMS"), IoU threshold 0.2, at most
`pre_max_size` candidates in and `post_max_size` boxes out. Only pairs whose bounding circles overlap get the
exact polygon computation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from polarbevdet.data.classes import DETECTION_CLASSES

# Per-class dims factors of the authors' scale-NMS, by class name (their list is in mmdet3d class order).
AUTHORS_NMS_SCALE: dict[str, float] = {
    "car": 1.0,
    "truck": 0.7,
    "construction_vehicle": 0.7,
    "bus": 0.4,
    "trailer": 0.55,
    "barrier": 1.1,
    "motorcycle": 1.0,
    "bicycle": 1.0,
    "pedestrian": 1.5,
    "traffic_cone": 3.5,
}


@dataclass
class NMSConfig:
    iou_threshold: float = 0.2
    pre_max_size: int = 1000
    post_max_size: int = 500
    class_agnostic: bool = True
    # factor per class, in DETECTION_CLASSES order (labels index it)
    class_scale: tuple[float, ...] = field(
        default_factory=lambda: tuple(AUTHORS_NMS_SCALE[c] for c in DETECTION_CLASSES))


def rotated_corners(boxes: Tensor) -> Tensor:
    """(P, 5) x, y, l, w, yaw -> (P, 4, 2) corners, counter-clockwise."""
    sx = boxes.new_tensor([0.5, -0.5, -0.5, 0.5])
    sy = boxes.new_tensor([0.5, 0.5, -0.5, -0.5])
    lx, ly = boxes[:, 2:3] * sx, boxes[:, 3:4] * sy  # P, 4
    c, s = torch.cos(boxes[:, 4:5]), torch.sin(boxes[:, 4:5])
    return torch.stack([boxes[:, 0:1] + lx * c - ly * s, boxes[:, 1:2] + lx * s + ly * c], dim=-1)


def _inside(points: Tensor, rect: Tensor, eps: float) -> Tensor:
    """points (P, k, 2) inside (closed, with tolerance) rectangles given by corners rect (P, 4, 2)."""
    a, b, d = rect[:, 0:1], rect[:, 1:2], rect[:, 3:4]  # P, 1, 2
    ab, ad = b - a, d - a
    ap = points - a
    t_ab = (ap * ab).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-30)
    t_ad = (ap * ad).sum(-1) / (ad * ad).sum(-1).clamp(min=1e-30)
    return (t_ab >= -eps) & (t_ab <= 1 + eps) & (t_ad >= -eps) & (t_ad <= 1 + eps)


def rotated_intersection_area(a: Tensor, b: Tensor) -> Tensor:
    """Elementwise intersection area of rotated rectangles a, b (P, 5) x, y, l, w, yaw -> (P,)."""
    origin = a[:, :2].clone()
    a = torch.cat([a[:, :2] - origin, a[:, 2:]], dim=1)
    b = torch.cat([b[:, :2] - origin, b[:, 2:]], dim=1)
    ca, cb = rotated_corners(a), rotated_corners(b)  # P, 4, 2
    eps = 1e-6 if a.dtype == torch.float32 else 1e-10
    in_a = _inside(ca, cb, eps)  # corners of A inside B, P, 4
    in_b = _inside(cb, ca, eps)
    # edges p -> p + r (A) and q -> q + s (B), all 16 pairs
    p, r = ca, torch.roll(ca, -1, dims=1) - ca  # P, 4, 2
    q, s = cb, torch.roll(cb, -1, dims=1) - cb
    p, r = p[:, :, None], r[:, :, None]  # P, 4, 1, 2
    q, s = q[:, None], s[:, None]  # P, 1, 4, 2
    cross = lambda u, v: u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]  # noqa: E731
    denom = cross(r, s)  # P, 4, 4
    qp = q - p
    safe = torch.where(denom.abs() > 1e-12, denom, torch.ones_like(denom))
    t = cross(qp, s) / safe
    u = cross(qp, r) / safe
    hit = (denom.abs() > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)  # P, 4, 4
    xing = (p + t[..., None] * r).reshape(-1, 16, 2)  # P, 16, 2
    pts = torch.cat([ca, cb, xing], dim=1)  # P, 24, 2
    valid = torch.cat([in_a, in_b, hit.reshape(-1, 16)], dim=1)  # P, 24
    n_valid = valid.sum(1)
    w = valid.to(pts.dtype)
    centre = (pts * w[..., None]).sum(1) / n_valid.clamp(min=1)[:, None].to(pts.dtype)  # P, 2
    rel = pts - centre[:, None]
    ang = torch.atan2(rel[..., 1], rel[..., 0])
    ang = torch.where(valid, ang, torch.full_like(ang, 10.0))  # invalid last
    order = ang.argsort(dim=1)
    pts = torch.gather(pts, 1, order[..., None].expand_as(pts))
    valid = torch.gather(valid, 1, order)
    pts = torch.where(valid[..., None], pts, pts[:, :1])  # invalid -> first vertex (zero-length edges)
    area = 0.5 * cross(pts, torch.roll(pts, -1, dims=1)).sum(1)
    return torch.where(n_valid >= 3, area.abs(), torch.zeros_like(area))


def rotated_iou(a: Tensor, b: Tensor) -> Tensor:
    """Elementwise BEV IoU of (P, 5) rotated boxes x, y, l, w, yaw -> (P,)."""
    inter = rotated_intersection_area(a, b)
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
    return inter / union.clamp(min=1e-12)


def rotated_iou_matrix(boxes: Tensor, others: Tensor | None = None, chunk: int = 65536) -> Tensor:
    """Pairwise BEV IoU (P, Q) of (P, 5) and (Q, 5) rotated boxes; only bounding-circle overlaps computed."""
    others = boxes if others is None else others
    out = boxes.new_zeros(boxes.shape[0], others.shape[0])
    rad_a = 0.5 * torch.hypot(boxes[:, 2], boxes[:, 3])
    rad_b = 0.5 * torch.hypot(others[:, 2], others[:, 3])
    dist = torch.cdist(boxes[:, :2], others[:, :2])  # P, Q
    i, j = torch.nonzero(dist <= rad_a[:, None] + rad_b[None, :], as_tuple=True)
    for s in range(0, int(i.numel()), chunk):
        ii, jj = i[s:s + chunk], j[s:s + chunk]
        out[ii, jj] = rotated_iou(boxes[ii], others[jj])
    return out


def nms_rotated(boxes: Tensor, scores: Tensor, iou_threshold: float) -> Tensor:
    """Greedy NMS of (P, 5) rotated boxes. Returns kept indices (into `boxes`) by descending score."""
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = torch.argsort(scores, descending=True, stable=True)
    iou = rotated_iou_matrix(boxes[order])  # P, P in score order
    overlap = (iou > iou_threshold).cpu()
    overlap.fill_diagonal_(False)
    n = overlap.shape[0]
    removed = torch.zeros(n, dtype=torch.bool)
    keep = []
    rows = overlap.numpy()
    removed_np = removed.numpy()
    for k in range(n):
        if removed_np[k]:
            continue
        keep.append(k)
        removed_np |= rows[k]
    return order[torch.as_tensor(keep, dtype=torch.long, device=boxes.device)]


def scale_nms(boxes: Tensor, scores: Tensor, labels: Tensor, cfg: NMSConfig) -> Tensor:
    """The authors' NMS on (K, ≥7) BEV boxes x, y, z, l, w, h, yaw, ...: kept indices by descending score."""
    order = torch.argsort(scores, descending=True, stable=True)[: cfg.pre_max_size]
    if order.numel() == 0:
        return order
    b = boxes[order]
    scale = boxes.new_tensor(cfg.class_scale)[labels[order]]  # K
    bev = torch.stack([b[:, 0], b[:, 1], b[:, 3] * scale, b[:, 4] * scale, b[:, 6]], dim=1)  # K, 5
    if cfg.class_agnostic:
        keep = nms_rotated(bev, scores[order], cfg.iou_threshold)
    else:  # NMS within each class
        lab = labels[order]
        keep = torch.cat([idx[nms_rotated(bev[idx], scores[order][idx], cfg.iou_threshold)]
                          for idx in (torch.nonzero(lab == c).squeeze(1) for c in torch.unique(lab))])
        keep = keep.sort().values  # positions in `order` are by descending score
    return order[keep][: cfg.post_max_size]

"""One-to-one Hungarian matching of the 2D auxiliary head (official_implementation_facts §6).

Every feature cell of an image is a candidate; every projected GT box gets exactly one cell
(`scipy.optimize.linear_sum_assignment` on the cost matrix, minimising the total cost). Costs (weights as
the authors' `HungarianAssigner2D`):
- classification: DETR focal cost at the GT class (α 0.25, γ 2), × 2;
- box L1 on normalised (cx, cy, w, h) (pixels / image size), × 5;
- −GIoU on pixel boxes, × 2;
- centre L1 (cityblock) on normalised centres, × 10.
Cells not matched are background.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from polarbevdet.model.heads.losses import box_iou_giou, sigmoid_focal_cost, xyxy_to_cxcywh


@dataclass
class MatchCosts:
    cls: float = 2.0
    box_l1: float = 5.0
    giou: float = 2.0
    center: float = 10.0


def hungarian_match(cost: Tensor) -> tuple[Tensor, Tensor]:
    """Minimum-cost one-to-one assignment of a (P candidates, M targets) cost matrix, M ≤ P.

    Returns (candidate indices (M,), target indices (M,)), sorted by target. Non-finite costs are replaced by
    a large finite value so that the solver never fails.
    """
    if cost.shape[1] == 0:
        empty = torch.zeros(0, dtype=torch.long, device=cost.device)
        return empty, empty
    c = cost.detach().double().cpu().numpy()
    finite = np.isfinite(c)
    if not finite.all():
        c = np.where(finite, c, (np.abs(c[finite]).max() if finite.any() else 0.0) * 10 + 1e6)
    rows, cols = linear_sum_assignment(c)
    order = np.argsort(cols)
    to = lambda a: torch.as_tensor(a[order], dtype=torch.long, device=cost.device)  # noqa: E731
    return to(rows), to(cols)


def match_cost(*, cls_logits: Tensor, boxes: Tensor, centers: Tensor, gt_labels: Tensor, gt_boxes: Tensor,
               gt_centers: Tensor, image_size: tuple[int, int], weights: MatchCosts) -> Tensor:
    """(P, M) matching cost. Predictions: cls_logits (P, K), boxes (P, 4) xyxy px, centers (P, 2) px;
    targets: gt_labels (M,), gt_boxes (M, 4) xyxy px, gt_centers (M, 2) px."""
    h, w = image_size
    norm4 = boxes.new_tensor([w, h, w, h])
    norm2 = boxes.new_tensor([w, h])
    cost = weights.cls * sigmoid_focal_cost(cls_logits, gt_labels)
    cost = cost + weights.box_l1 * torch.cdist(xyxy_to_cxcywh(boxes) / norm4, xyxy_to_cxcywh(gt_boxes) / norm4, p=1)
    _, giou = box_iou_giou(boxes, gt_boxes, pairwise=True)
    cost = cost - weights.giou * giou
    cost = cost + weights.center * torch.cdist(centers / norm2, gt_centers / norm2, p=1)
    return cost  # P, M

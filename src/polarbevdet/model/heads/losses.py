"""Losses of the 3D centre head and the 2D auxiliary head, and 2D box utilities.

All losses return the *sum* over elements; callers divide by the normaliser the authors use (number of
objects or positive samples), so that weighting and normalisation stay visible at the call site.
Computation is in float32 whatever the input dtype (safe under autocast).

- `gaussian_focal_loss`: CornerNet's penalty-reduced focal loss on Gaussian heatmaps (α = 2, γ = 4),
  as mmdet's GaussianFocalLoss: pos (target == 1): −log p · (1 − p)^α; neg: −log(1 − p) · p^α · (1 − t)^γ.
- `quality_focal_loss`: Generalized Focal Loss (Li et al. 2020), soft IoU targets, β = 2:
  −[t log σ + (1 − t) log(1 − σ)] · |t − σ|^β, with t = 0 for every class but a positive's own class.
- `giou`: generalised IoU of axis-aligned boxes (Rezatofighi et al. 2019), pairwise or elementwise.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

EPS = 1e-12


def gaussian_focal_loss(prob: Tensor, target: Tensor, *, alpha: float = 2.0, gamma: float = 4.0,
                        eps: float = 1e-12) -> Tensor:
    """Sum of the penalty-reduced focal loss. `prob` in (0, 1) (already clamped), `target` Gaussian ≤ 1."""
    prob, target = prob.float(), target.float()
    pos = target.eq(1).float()
    neg = 1.0 - pos
    pos_loss = -torch.log(prob + eps) * (1 - prob).pow(alpha) * pos
    neg_loss = -torch.log(1 - prob + eps) * prob.pow(alpha) * (1 - target).pow(gamma) * neg
    return (pos_loss + neg_loss).sum()


def clamped_sigmoid(logits: Tensor, low: float = 1e-4) -> Tensor:
    """σ(x) clamped to [low, 1 − low], as CenterPoint's heatmap (keeps log() finite)."""
    return torch.sigmoid(logits.float()).clamp(low, 1 - low)


def quality_focal_loss(logits: Tensor, labels: Tensor, quality: Tensor, *, beta: float = 2.0) -> Tensor:
    """Sum of the QFL. logits (P, K); labels (P,) int64 class or −1 for background; quality (P,) IoU ∈ [0, 1]."""
    logits = logits.float()
    sig = torch.sigmoid(logits)
    # negatives for every class: target 0 -> BCE(x, 0) · σ^β
    loss = F.binary_cross_entropy_with_logits(logits, torch.zeros_like(logits), reduction="none") * sig.pow(beta)
    pos = torch.nonzero(labels >= 0).squeeze(1)
    if pos.numel():
        cls = labels[pos]
        t = quality[pos].float().detach()
        x = logits[pos, cls]
        pos_loss = F.binary_cross_entropy_with_logits(x, t, reduction="none") * (t - sig[pos, cls]).abs().pow(beta)
        loss = loss.index_put((pos, cls), pos_loss)
    return loss.sum()


def sigmoid_focal_cost(logits: Tensor, labels: Tensor, *, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """DETR-style focal classification cost (P, M) of predicting class labels[m] at cell p.

    cost = pos − neg with pos = −α (1 − p)^γ log p, neg = −(1 − α) p^γ log(1 − p), p = σ(logit of labels[m]).
    """
    p = torch.sigmoid(logits.float())  # P, K
    neg = -(1 - alpha) * p.pow(gamma) * torch.log(1 - p + EPS)
    pos = -alpha * (1 - p).pow(gamma) * torch.log(p + EPS)
    return (pos - neg)[:, labels]  # P, M


def xyxy_to_cxcywh(b: Tensor) -> Tensor:
    return torch.stack([(b[..., 0] + b[..., 2]) / 2, (b[..., 1] + b[..., 3]) / 2,
                        b[..., 2] - b[..., 0], b[..., 3] - b[..., 1]], dim=-1)


def cxcywh_to_xyxy(b: Tensor) -> Tensor:
    return torch.stack([b[..., 0] - b[..., 2] / 2, b[..., 1] - b[..., 3] / 2,
                        b[..., 0] + b[..., 2] / 2, b[..., 1] + b[..., 3] / 2], dim=-1)


def box_iou_giou(a: Tensor, b: Tensor, *, pairwise: bool) -> tuple[Tensor, Tensor]:
    """IoU and GIoU of xyxy boxes: pairwise (P, 4) × (M, 4) -> (P, M), or elementwise (P, 4) × (P, 4) -> (P,)."""
    a, b = a.float(), b.float()
    if pairwise:
        a, b = a[:, None, :], b[None, :, :]
    area_a = (a[..., 2] - a[..., 0]).clamp(min=0) * (a[..., 3] - a[..., 1]).clamp(min=0)
    area_b = (b[..., 2] - b[..., 0]).clamp(min=0) * (b[..., 3] - b[..., 1]).clamp(min=0)
    lt = torch.maximum(a[..., :2], b[..., :2])
    rb = torch.minimum(a[..., 2:], b[..., 2:])
    inter = (rb - lt).clamp(min=0).prod(dim=-1)
    union = area_a + area_b - inter
    iou = inter / union.clamp(min=EPS)
    lt_c = torch.minimum(a[..., :2], b[..., :2])
    rb_c = torch.maximum(a[..., 2:], b[..., 2:])
    hull = (rb_c - lt_c).clamp(min=0).prod(dim=-1)
    giou = iou - (hull - union) / hull.clamp(min=EPS)
    return iou, giou

"""Decoding the centre head's maps into BEV boxes (official_implementation_facts §5 "Decoding").

1. top-k over classes × cells of the heatmap (no max-pool suppression, as the authors), ranked by the logits
   (the sigmoid is monotone, so this is the authors' ranking by score, but it does not depend on how a sigmoid
   implementation rounds); equal logits by ascending flat index (class-major), a defined order where `torch.topk`
   leaves it open (empty BEV regions give exactly equal logits): the numpy decoder of `deploy.decode_numpy` and
   every device keep the same boxes; scores = sigmoid of the chosen logits;
2. gather the regression maps at the k cells and invert the box parameterisation (`BoxCoder.decode`);
3. keep score > threshold and centres inside `post_center_range` (x/y/z min, max);
4. rotated BEV scale-NMS (`polarbevdet.model.heads.nms`).
Result: one `Detections` per sample, boxes in the BEV frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from polarbevdet.model.heads.box_coder import BoxCoder
from polarbevdet.model.heads.nms import NMSConfig, scale_nms


@dataclass
class Detections:
    """Detected boxes of one sample in the BEV frame, by descending score."""

    boxes: Tensor  # K, 9  x, y, z, l, w, h, yaw, vx, vy
    scores: Tensor  # K
    labels: Tensor  # K int64 into DETECTION_CLASSES

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def to(self, device: torch.device | str) -> "Detections":
        return Detections(self.boxes.to(device), self.scores.to(device), self.labels.to(device))


@dataclass
class DecodeConfig:
    score_threshold: float = 0.1
    top_k: int = 500
    post_center_range: tuple[float, ...] = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
    nms: NMSConfig | None = field(default_factory=NMSConfig)  # None: no NMS


def gather_cells(maps: Tensor, index: Tensor) -> Tensor:
    """maps (B, C, R, W) and flat cell indices (B, k) -> (B, k, C)."""
    b, c = maps.shape[:2]
    flat = maps.reshape(b, c, -1)  # B, C, R·W
    return torch.gather(flat, 2, index[:, None, :].expand(b, c, index.shape[1])).transpose(1, 2)


def top_k_by_index(flat: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """(B, M) -> (values, indices) (B, k) of the k largest values by descending value, equal values by ascending
    index: which of several values equal to the k-th are taken, and the order of equal values, are defined (a stable
    sort of the candidates `torch.topk` finds; the result of a full stable sort, at the cost of top-k)."""
    values, idx = flat.topk(k, dim=1)  # B, k
    rows = []
    for i in range(flat.shape[0]):
        cand = torch.nonzero(flat[i] >= values[i, -1]).squeeze(1)  # ascending index, ties at the k-th included
        if cand.numel() < k:  # NaN scores (topk counts them as the largest): keep topk's answer
            rows.append(idx[i])
            continue
        order = torch.sort(flat[i, cand], descending=True, stable=True).indices[:k]
        rows.append(cand[order])
    idx = torch.stack(rows) if rows else idx
    return flat.gather(1, idx), idx


def decode_maps(preds: dict[str, Tensor], coder: BoxCoder, cfg: DecodeConfig) -> list[Detections]:
    """Head outputs (heatmap logits and regression maps, (B, ·, rows, cols)) -> per-sample Detections."""
    logits = preds["heatmap"].float()  # B, K, R, W
    b, k, rows, cols = logits.shape
    cells = rows * cols
    top = min(cfg.top_k, k * cells)
    top_logits, idx = top_k_by_index(logits.reshape(b, -1), top)  # B, top
    scores = torch.sigmoid(top_logits)  # B, top
    labels = torch.div(idx, cells, rounding_mode="floor")  # B, top
    cell = idx - labels * cells
    row = torch.div(cell, cols, rounding_mode="floor")
    col = cell - row * cols
    g = {name: gather_cells(preds[name].float(), cell) for name in ("reg", "height", "dim", "rot", "vel")}
    boxes = coder.decode(row, col, g["reg"], g["height"], g["dim"], g["rot"], g["vel"])  # B, top, 9
    lo = boxes.new_tensor(cfg.post_center_range[:3])
    hi = boxes.new_tensor(cfg.post_center_range[3:])
    out = []
    for i in range(b):
        keep = (scores[i] > cfg.score_threshold)
        keep &= ((boxes[i, :, :3] >= lo) & (boxes[i, :, :3] <= hi)).all(dim=1)
        keep &= torch.isfinite(boxes[i, :, :7]).all(dim=1)  # velocity may be NaN (allowed in results)
        bx, sc, lb = boxes[i][keep], scores[i][keep], labels[i][keep]
        if cfg.nms is not None:
            kept = scale_nms(bx, sc, lb, cfg.nms)
            bx, sc, lb = bx[kept], sc[kept], lb[kept]
        out.append(Detections(bx, sc, lb))
    return out

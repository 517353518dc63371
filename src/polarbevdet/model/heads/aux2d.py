"""2D auxiliary detection head on the stride-16 image features (paper "2D Auxiliary Detection Head";
official_implementation_facts §6). Training only: it shapes the image features, it is never decoded.

Layers: two towers of conv3×3 (in → mid) + GroupNorm(32) + ReLU.
- classification tower: `cls` 1×1 → K class logits and `centerness` 1×1 → 1 centre-heatmap logit, both
  biases at the 0.01 prior;
- regression tower: `ltrb` 1×1 → 4 (sigmoid: distances of the cell centre to the left, top, right, bottom
  sides as fractions of the image width/height, FCOS-style) and `center2d` 1×1 → 2 (offset added, in
  inverse-sigmoid space, to the normalised cell centre; sigmoid gives the normalised 2D centre).
Pixels: integer coordinates are pixel centres (as `polarbevdet.model.frustum`); normalised coordinates are
n = (u + ½) / W ∈ [0, 1]. Cell centre of column j / row i = ((j + ½)·stride − ½, (i + ½)·stride − ½) px.
Predicted boxes are not clamped to the image (the GT boxes are): a clamp would zero the gradient of every
side that starts outside the image — at initialisation (ltrb = 0.5) about half of them — and the box losses
would stall.

Targets: `targets2d.project_boxes` per camera. Matching: `matching.hungarian_match` (one cell per GT box).
Losses, each divided by the number of matched GT boxes in the batch (at least 1) and weighted:
- `loss_aux2d_cls`: quality focal loss (β 2) with the matched box's IoU as soft target, × 2;
- `loss_aux2d_l1`: L1 on normalised (cx, cy, w, h), × 5;  `loss_aux2d_giou`: 1 − GIoU (px), × 2;
- `loss_aux2d_center`: L1 on the normalised 2D centre (GT centres inside the image only), × 10;
- `loss_aux2d_heatmap`: Gaussian focal loss of the centre heatmap, Gaussians at the centre cells with
  radius max(1, ⌈min(l, t, r, b) / stride⌉) (l, t, r, b = distances of the centre to the box sides),
  divided by the number of peaks, × 1.
A weight of 0 switches its sub-loss off (the term is then absent); the paper ablates box regression,
classification and centre regression (offset + heatmap) one by one.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.model.heads.losses import (box_iou_giou, clamped_sigmoid, gaussian_focal_loss,
                                            quality_focal_loss, xyxy_to_cxcywh)
from polarbevdet.model.heads.matching import MatchCosts, hungarian_match, match_cost
from polarbevdet.model.heads.targets2d import ImageTargets, project_boxes

PRIOR_BIAS = -math.log((1 - 0.01) / 0.01)


def _tower(in_channels: int, mid_channels: int, bias: bool = False) -> nn.Sequential:
    groups = math.gcd(32, mid_channels)
    return nn.Sequential(nn.Conv2d(in_channels, mid_channels, 3, padding=1, bias=bias),
                         nn.GroupNorm(groups, mid_channels), nn.ReLU(inplace=True))


def _logit(p: Tensor, eps: float = 1e-5) -> Tensor:
    p = p.clamp(eps, 1 - eps)
    return torch.log(p / (1 - p))


class Aux2DHead(nn.Module):
    def __init__(self, *, in_channels: int, num_classes: int = 10, stride: int = 16, mid_channels: int = 256,
                 cls_weight: float = 2.0, l1_weight: float = 5.0, giou_weight: float = 2.0,
                 center_weight: float = 10.0, heatmap_weight: float = 1.0, qfl_beta: float = 2.0,
                 match_costs: MatchCosts | None = None, min_box_size: float = 2.0, min_visible: float = 0.0,
                 occlusion_stride: int = 8, occlusion_keep_farthest: bool = False, tower_bias: bool = False) -> None:
        super().__init__()
        self.num_classes, self.stride = num_classes, stride
        self.weights = {"cls": cls_weight, "l1": l1_weight, "giou": giou_weight, "center": center_weight,
                        "heatmap": heatmap_weight}
        self.qfl_beta = qfl_beta
        self.match_costs = match_costs or MatchCosts()
        self.min_box_size, self.min_visible, self.occlusion_stride = min_box_size, min_visible, int(occlusion_stride)
        self.occlusion_keep_farthest = bool(occlusion_keep_farthest)
        self.shared_cls = _tower(in_channels, mid_channels, tower_bias)  # tower_bias: the authors' conv bias
        self.shared_reg = _tower(in_channels, mid_channels, tower_bias)
        self.cls = nn.Conv2d(mid_channels, num_classes, 1)
        self.centerness = nn.Conv2d(mid_channels, 1, 1)
        self.ltrb = nn.Conv2d(mid_channels, 4, 1)
        self.center2d = nn.Conv2d(mid_channels, 2, 1)
        for conv in (self.cls, self.centerness):
            nn.init.constant_(conv.bias, PRIOR_BIAS)

    def forward(self, image_features: Tensor) -> dict[str, Tensor]:
        """image_features (B, N, C, Hf, Wf) -> cls_logits (B, N, K, Hf, Wf), centerness (B, N, 1, Hf, Wf),
        ltrb (B, N, 4, Hf, Wf) in (0, 1), center_offset (B, N, 2, Hf, Wf)."""
        b, n = image_features.shape[:2]
        x = image_features.flatten(0, 1)  # B·N, C, Hf, Wf
        c, r = self.shared_cls(x), self.shared_reg(x)
        out = {"cls_logits": self.cls(c), "centerness": self.centerness(c), "ltrb": torch.sigmoid(self.ltrb(r)),
               "center_offset": self.center2d(r)}
        return {k: v.reshape(b, n, *v.shape[1:]) for k, v in out.items()}

    # --------------------------------------------------------------------------------------- prediction
    def cell_centres(self, hf: int, wf: int, device: torch.device) -> Tensor:
        """(Hf·Wf, 2) pixel (u, v) of the cell centres, row-major."""
        v, u = torch.meshgrid(torch.arange(hf, device=device), torch.arange(wf, device=device), indexing="ij")
        return (torch.stack([u, v], -1).reshape(-1, 2).float() + 0.5) * self.stride - 0.5

    def predicted_boxes(self, preds: dict[str, Tensor], image_size: tuple[int, int]) -> tuple[Tensor, Tensor]:
        """-> boxes (B, N, P, 4) xyxy px and centres (B, N, P, 2) px; P = Hf·Wf cells, row-major."""
        h, w = image_size
        ltrb = preds["ltrb"].float()
        b, n, _, hf, wf = ltrb.shape
        size = ltrb.new_tensor([w, h])
        loc = (self.cell_centres(hf, wf, ltrb.device) + 0.5) / size  # P, 2 normalised
        ltrb = ltrb.flatten(3).transpose(2, 3)  # B, N, P, 4
        boxes = torch.cat([loc - ltrb[..., :2], loc + ltrb[..., 2:]], -1) * size.repeat(2) - 0.5  # not clamped
        off = preds["center_offset"].float().flatten(3).transpose(2, 3)  # B, N, P, 2
        centres = torch.sigmoid(_logit(loc) + off) * size - 0.5
        return boxes, centres

    # --------------------------------------------------------------------------------------------- loss
    def targets(self, gt_boxes: list[Tensor], gt_labels: list[Tensor], geometry: CameraGeometry,
                image_size: tuple[int, int]) -> list[list[ImageTargets]]:
        """B × N per-image 2D targets."""
        return [project_boxes(bx, lb, bev_T_cam=geometry.bev_T_cam[i], pix_T_cam=geometry.pix_T_cam[i],
                              post_T_img=geometry.post_T_img[i], image_size=image_size,
                              min_size=self.min_box_size, min_visible=self.min_visible,
                              occlusion_stride=self.occlusion_stride, keep_farthest=self.occlusion_keep_farthest)
                for i, (bx, lb) in enumerate(zip(gt_boxes, gt_labels))]

    def loss(self, preds: dict[str, Tensor], gt_boxes: list[Tensor], gt_labels: list[Tensor],
             geometry: CameraGeometry, image_size: tuple[int, int]) -> dict[str, Tensor]:
        h, w = image_size
        with torch.no_grad():
            tgts = self.targets(gt_boxes, gt_labels, geometry, image_size)
        boxes, centres = self.predicted_boxes(preds, image_size)  # B, N, P, 4 / 2
        cls = preds["cls_logits"].float()
        b, n, k, hf, wf = cls.shape
        cls = cls.flatten(3).transpose(2, 3)  # B, N, P, K
        labels = torch.full((b, n, hf * wf), -1, dtype=torch.long, device=cls.device)
        quality = torch.zeros(b, n, hf * wf, device=cls.device)
        m_pred, m_cent, t_box, t_cent, t_cvalid, heat = [], [], [], [], [], []
        for i in range(b):
            for j in range(n):
                t = tgts[i][j]
                t = ImageTargets(*(x.to(cls.device) for x in (t.boxes, t.centers, t.center_valid, t.labels,
                                                                t.depth, t.index)))
                heat.append(self._centre_heatmap(t, hf, wf))
                if len(t) == 0:
                    continue
                with torch.no_grad():
                    cost = match_cost(cls_logits=cls[i, j], boxes=boxes[i, j], centers=centres[i, j],
                                      gt_labels=t.labels, gt_boxes=t.boxes, gt_centers=t.centers,
                                      image_size=image_size, weights=self.match_costs)
                cell, gt = hungarian_match(cost)
                labels[i, j, cell] = t.labels[gt]
                with torch.no_grad():
                    iou, _ = box_iou_giou(boxes[i, j, cell], t.boxes[gt], pairwise=False)
                quality[i, j, cell] = iou
                m_pred.append(boxes[i, j, cell])
                m_cent.append(centres[i, j, cell])
                t_box.append(t.boxes[gt])
                t_cent.append(t.centers[gt])
                t_cvalid.append(t.center_valid[gt])
        num = float(max(1, sum(int(x.shape[0]) for x in t_box)))
        out: dict[str, Tensor] = {}
        wt = self.weights
        if wt["cls"] > 0:
            out["loss_aux2d_cls"] = wt["cls"] * quality_focal_loss(cls.reshape(-1, k), labels.reshape(-1),
                                                                   quality.reshape(-1), beta=self.qfl_beta) / num
        zero = cls.sum() * 0.0
        pb = torch.cat(m_pred) if m_pred else boxes.new_zeros(0, 4)
        tb = torch.cat(t_box) if t_box else boxes.new_zeros(0, 4)
        norm4 = pb.new_tensor([w, h, w, h])
        if wt["l1"] > 0:
            l1 = (xyxy_to_cxcywh(pb) / norm4 - xyxy_to_cxcywh(tb) / norm4).abs().sum()
            out["loss_aux2d_l1"] = wt["l1"] * l1 / num + zero
        if wt["giou"] > 0:
            _, giou = box_iou_giou(pb, tb, pairwise=False)
            out["loss_aux2d_giou"] = wt["giou"] * (1 - giou).sum() / num + zero
        if wt["center"] > 0:
            pc = torch.cat(m_cent) if m_cent else centres.new_zeros(0, 2)
            tc = torch.cat(t_cent) if t_cent else centres.new_zeros(0, 2)
            valid = torch.cat(t_cvalid) if t_cvalid else torch.zeros(0, dtype=torch.bool, device=cls.device)
            norm2 = pc.new_tensor([w, h])
            diff = ((pc - tc) / norm2).abs().sum(-1) * valid
            out["loss_aux2d_center"] = wt["center"] * diff.sum() / num + zero
        if wt["heatmap"] > 0:
            target = torch.stack(heat).reshape(b, n, 1, hf, wf)
            prob = clamped_sigmoid(preds["centerness"])
            peaks = target.eq(1).sum().clamp(min=1).float()
            out["loss_aux2d_heatmap"] = wt["heatmap"] * gaussian_focal_loss(prob, target) / peaks
        return out

    def _centre_heatmap(self, t: ImageTargets, hf: int, wf: int) -> Tensor:
        """(Hf, Wf) Gaussians at the centre cells of the targets whose centre lies in the image."""
        heat = torch.zeros(hf * wf, device=t.boxes.device)
        sel = t.center_valid
        if not bool(sel.any()):
            return heat.reshape(hf, wf)
        c, bx = t.centers[sel], t.boxes[sel]
        col = ((c[:, 0] + 0.5) / self.stride).floor().long().clamp(0, wf - 1)
        row = ((c[:, 1] + 0.5) / self.stride).floor().long().clamp(0, hf - 1)
        sides = torch.stack([c[:, 0] - bx[:, 0], c[:, 1] - bx[:, 1], bx[:, 2] - c[:, 0], bx[:, 3] - c[:, 1]], 1)
        radius = torch.ceil(sides.amin(1).clamp(min=0) / self.stride).clamp(min=1)  # m
        sigma = (2 * radius + 1) / 6
        rr = torch.arange(hf, device=heat.device)[None, :] - row[:, None]  # m, Hf
        cc = torch.arange(wf, device=heat.device)[None, :] - col[:, None]  # m, Wf
        gr = torch.exp(-(rr.float() ** 2) / (2 * sigma[:, None] ** 2)) * (rr.abs() <= radius[:, None])
        gc = torch.exp(-(cc.float() ** 2) / (2 * sigma[:, None] ** 2)) * (cc.abs() <= radius[:, None])
        g = (gr[:, :, None] * gc[:, None, :]).reshape(-1, hf * wf)
        return g.amax(0).reshape(hf, wf)

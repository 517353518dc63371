"""CenterPoint-style anchor-free BEV detection head, polar or Cartesian (paper "Polar Detection Head").

Architecture (official_implementation_facts §2 `Polar_CenterHead` / `SeparateHead`):
    shared: conv3×3 in → share_channels (64) + BN + ReLU
    one branch per output, `num_convs` = 2: conv3×3 share → head_channels + BN + ReLU, then a final
    conv (kernel `final_kernel` = 3, bias) to the output channels:
        heatmap K = 10 (bias −2.19), reg 2, height 1, dim 3, rot 2, vel 2.
All convolutions are `BEVConv2d`: on a full-turn polar grid with `circular_azimuth=True` they pad the azimuth axis
(columns) periodically, so the head sees across the ±π seam; zero padding otherwise (Cartesian grid, or
the authors' behaviour with the flag off, or a partial azimuth range, which has ends).

The parameterisation is chosen by the grid (`make_box_coder`): polar targets on a `PolarGrid`, Cartesian
targets on a `CartesianGrid`. Losses (facts §2):
- heatmap: Gaussian focal loss (α 2, γ 4) on the clamped sigmoid, divided by max(1, #cells equal to 1),
  times `heatmap_weight` (6);
- regression: L1 at the GT centre cells, separately for the groups reg, height, dim, rot, vel, each summed
  over objects and channels (× `code_weights`) and divided by (#objects + 1e-4), times `reg_weight` (1.5);
  the vel group additionally × `velocity_weight` (authors: 0.2 in their single-frame phase). GT velocity
  components that are NaN (unknown) are left out of the sum.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.model.circular import BEVConv2d
from polarbevdet.model.heads.box_coder import make_box_coder
from polarbevdet.model.heads.decode import DecodeConfig, Detections, decode_maps
from polarbevdet.model.heads.heatmap import draw_heatmap, heatmap_radius
from polarbevdet.model.heads.losses import clamped_sigmoid, gaussian_focal_loss
from polarbevdet.model.heads.nms import NMSConfig

# output name -> channels (num_classes replaces the heatmap's)
REG_GROUPS: tuple[tuple[str, int], ...] = (("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2))


@dataclass
class CenterTargets:
    """Training targets of a batch. P = number of objects with a centre inside the grid (all samples)."""

    heatmap: Tensor  # B, K, rows, cols  Gaussian peaks, exactly 1 at centre cells
    batch: Tensor  # P int64  sample index
    row: Tensor  # P int64
    col: Tensor  # P int64
    labels: Tensor  # P int64
    regression: Tensor  # P, 10  reg 2, height 1, dim 3, rot 2, vel 2 (head channel order)


class SeparateBranch(nn.Sequential):
    def __init__(self, *, in_channels: int, mid_channels: int, out_channels: int, num_convs: int,
                 final_kernel: int, circular: bool, bias_init: float | None) -> None:
        layers: list[nn.Module] = []
        c = in_channels
        for _ in range(num_convs - 1):
            layers += [BEVConv2d(c, mid_channels, 3, bias=False, circular_azimuth=circular),
                       nn.BatchNorm2d(mid_channels), nn.ReLU(inplace=True)]
            c = mid_channels
        final = BEVConv2d(c, out_channels, final_kernel, bias=True, circular_azimuth=circular)
        if bias_init is not None:
            nn.init.constant_(final.bias, bias_init)
        layers.append(final)
        super().__init__(*layers)


POST_CENTER_MARGIN = 10.0  # m beyond the grid's xy extent (the authors' nuScenes range: ±61.2 m for a 51.2 m grid)
POST_CENTER_Z = (-10.0, 10.0)


def default_post_center_range(grid: PolarGrid | CartesianGrid) -> tuple[float, ...]:
    """(x0, y0, z0, x1, y1, z1) a decoded centre must lie in: the grid's xy extent (polar: ±r_max, whatever its
    azimuth range) plus `POST_CENTER_MARGIN`, z in `POST_CENTER_Z`. For the 51.2 m grids of every nuScenes preset this
    is the authors' (-61.2, -61.2, -10, 61.2, 61.2, 10); a 75 m (Waymo) grid keeps its far boxes (±85 m)."""
    m = POST_CENTER_MARGIN
    if isinstance(grid, PolarGrid):
        x0 = y0 = -grid.r_max - m
        x1 = y1 = grid.r_max + m
    else:
        x0, y0, x1, y1 = grid.x_min - m, grid.y_min - m, grid.x_max + m, grid.y_max + m
    return (x0, y0, POST_CENTER_Z[0], x1, y1, POST_CENTER_Z[1])


class CenterHead(nn.Module):
    def __init__(
        self,
        *,
        in_channels: int,
        grid: PolarGrid | CartesianGrid,
        num_classes: int = 10,
        share_channels: int = 64,
        head_channels: int = 64,
        num_convs: int = 2,
        final_kernel: int = 3,
        circular_azimuth: bool = True,
        heatmap_bias: float = -2.19,
        heatmap_weight: float = 6.0,
        reg_weight: float = 1.5,
        velocity_weight: float = 1.0,
        code_weights: tuple[float, ...] = (1.0,) * 10,
        min_radius: int = 2,
        gaussian_overlap: float = 0.1,
        max_objs: int = 500,
        score_threshold: float = 0.1,
        top_k: int = 500,
        nms_iou: float = 0.2,
        nms: NMSConfig | None = None,
        post_center_range: tuple[float, ...] | None = None,  # None: `default_post_center_range(grid)`
    ) -> None:
        super().__init__()
        if len(code_weights) != 10:
            raise ValueError("code_weights needs 10 entries (reg 2, height, dim 3, rot 2, vel 2), "
                             f"got {len(code_weights)}")
        self.grid = grid
        self.coder = make_box_coder(grid)
        self.num_classes = num_classes
        # a partial azimuth range has ends: nothing wraps there, whatever circular_azimuth says
        self.circular = bool(circular_azimuth) and isinstance(grid, PolarGrid) and grid.periodic
        self.heatmap_weight = heatmap_weight
        self.reg_weight = reg_weight
        self.velocity_weight = velocity_weight
        self.register_buffer("code_weights", torch.tensor(code_weights, dtype=torch.float32), persistent=False)
        self.min_radius = min_radius
        self.gaussian_overlap = gaussian_overlap
        self.max_objs = max_objs
        nms_cfg = NMSConfig(iou_threshold=nms_iou) if nms is None else nms
        if post_center_range is None:
            post_center_range = default_post_center_range(grid)
        self.decode_cfg = DecodeConfig(score_threshold=score_threshold, top_k=top_k,
                                       post_center_range=tuple(post_center_range), nms=nms_cfg)
        self.shared = nn.Sequential(
            BEVConv2d(in_channels, share_channels, 3, bias=False, circular_azimuth=self.circular),
            nn.BatchNorm2d(share_channels), nn.ReLU(inplace=True))
        outputs = (("heatmap", num_classes),) + REG_GROUPS
        self.branches = nn.ModuleDict({
            name: SeparateBranch(in_channels=share_channels, mid_channels=head_channels, out_channels=ch,
                                 num_convs=num_convs, final_kernel=final_kernel, circular=self.circular,
                                 bias_init=heatmap_bias if name == "heatmap" else None)
            for name, ch in outputs})

    def forward(self, bev: Tensor) -> dict[str, Tensor]:
        """bev (B, C, rows, cols) -> heatmap logits (B, K, rows, cols) and the regression maps (B, c, rows, cols)."""
        x = self.shared(bev)  # B, share, rows, cols
        return {name: branch(x) for name, branch in self.branches.items()}

    # ------------------------------------------------------------------------------------------ targets
    @torch.no_grad()
    def build_targets(self, gt_boxes: list[Tensor], gt_labels: list[Tensor]) -> CenterTargets:
        """Per-sample GT (M, 9) boxes in the BEV frame and (M,) labels -> heatmaps and regression targets."""
        rows, cols = self.grid.shape
        device = self.code_weights.device
        heat, batch, row, col, lab, reg = [], [], [], [], [], []
        for b, (boxes, labels) in enumerate(zip(gt_boxes, gt_labels)):
            boxes = boxes.to(device=device, dtype=torch.float32)
            labels = labels.to(device=device, dtype=torch.long)
            t = self.coder.encode(boxes)
            keep = t.valid & (labels >= 0) & (labels < self.num_classes)
            keep &= torch.cumsum(keep.long(), 0) <= self.max_objs  # the first max_objs, as the authors
            t, boxes, labels = t.select(keep), boxes[keep], labels[keep]
            radius = heatmap_radius(boxes, self.grid, min_overlap=self.gaussian_overlap, min_radius=self.min_radius)
            heat.append(draw_heatmap(t, labels, radius, num_classes=self.num_classes, shape=(rows, cols),
                                     circular_azimuth=self.circular))
            batch.append(torch.full_like(t.row, b))
            row.append(t.row)
            col.append(t.col)
            lab.append(labels)
            reg.append(t.regression())
        return CenterTargets(torch.stack(heat), torch.cat(batch), torch.cat(row), torch.cat(col),
                             torch.cat(lab), torch.cat(reg))

    # --------------------------------------------------------------------------------------------- loss
    @torch.no_grad()
    def count_peaks(self, gt_boxes: list[Tensor], gt_labels: list[Tensor]) -> Tensor:
        """Number of heatmap cells equal to 1 (the focal loss normaliser) of a batch, as a float tensor."""
        return self.build_targets(gt_boxes, gt_labels).heatmap.eq(1).sum().float()

    def loss(self, preds: dict[str, Tensor], gt_boxes: list[Tensor], gt_labels: list[Tensor], *,
             heatmap_normalizer: Tensor | float | None = None,
             velocity_weight: float | None = None) -> dict[str, Tensor]:
        """Weighted loss terms: loss_heatmap and loss_{reg,height,dim,rot,vel}. `velocity_weight`: this step's
        weight of the velocity term (the training engine passes the phase's: × 0.2 in the single-frame phase);
        default the head's own `velocity_weight`.

        `heatmap_normalizer`: the focal loss divisor before clamping at 1; default this batch's number of
        peaks. The training engine passes the mean over processes and accumulation steps (the authors'
        `reduce_mean(num_pos)`), so that every micro-batch of one optimiser step shares one divisor."""
        t = self.build_targets(gt_boxes, gt_labels)
        heat_pred = clamped_sigmoid(preds["heatmap"])  # B, K, rows, cols
        if heatmap_normalizer is None:
            num_peaks = t.heatmap.eq(1).sum().clamp(min=1).float()
        else:
            num_peaks = torch.as_tensor(heatmap_normalizer, dtype=torch.float32, device=heat_pred.device).clamp(min=1)
        out = {"loss_heatmap": self.heatmap_weight * gaussian_focal_loss(heat_pred, t.heatmap) / num_peaks}
        pred = torch.cat([preds[name] for name, _ in REG_GROUPS], dim=1).float()  # B, 10, rows, cols
        picked = pred[t.batch, :, t.row, t.col]  # P, 10
        target = t.regression
        known = torch.isfinite(target)
        diff = (picked - torch.where(known, target, torch.zeros_like(target))).abs()
        diff = diff * known * self.code_weights  # P, 10
        num = float(t.batch.numel()) + 1e-4
        start = 0
        for name, ch in REG_GROUPS:
            vel_w = self.velocity_weight if velocity_weight is None else velocity_weight
            w = self.reg_weight * (vel_w if name == "vel" else 1.0)
            out[f"loss_{name}"] = w * diff[:, start:start + ch].sum() / num
            start += ch
        return out

    # ------------------------------------------------------------------------------------------- decode
    @torch.no_grad()
    def decode(self, preds: dict[str, Tensor], *, score_threshold: float | None = None, top_k: int | None = None,
               nms: NMSConfig | bool | None = True) -> list[Detections]:
        """Per sample: boxes (K, 9) in the BEV frame, scores, labels. nms: True = the head's, None/False = off."""
        cfg = self.decode_cfg
        nms_cfg = cfg.nms if nms is True else (nms if isinstance(nms, NMSConfig) else None)
        cfg = DecodeConfig(score_threshold=cfg.score_threshold if score_threshold is None else score_threshold,
                           top_k=cfg.top_k if top_k is None else top_k,
                           post_center_range=cfg.post_center_range, nms=nms_cfg)
        return decode_maps(preds, self.coder, cfg)

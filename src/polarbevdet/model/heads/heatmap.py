"""Heatmap targets of the centre head: Gaussian peaks sized from the box footprint in grid cells.

Radius (official_implementation_facts §5; CenterPoint / CornerNet):
- footprint in cells: polar grid = (radial extent, angular extent) of the 4 BEV bottom corners in bins. The
  angular extent is the smallest arc holding the 4 corner azimuths, measured relative to the centre's
  azimuth, so it is right across the ±π seam. The authors take max − min and fold it with 2π − Δ when it
  exceeds π: the same everywhere except for boxes straddling the seam, whose extent that fold
  underestimates (it gives the gap between the innermost corners). Cartesian grid = (w / Δy, l / Δx), the
  box size in cells as CenterPoint does.
- `radius = max(min_radius, int(gaussian_radius(footprint, min_overlap)))`, min_radius 2, overlap 0.1.
- the peak is an isotropic Gaussian exp(−(Δrow² + Δcol²) / (2σ²)), σ = (2·radius + 1) / 6, on the
  (2·radius + 1)² window around the centre cell; value exactly 1 at the centre cell; overlapping objects of
  one class take the element-wise maximum.
- `circular_azimuth=True` (polar grid over a full turn): columns are periodic, a peak near the seam wraps to the
  other side of the map. The authors clip at the map edge instead (no wrap); `circular_azimuth=False` reproduces
  that. A partial azimuth range (`PolarGrid.periodic` false) has ends: its peaks are always clipped there (the
  head passes `circular_azimuth=False`), no mass reaches the other end.

`gaussian_radius` — derivation. A box of `height × width` cells; a predicted box whose corners are
displaced by r cells keeps IoU ≥ o with the GT in the three CornerNet cases:
1. both corners shifted the same way (a translated box):   (h − r)(w − r) / (2hw − (h − r)(w − r)) ≥ o
   ⇔ r² − (h + w) r + hw (1 − o)/(1 + o) ≥ 0
2. both corners moved inward (box inside the GT):          (h − 2r)(w − 2r) / (hw) ≥ o
   ⇔ 4r² − 2(h + w) r + (1 − o) hw ≥ 0
3. both corners moved outward (box enclosing the GT):      hw / ((h + 2r)(w + 2r)) ≥ o
   ⇔ 4o r² + 2o (h + w) r − (1 − o) hw ≤ 0
Writing each as a r² + b r + c, CenterPoint (and so the authors) evaluates every case as
(b' + √(b'² − 4ac)) / 2 with b' = −b for cases 1–2 and b' = b for case 3 — i.e. it divides by 2 rather
than 2a and, for cases 1–2, takes the larger root. We reproduce that formula exactly (it decides the target
radii the authors trained with); `exact=True` gives the true largest radius that satisfies all three cases.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.geometry.projection import bev_corners
from polarbevdet.model.heads.box_coder import BoxTargets, wrap_angle


def gaussian_radius(height: Tensor, width: Tensor, min_overlap: float = 0.1, exact: bool = False) -> Tensor:
    """Radius in cells for box footprints `height × width` (cells), elementwise. See the module docstring."""
    h, w, o = height.double(), width.double(), float(min_overlap)
    a1, b1, c1 = 1.0, -(h + w), w * h * (1 - o) / (1 + o)
    a2, b2, c2 = 4.0, -2 * (h + w), (1 - o) * w * h
    a3, b3, c3 = 4 * o, 2 * o * (h + w), -(1 - o) * w * h
    if exact:  # smallest positive roots: 1, 2 -> smaller root; 3 -> positive root
        r1 = (-b1 - torch.sqrt(b1 * b1 - 4 * a1 * c1)) / (2 * a1)
        r2 = (-b2 - torch.sqrt(b2 * b2 - 4 * a2 * c2)) / (2 * a2)
        r3 = (-b3 + torch.sqrt(b3 * b3 - 4 * a3 * c3)) / (2 * a3)
    else:  # CenterPoint's formula
        r1 = (-b1 + torch.sqrt(b1 * b1 - 4 * a1 * c1)) / 2
        r2 = (-b2 + torch.sqrt(b2 * b2 - 4 * a2 * c2)) / 2
        r3 = (-b3 + torch.sqrt(b3 * b3 - 4 * a3 * c3)) / 2
    return torch.minimum(torch.minimum(r1, r2), r3).to(height.dtype)


def footprint_cells(boxes: Tensor, grid: PolarGrid | CartesianGrid) -> tuple[Tensor, Tensor]:
    """(M, 9) boxes -> footprint (rows extent, cols extent) in cells, the `(height, width)` of the radius."""
    if isinstance(grid, CartesianGrid):
        return boxes[:, 4] / grid.y_step, boxes[:, 3] / grid.x_step  # w along rows, l along cols
    corners = bev_corners(boxes)  # M, 4, 2
    theta_c = torch.atan2(boxes[:, 1], boxes[:, 0])  # M
    rel = wrap_angle(torch.atan2(corners[..., 1], corners[..., 0]) - theta_c[:, None])  # M, 4
    d_theta = (rel.amax(dim=1) - rel.amin(dim=1)).clamp(max=2 * math.pi)
    radius = torch.hypot(corners[..., 0], corners[..., 1])  # M, 4
    d_r = radius.amax(dim=1) - radius.amin(dim=1)
    return d_r / grid.radius_step, d_theta / grid.azimuth_step


def heatmap_radius(boxes: Tensor, grid: PolarGrid | CartesianGrid, *, min_overlap: float = 0.1,
                   min_radius: int = 2) -> Tensor:
    """(M, 9) boxes -> (M,) int64 Gaussian radius in cells."""
    rows, cols = footprint_cells(boxes, grid)
    r = gaussian_radius(rows, cols, min_overlap)
    return torch.clamp(torch.nan_to_num(r, nan=0.0).floor(), min=min_radius).long()  # int() truncates, r > 0


def draw_heatmap(targets: BoxTargets, labels: Tensor, radius: Tensor, *, num_classes: int,
                 shape: tuple[int, int], circular_azimuth: bool, chunk: int = 64) -> Tensor:
    """Class heatmap (K, rows, cols) with a Gaussian at every valid target's centre cell (max-combined).

    Vectorised over boxes in chunks (chunk × rows × cols floats at a time). Invalid targets are skipped.
    `circular_azimuth` wraps the column distance (periodic azimuth), else the peak is clipped at the edge.
    """
    rows, cols = shape
    device = targets.reg.device
    heat = torch.zeros(num_classes, rows * cols, device=device, dtype=torch.float32)  # K, R·C
    keep = targets.valid
    r_c, c_c, lab, rad = targets.row[keep], targets.col[keep], labels[keep].long(), radius[keep]
    row_idx = torch.arange(rows, device=device)
    col_idx = torch.arange(cols, device=device)
    for s in range(0, int(r_c.shape[0]), chunk):
        dr = row_idx[None, :] - r_c[s:s + chunk, None]  # m, R
        dc = col_idx[None, :] - c_c[s:s + chunk, None]  # m, C
        if circular_azimuth:
            dc = torch.remainder(dc + cols // 2, cols) - cols // 2  # shortest signed distance on the ring
        rr = rad[s:s + chunk, None]  # m, 1
        sigma = (2 * rr + 1).float() / 6.0
        gr = torch.exp(-(dr.float() ** 2) / (2 * sigma**2)) * (dr.abs() <= rr)  # m, R
        gc = torch.exp(-(dc.float() ** 2) / (2 * sigma**2)) * (dc.abs() <= rr)  # m, C
        g = (gr[:, :, None] * gc[:, None, :]).reshape(gr.shape[0], rows * cols)  # m, R·C
        index = lab[s:s + chunk, None].expand_as(g)
        heat.scatter_reduce_(0, index, g, reduce="amax", include_self=True)
    return heat.reshape(num_classes, rows, cols)

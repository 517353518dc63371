"""Box parameterisations of the detection head: polar (PolarBEVDet) and Cartesian (CenterPoint baseline).

A box is `(x, y, z, l, w, h, yaw, vx, vy)` in the BEV frame (docs/conventions.md). Each coder maps boxes to
the regression targets of the head at the box's centre cell and back; `decode(encode(b)) == b` exactly up
to floating-point rounding (tests/test_box_coder.py).

Polar (paper "Polar Detection Head", official_implementation_facts §5), on a `PolarGrid` over [θ0, θ1):
    θ = atan2(y, x) ∈ [-π, π),  r = √(x² + y²)
    u = off(θ) / Δθ,  v = (r - r_min) / Δr         (continuous column / row coordinates; off(θ) = θ - θ0 folded
                                                     as `PolarGrid.azimuth_offset`: θ + π on the default grid)
    col = ⌊u⌋, row = ⌊v⌋,  offset = (u - col, v - row) ∈ [0, 1)²   (relative to the cell's LOWER edge,
                                                                     as the authors do; not its centre)
    decode: θ = θ0 + (col + offset)·Δθ. A full turn clamps col to N_θ - 1; on a partial range a centre
    beyond either end is not a target (`valid` false), like a radius beyond r_max.
    rot = (sin α_p, cos α_p) with α_p = yaw - θ
    vel = (v_r, v_θ) = |v|·(cos, sin)(α_vel - θ)     (the authors' channel order [v_r, v_θ])
Cartesian (CenterPoint), on a `CartesianGrid`: u = (x - x_min)/Δx, v = (y - y_min)/Δy, offset as above,
rot = (sin yaw, cos yaw), vel = (vx, vy). Both: z = box centre height, dim = log(l, w, h).

Channel order of the regression maps is therefore the same for both grids: `reg` = (column offset, row
offset), `height` = z, `dim` = log l, log w, log h, `rot` = sin, cos, `vel` = 2 velocity components.
Torch code, any float dtype and device; the numpy grids in `polarbevdet.geometry.grids` are the reference for
the cell indexing (index = floor((value - lower) / step)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.geometry.grids_torch import azimuth_offset

TWO_PI = 2.0 * math.pi


def wrap_angle(a: Tensor) -> Tensor:
    """Wrap angles to [-π, π) (torch)."""
    return torch.remainder(a + math.pi, TWO_PI) - math.pi


@dataclass
class BoxTargets:
    """Regression targets of M boxes at their centre cells. `valid` = centre inside the grid."""

    row: Tensor  # M int64  centre cell row
    col: Tensor  # M int64  centre cell column
    reg: Tensor  # M, 2  (column offset, row offset) in cells, relative to the cell's lower edge
    height: Tensor  # M, 1  z of the box centre
    dim: Tensor  # M, 3  log l, log w, log h
    rot: Tensor  # M, 2  sin, cos of the parameterised heading
    vel: Tensor  # M, 2  parameterised velocity (NaN where the GT velocity is unknown)
    valid: Tensor  # M bool

    def __len__(self) -> int:
        return int(self.row.shape[0])

    def select(self, mask: Tensor) -> "BoxTargets":
        return BoxTargets(**{f.name: getattr(self, f.name)[mask] for f in fields(self)})

    def regression(self) -> Tensor:
        """M, 10 targets in head channel order: reg 2, height 1, dim 3, rot 2, vel 2."""
        return torch.cat([self.reg, self.height, self.dim, self.rot, self.vel], dim=1)


def _split_boxes(boxes: Tensor) -> tuple[Tensor, ...]:
    if boxes.ndim != 2 or boxes.shape[1] != 9:
        raise ValueError(f"boxes must be (M, 9) x, y, z, l, w, h, yaw, vx, vy; got {tuple(boxes.shape)}")
    return boxes.unbind(dim=1)


def _cell(u: Tensor, n: int, clamp: bool) -> tuple[Tensor, Tensor, Tensor]:
    """Continuous coordinate u (cells) -> (index, offset, inside). `clamp` keeps u = n - ε rounding in range."""
    idx = torch.floor(u)
    if clamp:
        idx = idx.clamp(0, n - 1)
    inside = (idx >= 0) & (idx < n) & torch.isfinite(u)
    return idx.long(), u - idx, inside


class PolarBoxCoder:
    """Polar parameterisation on a `PolarGrid` (rows = radius, cols = azimuth)."""

    kind = "polar"

    def __init__(self, grid: PolarGrid) -> None:
        if not isinstance(grid, PolarGrid):
            raise TypeError(f"PolarBoxCoder needs a PolarGrid, got {type(grid).__name__}")
        self.grid = grid

    def azimuth_radius(self, xy: Tensor) -> tuple[Tensor, Tensor]:
        """(..., 2) Cartesian -> θ ∈ [-π, π), r (as `PolarGrid.to_polar`)."""
        theta = torch.atan2(xy[..., 1], xy[..., 0])
        theta = torch.where(theta >= math.pi, theta - TWO_PI, theta)
        return theta, torch.hypot(xy[..., 0], xy[..., 1])

    def encode(self, boxes: Tensor) -> BoxTargets:
        """boxes (M, 9) in the BEV frame -> targets at the centre cell."""
        x, y, z, l, w, h, yaw, vx, vy = _split_boxes(boxes)
        g = self.grid
        theta, r = self.azimuth_radius(boxes[:, :2])  # M
        col, o_col, col_ok = _cell(azimuth_offset(g, theta) / g.azimuth_step, g.n_azimuth, clamp=g.periodic)
        row, o_row, row_ok = _cell((r - g.r_min) / g.radius_step, g.n_radius, clamp=False)
        alpha = yaw - theta  # M  heading relative to the ray through the centre
        cos_t, sin_t = torch.cos(theta), torch.sin(theta)
        v_r = vx * cos_t + vy * sin_t  # = |v| cos(α_vel - θ)
        v_t = -vx * sin_t + vy * cos_t  # = |v| sin(α_vel - θ)
        return BoxTargets(
            row=row,
            col=col,
            reg=torch.stack([o_col, o_row], dim=1),
            height=z[:, None],
            dim=torch.log(torch.stack([l, w, h], dim=1)),
            rot=torch.stack([torch.sin(alpha), torch.cos(alpha)], dim=1),
            vel=torch.stack([v_r, v_t], dim=1),
            valid=row_ok & col_ok & (r >= g.r_min),
        )

    def decode(self, row: Tensor, col: Tensor, reg: Tensor, height: Tensor, dim: Tensor, rot: Tensor,
               vel: Tensor) -> Tensor:
        """Inverse of `encode`. Cell indices (...), channels (..., c) -> boxes (..., 9). Works on top-k gathers."""
        g = self.grid
        theta = (col.to(reg.dtype) + reg[..., 0]) * g.azimuth_step + g.theta_min  # ...
        r = g.r_min + (row.to(reg.dtype) + reg[..., 1]) * g.radius_step  # ...
        cos_t, sin_t = torch.cos(theta), torch.sin(theta)
        yaw = wrap_angle(torch.atan2(rot[..., 0], rot[..., 1]) + theta)
        vx = vel[..., 0] * cos_t - vel[..., 1] * sin_t
        vy = vel[..., 0] * sin_t + vel[..., 1] * cos_t
        size = torch.exp(dim)  # ..., 3
        return torch.stack([r * cos_t, r * sin_t, height[..., 0], size[..., 0], size[..., 1], size[..., 2],
                            yaw, vx, vy], dim=-1)


class CartesianBoxCoder:
    """CenterPoint parameterisation on a `CartesianGrid` (rows = y, cols = x)."""

    kind = "cartesian"

    def __init__(self, grid: CartesianGrid) -> None:
        if not isinstance(grid, CartesianGrid):
            raise TypeError(f"CartesianBoxCoder needs a CartesianGrid, got {type(grid).__name__}")
        self.grid = grid

    def encode(self, boxes: Tensor) -> BoxTargets:
        x, y, z, l, w, h, yaw, vx, vy = _split_boxes(boxes)
        g = self.grid
        col, o_col, col_ok = _cell((x - g.x_min) / g.x_step, g.n_x, clamp=False)
        row, o_row, row_ok = _cell((y - g.y_min) / g.y_step, g.n_y, clamp=False)
        return BoxTargets(
            row=row,
            col=col,
            reg=torch.stack([o_col, o_row], dim=1),
            height=z[:, None],
            dim=torch.log(torch.stack([l, w, h], dim=1)),
            rot=torch.stack([torch.sin(yaw), torch.cos(yaw)], dim=1),
            vel=torch.stack([vx, vy], dim=1),
            valid=row_ok & col_ok,
        )

    def decode(self, row: Tensor, col: Tensor, reg: Tensor, height: Tensor, dim: Tensor, rot: Tensor,
               vel: Tensor) -> Tensor:
        g = self.grid
        x = g.x_min + (col.to(reg.dtype) + reg[..., 0]) * g.x_step
        y = g.y_min + (row.to(reg.dtype) + reg[..., 1]) * g.y_step
        yaw = wrap_angle(torch.atan2(rot[..., 0], rot[..., 1]))
        size = torch.exp(dim)
        return torch.stack([x, y, height[..., 0], size[..., 0], size[..., 1], size[..., 2], yaw,
                            vel[..., 0], vel[..., 1]], dim=-1)


BoxCoder = PolarBoxCoder | CartesianBoxCoder


def make_box_coder(grid: PolarGrid | CartesianGrid) -> BoxCoder:
    """The coder that belongs to a grid: polar parameterisation on a polar grid, Cartesian otherwise."""
    if isinstance(grid, PolarGrid):
        return PolarBoxCoder(grid)
    if isinstance(grid, CartesianGrid):
        return CartesianBoxCoder(grid)
    raise TypeError(f"no box coder for grid type {type(grid).__name__}")

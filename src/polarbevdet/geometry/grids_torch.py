"""Torch versions of the BEV-grid functions of `polarbevdet.geometry.grids` (the numpy references).

Binning rule (docs/conventions.md): index = floor((value - lower) / step), cell centre = lower + (index + 0.5)·step.
Polar: θ = atan2(y, x) wrapped to [-π, π) (θ = π exactly, i.e. atan2(+0, -1), goes to column 0, never dropped),
column = floor(azimuth_offset(θ) / Δθ) with the offset from θ0 of `PolarGrid.azimuth_offset` (on the default full
turn θ + π); a full turn clamps to N_θ - 1 (θ just below θ0 + 2π can round up to N_θ), a partial range marks
columns outside [0, N_θ) invalid; row = floor((r - r_min) / Δr). `binning="truncate"` is the authors' `.long()`
rule (`grids.bin_coordinate`, the numpy reference's docstring): truncation toward zero, θ = atan2 ∈ (-π, π]
unwrapped, φ = π dropped on the default grid.

Agreement with the numpy reference is exact, not approximate:
- everything is computed in float64 whatever the input dtype (`cell_index(points)` equals the numpy
  `grid.cell_index(points.double())`). Binning float32 coordinates in float32 moves points across cell edges
  (≈ 1e-7 relative error on θ near ±π is ≈ 1e-5 of a 256-bin cell);
- `torch.atan2` and `numpy.arctan2` are both faithful but not bitwise equal (≈ 7 % of random float64 inputs
  differ by one ulp), so a point within 1e-9 of a cell edge could be binned differently. Such points (in practice
  none; adversarial inputs only) are re-binned with the numpy reference itself, which therefore decides every
  ambiguous case. Radius uses `hypot`, the comparisons and divisions are IEEE-exact in both libraries.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from polarbevdet.geometry.grids import BINNINGS, TWO_PI, BEVGrid, Binning, CartesianGrid, PolarGrid

# Continuous bin coordinates closer than this to an integer are re-binned by the numpy reference. The float64
# disagreement between the two atan2 implementations is ≤ 1 ulp of θ, i.e. < 1e-13 in bin units.
_AMBIGUITY_BAND = 1e-9


def wrap_angle(theta: torch.Tensor) -> torch.Tensor:
    """Wrap to [-π, π) (float64 recommended)."""
    return torch.remainder(theta + math.pi, 2 * math.pi) - math.pi


def cartesian_to_polar(xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """xy (..., 2) -> (θ ∈ [-π, π), r), computed in float64, as `PolarGrid.to_polar`."""
    xy = xy.to(torch.float64)
    theta = torch.atan2(xy[..., 1], xy[..., 0])
    theta = torch.where(theta >= math.pi, theta - 2 * math.pi, theta)  # atan2(+0, -1) = π -> -π
    return theta, torch.hypot(xy[..., 0], xy[..., 1])


def azimuth_offset(grid: PolarGrid, theta: torch.Tensor) -> torch.Tensor:
    """θ (radians) -> θ - θ0 folded as `PolarGrid.azimuth_offset` (the numpy reference): into [0, 2π) on a full
    turn, into the 2π window centred on the grid otherwise. IEEE-exact operations only (Sub, Add, Less, Where),
    so it equals the reference on equal θ, and it exports to ONNX."""
    rel = theta - grid.theta_min
    if grid.periodic:
        return torch.where(rel < 0, rel + TWO_PI, rel)  # θ0 = -π: never (θ ≥ -π)
    lo = 0.5 * grid.azimuth_span - math.pi
    rel = torch.where(rel < lo, rel + TWO_PI, rel)
    return torch.where(rel >= lo + TWO_PI, rel - TWO_PI, rel)


def polar_to_cartesian(theta: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """(θ, r) -> xy (..., 2)."""
    return torch.stack([r * torch.cos(theta), r * torch.sin(theta)], dim=-1)


def _ambiguous(u: torch.Tensor, floor_u: torch.Tensor) -> torch.Tensor:
    """Bin coordinate u within the ambiguity band of an integer (a cell edge)."""
    frac = u - floor_u
    return (frac < _AMBIGUITY_BAND) | (frac > 1.0 - _AMBIGUITY_BAND)


def _cell_index_truncated(grid: BEVGrid, p: torch.Tensor):
    """The authors' `.long()` binning of float64 points (..., 3) -> (row, col, valid, ambiguous or None)."""
    z = p[..., 2]
    if isinstance(grid, PolarGrid):
        u_col = azimuth_offset(grid, torch.atan2(p[..., 1], p[..., 0])) / grid.azimuth_step  # (-π, π] unwrapped
        u_row = (torch.hypot(p[..., 0], p[..., 1]) - grid.r_min) / grid.radius_step
        shape = (grid.n_radius, grid.n_azimuth)
        ambiguous = _ambiguous(u_col, torch.floor(u_col)) | _ambiguous(u_row, torch.floor(u_row))
    elif isinstance(grid, CartesianGrid):
        u_col = (p[..., 0] - grid.x_min) / grid.x_step
        u_row = (p[..., 1] - grid.y_min) / grid.y_step
        shape = (grid.n_y, grid.n_x)
        ambiguous = None  # only IEEE-exact operations
    else:
        raise TypeError(f"grid must be a PolarGrid or CartesianGrid, got {type(grid).__name__}")
    col, row = torch.trunc(u_col), torch.trunc(u_row)
    zi = torch.trunc((z - grid.z_min) / (grid.z_max - grid.z_min))  # one height bin: index 0 only
    valid = (col >= 0) & (col < shape[1]) & (row >= 0) & (row < shape[0]) & (zi == 0)
    if ambiguous is not None:
        ambiguous &= torch.isfinite(u_col) & torch.isfinite(u_row)
    return row, col, valid, ambiguous


def cell_index(grid: BEVGrid, points: torch.Tensor, binning: Binning = "floor"
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """points (..., 3) in the BEV frame -> (row, col, valid), each of shape (...).

    Identical to the numpy `grid.cell_index(points, binning)` on the same points in float64 (see the module
    docstring). Invalid points (outside the radius/xy or height range, or non-finite) get row = col = 0.
    """
    if binning not in BINNINGS:
        raise ValueError(f"binning '{binning}': expected one of {', '.join(BINNINGS)}")
    p = points.to(torch.float64)
    z = p[..., 2]
    if binning == "truncate":
        row, col, valid, ambiguous = _cell_index_truncated(grid, p)
    elif isinstance(grid, PolarGrid):
        theta, r = cartesian_to_polar(p[..., :2])
        u_col = azimuth_offset(grid, theta).div_(grid.azimuth_step)  # full turn: ≥ 0
        u_row = (r - grid.r_min).div_(grid.radius_step)
        col, row = torch.floor(u_col), torch.floor(u_row)
        ambiguous = _ambiguous(u_col, col) | _ambiguous(u_row, row)
        valid = (r >= grid.r_min) & (row >= 0) & (row < grid.n_radius)  # NaN/inf compare False: invalid
        if grid.periodic:
            col.clamp_(max=grid.n_azimuth - 1)  # θ = θ0 + 2π - ε may round to N_θ
        else:
            valid &= (col >= 0) & (col < grid.n_azimuth)  # beyond either end of a partial range
    elif isinstance(grid, CartesianGrid):
        col = torch.floor((p[..., 0] - grid.x_min) / grid.x_step)
        row = torch.floor((p[..., 1] - grid.y_min) / grid.y_step)
        valid = (col >= 0) & (col < grid.n_x) & (row >= 0) & (row < grid.n_y)
        ambiguous = None  # only IEEE-exact operations: nothing to re-decide
    else:
        raise TypeError(f"grid must be a PolarGrid or CartesianGrid, got {type(grid).__name__}")
    if binning == "floor":
        valid &= (z >= grid.z_min) & (z < grid.z_max)
        if ambiguous is not None:
            ambiguous &= torch.isfinite(u_col) & torch.isfinite(u_row)
    zero = torch.zeros((), dtype=row.dtype, device=row.device)
    row = torch.where(valid, row, zero).to(torch.int64)
    col = torch.where(valid, col, zero).to(torch.int64)
    if ambiguous is not None and bool(ambiguous.any()):
        row, col, valid = _rebin_with_reference(grid, p, row, col, valid, ambiguous, binning)
    return row, col, valid


def _rebin_with_reference(grid, p, row, col, valid, ambiguous, binning: Binning = "floor"):
    """Let the numpy reference decide the points that sit (within rounding) on a cell edge."""
    idx = ambiguous.reshape(-1).nonzero().squeeze(1)
    ref_row, ref_col, ref_valid = grid.cell_index(p.reshape(-1, 3)[idx].cpu().numpy(), binning)
    row, col, valid = row.reshape(-1).clone(), col.reshape(-1).clone(), valid.reshape(-1).clone()
    row[idx] = torch.from_numpy(np.where(ref_valid, ref_row, 0)).to(row.device)
    col[idx] = torch.from_numpy(np.where(ref_valid, ref_col, 0)).to(col.device)
    valid[idx] = torch.from_numpy(ref_valid).to(valid.device)
    shape = p.shape[:-1]
    return row.reshape(shape), col.reshape(shape), valid.reshape(shape)


def flat_cell_index(grid: BEVGrid, points: torch.Tensor, binning: Binning = "floor") -> torch.Tensor:
    """points (..., 3) -> (...) int64 flat cell index row·cols + col, or -1 where the point is outside the grid."""
    row, col, valid = cell_index(grid, points, binning)
    flat = row * grid.shape[1] + col
    return torch.where(valid, flat, torch.full_like(flat, -1))


def cell_centres(grid: BEVGrid, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    """(rows, cols, 2) xy of every cell centre, as the numpy `grid.cell_centres`."""
    if isinstance(grid, PolarGrid):
        tt, rr = cell_centres_polar(grid, torch.float64, device).unbind(-1)  # N_r, N_θ each
        return polar_to_cartesian(tt, rr).to(dtype)
    if isinstance(grid, CartesianGrid):
        x = grid.x_min + (torch.arange(grid.n_x, dtype=torch.float64, device=device) + 0.5) * grid.x_step
        y = grid.y_min + (torch.arange(grid.n_y, dtype=torch.float64, device=device) + 0.5) * grid.y_step
        yy, xx = torch.meshgrid(y, x, indexing="ij")
        return torch.stack([xx, yy], dim=-1).to(dtype)
    raise TypeError(f"grid must be a PolarGrid or CartesianGrid, got {type(grid).__name__}")


def cell_centres_polar(grid: PolarGrid, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    """(N_r, N_θ, 2) (θ, r) of every polar cell centre, θ = θ0 + (i + ½)Δθ."""
    index = torch.arange(grid.n_azimuth, dtype=torch.float64, device=device)  # N_θ
    theta = grid.theta_min + (index + 0.5) * grid.azimuth_step
    r = grid.r_min + (torch.arange(grid.n_radius, dtype=torch.float64, device=device) + 0.5) * grid.radius_step
    rr, tt = torch.meshgrid(r, theta, indexing="ij")
    return torch.stack([tt, rr], dim=-1).to(dtype)

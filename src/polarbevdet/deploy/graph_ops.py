"""Float64 geometry written with operators that ONNX Runtime runs in float64 (the export's twin of the model's).

The model's geometry (`model.frustum`, `geometry.grids_torch`, `model.temporal.align`, `model.stereo_cost`) uses
`torch.linalg.inv` / `solve` and `torch.atan2`, which have no float64 ONNX Runtime kernel (no Inverse in the
standard opset; Atan is float32 only), and re-bins edge cases with numpy. Here the same quantities are computed
from Mul / Add / Div / Sin / Cos / Floor / Where only, all in float64:

- `inverse3`: the adjugate over the determinant (the intrinsics and the image augmentation are well conditioned);
- `inverse_affine`: [A t; 0 1]⁻¹ = [A⁻¹ −A⁻¹t; 0 1] (poses and BEV frames; BDA makes A non-orthogonal);
- `atan2`: a float32 atan2 (one ulp ≈ 1e-7 rad) refined by one Newton step on f(θ) = x·sin θ − y·cos θ in float64:
  the error e becomes e − tan e ≈ −e³/3 (< 1e-20), so the result is float64-accurate (a few ulp of atan2);
- `flat_cell_index`: the binning rule of `grids_torch.cell_index` (floor, θ = π wraps to column 0, θ just
  below π clamped, valid rows / columns / heights, the azimuth offset from θ0 folded by
  `grids_torch.azimuth_offset` (Sub / Add / Where) and, on a partial azimuth range, the columns beyond either
  end invalid; or the authors' truncation, `binning="truncate"`, written as Where(x ≥ 0, Floor, Ceil) since ONNX
  has no Trunc) without its numpy re-binning of points within 1e-9 of a cell edge: the two agree except for
  points within a few ulp of an edge (tests/deploy/test_graph_ops.py).

All functions run in eager PyTorch too (the tests compare them with the model's functions there).
"""

from __future__ import annotations

import math

import torch

from polarbevdet.geometry.grids import BEVGrid, CartesianGrid, PolarGrid
from polarbevdet.geometry.grids_torch import azimuth_offset

TWO_PI = 2.0 * math.pi


def inverse3(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 3, 3) inverse by the adjugate (float64 in, float64 out)."""
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    co = torch.stack([e * i - f * h, c * h - b * i, b * f - c * e,
                      f * g - d * i, a * i - c * g, c * d - a * f,
                      d * h - e * g, b * g - a * h, a * e - b * d], dim=-1)  # ..., 9  adjugate, row-major
    det = a * co[..., 0] + b * co[..., 3] + c * co[..., 6]  # ...
    return (co / det.unsqueeze(-1)).reshape(m.shape)


def inverse_affine(m: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) affine transforms (last row 0, 0, 0, 1) -> their inverses (..., 4, 4)."""
    lin_inv = inverse3(m[..., :3, :3])  # ..., 3, 3
    t = -(lin_inv @ m[..., :3, 3:])  # ..., 3, 1
    top = torch.cat([lin_inv, t], dim=-1)  # ..., 3, 4
    return torch.cat([top, m[..., 3:, :]], dim=-2)  # ..., 4, 4


def atan2(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """float64 atan2(y, x) ∈ [-π, π] (see the module docstring); 0 at the origin (torch.atan2 gives ±0 or ±π there,
    by the signs of the zeros).

    The float32 seed is exported through Atan with a quadrant rule that can land in the opposite half-plane for
    signed zeros (y = -0, x = -0); such a seed (x·cos θ + y·sin θ < 0) is turned by π before the Newton step."""
    y, x = y.to(torch.float64), x.to(torch.float64)
    origin = (x == 0) & (y == 0)
    theta = torch.atan2(y.to(torch.float32), x.to(torch.float32)).to(torch.float64)  # float32-accurate seed
    theta = torch.where(origin, torch.zeros_like(theta), theta)
    s, c = torch.sin(theta), torch.cos(theta)
    f = x * s - y * c  # r·sin(θ − θ*)
    df = x * c + y * s  # r·cos(θ − θ*) ≈ r > 0
    flip = df < 0  # the seed points away from (x, y): turn it by π (cos and sin change sign)
    theta = torch.where(flip, theta + math.pi, theta)
    sign = torch.where(flip, -torch.ones_like(df), torch.ones_like(df))
    f, df = f * sign, df * sign
    refined = theta - f / torch.where(df > 0, df, torch.ones_like(df))
    theta = torch.where(df > 0, refined, theta)  # df = 0 only at the origin (or for non-finite input)
    return torch.where(theta > math.pi, theta - TWO_PI, theta)


def to_polar(xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """xy (..., 2) -> (θ ∈ [-π, π), r), float64, as `grids_torch.cartesian_to_polar`."""
    x, y = xy[..., 0].to(torch.float64), xy[..., 1].to(torch.float64)
    theta = atan2(y, x)
    theta = torch.where(theta >= math.pi, theta - TWO_PI, theta)
    theta = torch.where(theta < -math.pi, theta + TWO_PI, theta)  # a refined -π - ε wraps as -π + 2π - ε
    return theta, torch.sqrt(x * x + y * y)


def truncate(x: torch.Tensor) -> torch.Tensor:
    """Rounding toward zero (`.long()` of a float) from Floor / Ceil / Where (ONNX has no Trunc operator)."""
    return torch.where(x >= 0, torch.floor(x), torch.ceil(x))


def _flat_cell_index_truncated(grid: BEVGrid, p: torch.Tensor) -> torch.Tensor:
    """The authors' `.long()` binning (`grids_torch.cell_index(binning="truncate")`): (...) int64, -1 outside."""
    if isinstance(grid, PolarGrid):
        x, y = p[..., 0], p[..., 1]
        col = truncate(azimuth_offset(grid, atan2(y, x)) / grid.azimuth_step)  # atan2 ∈ [-π, π], not wrapped
        row = truncate((torch.sqrt(x * x + y * y) - grid.r_min) / grid.radius_step)
    elif isinstance(grid, CartesianGrid):
        col = truncate((p[..., 0] - grid.x_min) / grid.x_step)
        row = truncate((p[..., 1] - grid.y_min) / grid.y_step)
    else:
        raise TypeError(f"grid must be a PolarGrid or CartesianGrid, got {type(grid).__name__}")
    rows, cols = grid.shape
    zi = truncate((p[..., 2] - grid.z_min) / (grid.z_max - grid.z_min))
    valid = (col >= 0) & (col < cols) & (row >= 0) & (row < rows) & (zi == 0)
    flat = row * cols + col
    return torch.where(valid, flat, torch.full_like(flat, -1.0)).to(torch.int64)


def flat_cell_index(grid: BEVGrid, points: torch.Tensor, binning: str = "floor") -> torch.Tensor:
    """points (..., 3) in the BEV frame -> (...) int64 row·cols + col, -1 outside the grid (or non-finite)."""
    p = points.to(torch.float64)
    if binning == "truncate":
        return _flat_cell_index_truncated(grid, p)
    if binning != "floor":
        raise ValueError(f"binning '{binning}': expected 'floor' or 'truncate'")
    z = p[..., 2]
    if isinstance(grid, PolarGrid):
        theta, r = to_polar(p[..., :2])
        col = torch.floor(azimuth_offset(grid, theta) / grid.azimuth_step)
        row = torch.floor((r - grid.r_min) / grid.radius_step)
        valid = (r >= grid.r_min) & (row >= 0) & (row < grid.n_radius) & (col >= 0)
        if grid.periodic:
            col = torch.clamp(col, max=grid.n_azimuth - 1)  # θ = θ0 + 2π - ε may round to N_θ
        else:
            valid = valid & (col < grid.n_azimuth)  # beyond the upper end of a partial range
    elif isinstance(grid, CartesianGrid):
        col = torch.floor((p[..., 0] - grid.x_min) / grid.x_step)
        row = torch.floor((p[..., 1] - grid.y_min) / grid.y_step)
        valid = (col >= 0) & (col < grid.n_x) & (row >= 0) & (row < grid.n_y)
    else:
        raise TypeError(f"grid must be a PolarGrid or CartesianGrid, got {type(grid).__name__}")
    valid = valid & (z >= grid.z_min) & (z < grid.z_max)
    flat = row * grid.shape[1] + col  # float64, exact for any grid that fits in memory
    return torch.where(valid, flat, torch.full_like(flat, -1.0)).to(torch.int64)


def frustum_points(frustum: torch.Tensor, pix_T_cam: torch.Tensor, post_T_img: torch.Tensor,
                   bev_T_cam: torch.Tensor) -> torch.Tensor:
    """Frustum (D, Hf, Wf, 3) of (u, v, d) -> BEV points (B, N, D, Hf, Wf, 3) float64, as `frustum.frustum_to_bev`:
    p = d · bev_T_cam[:3, :3] · pix_T_cam⁻¹ · post_T_img⁻¹ · (u, v, 1) + bev_T_cam[:3, 3]."""
    bev = bev_T_cam.to(torch.float64)  # B, N, 4, 4
    m = bev[..., :3, :3] @ inverse3(pix_T_cam.to(torch.float64)) @ inverse3(post_T_img.to(torch.float64))  # B, N, 3, 3
    b, n = m.shape[:2]
    d, hf, wf = frustum.shape[:3]
    f = frustum.to(torch.float64)
    uv1 = torch.cat([f[0, ..., :2].reshape(-1, 2), torch.ones(hf * wf, 1, dtype=torch.float64)], dim=1)  # Hf·Wf, 3
    rays = uv1 @ m.reshape(b * n, 3, 3).transpose(1, 2)  # B·N, Hf·Wf, 3  (per metre of depth)
    depth = f[:, 0, 0, 2].reshape(1, d, 1, 1)  # 1, D, 1, 1
    points = rays.unsqueeze(1) * depth + bev[..., :3, 3].reshape(b * n, 1, 1, 3)  # B·N, D, Hf·Wf, 3
    return points.reshape(b, n, d, hf, wf, 3)

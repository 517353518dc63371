"""Ego-motion alignment of a previous BEV map to the current BEV frame (paper §"Polar Temporal Fusion").

Pure functions, float64 geometry, torch ops only (CPU and CUDA). Frames and grids: docs/conventions.md;
the equations as implemented: docs/temporal.md.

1. Motion. `relative_motion(global_T_bev_prev, global_T_bev_cur)` = prev_T_cur = inv(global_T_bev_prev) @
   global_T_bev_cur (float64, a general inverse: the BEV frames carry BDA's scale and flips). It maps a point
   of the current BEV frame into the previous one. Only the BEV plane z = 0 is used: xy' = A·xy + t with
   A = prev_T_cur[:2, :2], t = prev_T_cur[:2, 3] (the authors' rows/cols [0, 1, 3]).
2. Where each current cell is in the previous map (`sample_coords`): the current **cell centre** (the
   convention of pooling and heads: lower + (index + ½)·step), polar (θ, r) -> (x, y) = r(cos θ, sin θ), the
   motion, back to (θ', r') (θ' ∈ [-π, π)) or (x', y'), then the fractional (column u, row v) of the previous
   map in which **integer coordinates are cell centres**: u = off(θ')/Δθ − ½ with off(θ') = θ' − θ0 folded as
   `PolarGrid.azimuth_offset` (θ' + π on the default grid), v = (r' − r_min)/Δr − ½ (Cartesian: u = (x' −
   x_min)/Δx − ½, v = (y' − y_min)/Δy − ½). `inside` = the point lies in a cell of the previous grid (0 ≤ bin
   coordinate < N along both axes: the pooling's own rule; every θ' of a full turn is inside).
3. Bilinear sampling (`bilinear_sample`), `columns` =
   - "wrap": full-turn polar maps with `circular_azimuth`: column N_θ − 1 neighbours column 0 across the seam;
   - "zeros": full-turn polar maps without it: zeros beyond the first/last column centre, which reproduces the
     authors' dropped seam samples (their grid_sample pads with zeros);
   - "clamp": Cartesian maps and partial-azimuth polar maps (whose two ends are edges like a Cartesian
     map's): the first/last column is repeated (the half cell beyond it is inside the grid).
   Rows are always clamped to the first/last row (the half cell between the last centre and r_max is inside
   the grid). The result is zero where `inside` is false, i.e. only past r_max, beyond the ends of a partial
   azimuth range (or outside the square).

The authors' grid (`positions="edge"`, `padding="zeros"`, facts §4 `gen_grid` / `shift_feature`): the current
cell (i, j) is taken at its lower edge θ = θ0 + iΔθ, r = r_min + jΔr (Cartesian x_min + iΔx, y_min + jΔy) and the
previous map is read with integers at those same positions, u = off(θ')/Δθ, v = (r' − r_min)/Δr; "zeros" pads
with zeros beyond the outermost positions (grid_sample's padding): rows, the Cartesian columns, the columns of a
partial azimuth range, and full-turn polar columns unless they wrap; nothing is cut at r_max or at the azimuth
ends (the zero row / columns do it). Either switch works alone.

The fast path pads the map by one column each side (circular, zeros or replicated) and one row each side
(replicated, or zeros), then calls `F.grid_sample(align_corners=True)`; every sample then lies inside the padded
map, so grid_sample's own padding never acts. `bilinear_sample_reference` is the obviously-correct gather of the
four neighbours with explicit index rules; the two agree (values and gradients w.r.t. the map, tests).

Precision (`model.precision.POLICY`): positions are float64 and sampling runs in float32 with autocast off,
whatever the map's dtype (a bf16 map of a bf16 training step is promoted; the result is float32).
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

from polarbevdet.geometry.grids import BEVGrid, CartesianGrid, PolarGrid
from polarbevdet.geometry.grids_torch import azimuth_offset, cartesian_to_polar, cell_centres
from polarbevdet.model.circular import pad_bev
from polarbevdet.model.precision import float32_region, to_float32

ColumnMode = Literal["wrap", "zeros", "clamp"]
COLUMN_MODES: tuple[str, ...] = ("wrap", "zeros", "clamp")
RowMode = Literal["clamp", "zeros"]
ROW_MODES: tuple[str, ...] = ("clamp", "zeros")
Positions = Literal["centre", "edge"]
POSITIONS: tuple[str, ...] = ("centre", "edge")
Padding = Literal["inside", "zeros"]
PADDINGS: tuple[str, ...] = ("inside", "zeros")


def relative_motion(global_T_bev_prev: torch.Tensor, global_T_bev_cur: torch.Tensor) -> torch.Tensor:
    """prev_T_cur (..., 4, 4) float64: current BEV frame -> previous BEV frame (general inverse)."""
    prev = global_T_bev_prev.to(torch.float64)
    cur = global_T_bev_cur.to(device=prev.device, dtype=torch.float64)
    return torch.linalg.solve(prev, cur)  # inv(prev) @ cur without forming the inverse


def transform_xy(prev_T_cur: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Map BEV-plane points (z = 0) by a 4x4: prev_T_cur (..., 4, 4), xy (..., P, 2) -> (..., P, 2) float64.

    The same function moves cell centres (alignment) and box centres (tests), so both share one code path.
    """
    m = prev_T_cur.to(torch.float64)
    lin = m[..., :2, :2]  # ..., 2, 2
    t = m[..., :2, 3]  # ..., 2
    return xy.to(torch.float64) @ lin.transpose(-1, -2) + t.unsqueeze(-2)  # ..., P, 2


def cell_edges(grid: BEVGrid, device=None) -> torch.Tensor:
    """(rows, cols, 2) float64 xy of every cell's lower edge (the authors' `gen_grid` positions): polar
    (θ0 + iΔθ, r_min + jΔr) as xy, Cartesian (x_min + iΔx, y_min + jΔy)."""
    if isinstance(grid, PolarGrid):
        theta = grid.theta_min + torch.arange(grid.n_azimuth, dtype=torch.float64, device=device) * grid.azimuth_step
        r = grid.r_min + torch.arange(grid.n_radius, dtype=torch.float64, device=device) * grid.radius_step
        rr, tt = torch.meshgrid(r, theta, indexing="ij")  # N_r, N_θ
        return torch.stack([rr * torch.cos(tt), rr * torch.sin(tt)], dim=-1)
    if isinstance(grid, CartesianGrid):
        x = grid.x_min + torch.arange(grid.n_x, dtype=torch.float64, device=device) * grid.x_step
        y = grid.y_min + torch.arange(grid.n_y, dtype=torch.float64, device=device) * grid.y_step
        yy, xx = torch.meshgrid(y, x, indexing="ij")  # N_y, N_x
        return torch.stack([xx, yy], dim=-1)
    raise TypeError(f"grid must be a PolarGrid or CartesianGrid, got {type(grid).__name__}")


def sample_coords(grid: BEVGrid, prev_T_cur: torch.Tensor, *, to_polar=cartesian_to_polar,
                  positions: Positions = "centre") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """For every current cell position, its fractional (u = column, v = row) in the previous map and `inside`.

    prev_T_cur (B, 4, 4) -> u, v (B, rows, cols) float64, inside (B, rows, cols) bool. `positions`: "centre"
    (integer u, v = a cell centre) or "edge" (the authors': integer = a cell's lower edge, in both maps).
    `to_polar`: xy -> (θ, r) in float64 (the ONNX export passes `deploy.graph_ops.to_polar`).
    """
    if positions not in POSITIONS:
        raise ValueError(f"positions '{positions}': expected one of {', '.join(POSITIONS)}")
    b = prev_T_cur.shape[0]
    rows, cols = grid.shape
    if positions == "centre":
        points = cell_centres(grid, torch.float64, prev_T_cur.device)  # rows, cols, 2
    else:
        points = cell_edges(grid, prev_T_cur.device)  # rows, cols, 2
    xy = transform_xy(prev_T_cur, points.reshape(1, rows * cols, 2))  # B, R·C, 2  in the previous BEV frame
    if isinstance(grid, PolarGrid):
        theta, r = to_polar(xy)  # B, R·C each; θ ∈ [-π, π)
        bin_u = azimuth_offset(grid, theta) / grid.azimuth_step  # full turn: ∈ [0, N_θ]
        bin_v = (r - grid.r_min) / grid.radius_step
        inside = (bin_v >= 0) & (bin_v < grid.n_radius)  # r ∈ [r_min, r_max); every θ of a full turn is inside
        if not grid.periodic:
            inside = inside & (bin_u >= 0) & (bin_u < grid.n_azimuth)  # within [θ0, θ1) (no &=: ONNX)
    elif isinstance(grid, CartesianGrid):
        bin_u = (xy[..., 0] - grid.x_min) / grid.x_step
        bin_v = (xy[..., 1] - grid.y_min) / grid.y_step
        inside = (bin_u >= 0) & (bin_u < grid.n_x) & (bin_v >= 0) & (bin_v < grid.n_y)
    else:
        raise TypeError(f"grid must be a PolarGrid or CartesianGrid, got {type(grid).__name__}")
    shape = (b, rows, cols)
    shift = 0.5 if positions == "centre" else 0.0
    return (bin_u - shift).reshape(shape), (bin_v - shift).reshape(shape), inside.reshape(shape)


def column_mode(grid: BEVGrid, circular_azimuth: bool, padding: Padding = "inside") -> ColumnMode:
    """How columns are read beyond the outer column positions: "wrap" / "zeros" (full-turn polar), "clamp" (Cartesian
    and partial-azimuth polar maps; "zeros" with the authors' zero padding)."""
    if isinstance(grid, PolarGrid) and grid.periodic:
        return "wrap" if circular_azimuth else "zeros"
    return "zeros" if padding == "zeros" else "clamp"


def row_mode(padding: Padding) -> RowMode:
    """How rows are read beyond the first / last row position: "clamp" (ours) or "zeros" (the authors')."""
    if padding not in PADDINGS:
        raise ValueError(f"padding '{padding}': expected one of {', '.join(PADDINGS)}")
    return "zeros" if padding == "zeros" else "clamp"


def _pad_columns(maps: torch.Tensor, columns: ColumnMode) -> torch.Tensor:
    if columns not in COLUMN_MODES:
        raise ValueError(f"columns '{columns}': expected one of {', '.join(COLUMN_MODES)}")
    if columns == "clamp":
        return torch.cat([maps[..., :1], maps, maps[..., -1:]], dim=-1)
    return pad_bev(maps, 0, 1, circular_azimuth=columns == "wrap")


def _pad_rows(maps: torch.Tensor, rows: RowMode) -> torch.Tensor:
    if rows not in ROW_MODES:
        raise ValueError(f"rows '{rows}': expected one of {', '.join(ROW_MODES)}")
    if rows == "zeros":
        return pad_bev(maps, 1, 0, circular_azimuth=False)
    return torch.cat([maps[..., :1, :], maps, maps[..., -1:, :]], dim=-2)


def bilinear_sample(
    maps: torch.Tensor, u: torch.Tensor, v: torch.Tensor, inside: torch.Tensor, *, columns: ColumnMode,
    rows: RowMode = "clamp",
) -> torch.Tensor:
    """maps (B, C, rows, cols) sampled at (u, v) (B, R, S) -> (B, C, R, S); see the module docstring. Float32 at
    least (half-precision maps are promoted, autocast is off): the positions are never rounded to the map's dtype."""
    maps = to_float32(maps)
    row_pad = rows
    rows, cols = maps.shape[-2:]
    with float32_region(maps.device):
        padded = _pad_columns(maps, columns)  # B, C, rows, cols + 2
        padded = _pad_rows(padded, row_pad)  # B, C, rows + 2, cols + 2
        # padded index = index + 1; align_corners=True maps -1 / +1 to the first / last padded centre
        gx = (u + 1.0) * (2.0 / (cols + 1)) - 1.0  # B, R, S  (float64 positions)
        gy = (v + 1.0) * (2.0 / (rows + 1)) - 1.0  # B, R, S
        ok = inside & (u >= -1.0) & (u <= cols) & (v >= -1.0) & (v <= rows)  # always true where inside
        grid = torch.stack([gx, gy], dim=-1).to(maps.dtype)  # B, R, S, 2  float32 (or float64 maps' float64)
        out = F.grid_sample(padded, grid, mode="bilinear", padding_mode="zeros", align_corners=True)  # B, C, R, S
        return out * ok.unsqueeze(1).to(out.dtype)


def bilinear_sample_reference(
    maps: torch.Tensor, u: torch.Tensor, v: torch.Tensor, inside: torch.Tensor, *, columns: ColumnMode,
    rows: RowMode = "clamp",
) -> torch.Tensor:
    """The slow, explicit twin of `bilinear_sample`: weighted sum of the four neighbouring cell positions."""
    if columns not in COLUMN_MODES:
        raise ValueError(f"columns '{columns}': expected one of {', '.join(COLUMN_MODES)}")
    if rows not in ROW_MODES:
        raise ValueError(f"rows '{rows}': expected one of {', '.join(ROW_MODES)}")
    row_pad = rows
    maps = to_float32(maps)
    b, c, rows, cols = maps.shape
    u0, v0 = torch.floor(u), torch.floor(v)  # B, R, S
    fu, fv = (u - u0).to(maps.dtype), (v - v0).to(maps.dtype)  # B, R, S  fractions in [0, 1)
    batch = torch.arange(b, device=maps.device).view(b, 1, 1)  # B, 1, 1
    out = torch.zeros((b, c) + u.shape[1:], dtype=maps.dtype, device=maps.device)  # B, C, R, S
    for dv, wv in ((0, 1.0 - fv), (1, fv)):
        row = (v0 + dv).long()
        row_present = (row >= 0) & (row < rows) if row_pad == "zeros" else torch.ones_like(inside)
        row = row.clamp(0, rows - 1)  # "clamp": the nearest first/last row; "zeros": masked by row_present
        for du, wu in ((0, 1.0 - fu), (1, fu)):
            col = (u0 + du).long()
            present = row_present.clone()
            if columns == "wrap":
                col = torch.remainder(col, cols)  # the seam: column N wraps to 0, column -1 to N - 1
            else:
                if columns == "zeros":
                    present &= (col >= 0) & (col < cols)  # beyond the outer column positions: zero
                col = col.clamp(0, cols - 1)
            val = maps[batch, :, row, col]  # B, R, S, C
            weight = (wu * wv * present.to(maps.dtype)).unsqueeze(-1)  # B, R, S, 1
            out = out + (val * weight).permute(0, 3, 1, 2)  # B, C, R, S
    return out * inside.unsqueeze(1).to(maps.dtype)


def align_bev(
    history: torch.Tensor,
    prev_T_cur: torch.Tensor,
    grid: BEVGrid,
    *,
    circular_azimuth: bool,
    reference: bool = False,
    positions: Positions = "centre",
    padding: Padding = "inside",
    to_polar=cartesian_to_polar,
) -> torch.Tensor:
    """Warp previous BEV maps into the current BEV frame.

    history (B, C, rows, cols) laid in the previous frames; prev_T_cur (B, 4, 4) float64 (`relative_motion`);
    returns (B, C, rows, cols) in the current frame. `circular_azimuth` wraps the seam of full-turn polar maps
    (ignored for Cartesian maps and partial azimuth ranges, which have ends); `reference=True` uses the slow gather
    instead of grid_sample; `positions` / `padding`: ours ("centre", "inside") or the authors' ("edge", "zeros"),
    see the module docstring.
    """
    if tuple(history.shape[-2:]) != tuple(grid.shape):
        raise ValueError(f"history map {tuple(history.shape[-2:])} does not match the grid {grid.shape}")
    if prev_T_cur.shape != (history.shape[0], 4, 4):
        raise ValueError(f"prev_T_cur {tuple(prev_T_cur.shape)}: expected ({history.shape[0]}, 4, 4)")
    rows = row_mode(padding)
    u, v, inside = sample_coords(grid, prev_T_cur.to(history.device), to_polar=to_polar,
                                 positions=positions)  # B, rows, cols each
    if padding == "zeros":  # no cut at r_max: the zero padding blends the outermost row out, as grid_sample does
        inside = torch.ones_like(inside)
    sample = bilinear_sample_reference if reference else bilinear_sample
    return sample(history, u, v, inside, columns=column_mode(grid, circular_azimuth, padding), rows=rows)


def align_polar(history: torch.Tensor, prev_T_cur: torch.Tensor, grid: PolarGrid, *, circular_azimuth: bool = True,
                reference: bool = False) -> torch.Tensor:
    """`align_bev` for a polar map (B, C, N_r, N_θ)."""
    if not isinstance(grid, PolarGrid):
        raise TypeError(f"align_polar needs a PolarGrid, got {type(grid).__name__}")
    return align_bev(history, prev_T_cur, grid, circular_azimuth=circular_azimuth, reference=reference)


def align_cartesian(history: torch.Tensor, prev_T_cur: torch.Tensor, grid: CartesianGrid, *,
                    reference: bool = False) -> torch.Tensor:
    """`align_bev` for a Cartesian map (B, C, N_y, N_x) (the LSS baseline)."""
    if not isinstance(grid, CartesianGrid):
        raise TypeError(f"align_cartesian needs a CartesianGrid, got {type(grid).__name__}")
    return align_bev(history, prev_T_cur, grid, circular_azimuth=False, reference=reference)

"""BEV grid density per distance interval: cells per m² of each grid in each annulus lo ≤ r < hi.

Definition (docs/analysis.md): a cell c counts with the fraction of its area inside the annulus A,

    cells(A)        = Σ_c area(c ∩ A) / area(c)
    cells_per_m2(A) = cells(A) / area(A)
    covered_fraction(A) = Σ_c area(c ∩ A) / area(A)   (area outside the grid counts as 0)

computed from closed forms (`analysis.annulus`), never by sampling:
- polar: the cells of row j (radius [ρ_j, ρ_j+1)) are N_θ equal annular sectors, so row j contributes
  N_θ · area(ring_j ∩ A) / area(ring_j); beyond r_max (and below r_min) there are no cells. For an annulus of
  whole rows with mean radius r̄ this is N_θ / (2π r̄ δ_r) cells per m². A partial azimuth range [θ0, θ1)
  (Δ = θ1 − θ0) covers the fraction Δ/2π of every ring and annulus: the same N_θ cells per row (the ratio is
  unchanged), covered area × Δ/2π, so N_θ / (Δ r̄ δ_r) cells per m² of what it covers — and, per m² of the
  whole annulus (the column `cells_per_m2`, area outside the grid counting 0 as for the Cartesian square),
  N_θ / (2π r̄ δ_r) again.
- Cartesian: all cells have the same area δ_x δ_y and tile the rectangle R, so Σ_c area(c ∩ A) / area(c) =
  area(R ∩ A) / (δ_x δ_y) exactly; the square covers its corners out to h√2 (72.4 m for ±51.2 m).
`cell_areas_in_annulus` gives the per-cell areas themselves (for cross-checks and pictures).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from polarbevdet.analysis.annulus import annulus_area, rect_annulus_area, ring_annulus_area
from polarbevdet.analysis.bins import parse_bins
from polarbevdet.analysis.grid_specs import NamedGrid
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid

DEFAULT_BINS = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0)
COLUMNS = ("grid", "lo", "hi", "cells_per_m2", "covered_fraction", "cells", "spec")


def radius_edges(grid: PolarGrid) -> np.ndarray:
    """(N_r + 1,) row edges r_min + k·δ_r (the last one exactly r_max), as `PolarGrid.cell_index` bins."""
    edges = grid.r_min + np.arange(grid.n_radius + 1, dtype=np.float64) * grid.radius_step
    edges[-1] = grid.r_max
    return edges


def _axis_edges(lower: float, upper: float, n: int) -> np.ndarray:
    edges = lower + np.arange(n + 1, dtype=np.float64) * ((upper - lower) / n)
    edges[-1] = upper
    return edges


def cells_in_annulus(*, grid: PolarGrid | CartesianGrid, lo: float, hi: float) -> tuple[float, float]:
    """(cells(A), area(grid ∩ A)) for the annulus A = [lo, hi) (module docstring)."""
    if isinstance(grid, PolarGrid):
        rho = radius_edges(grid)  # N_r + 1
        ring = ring_annulus_area(r0=rho[:-1], r1=rho[1:], lo=lo, hi=hi)  # N_r  area of each row inside A
        full = annulus_area(lo=rho[:-1], hi=rho[1:])  # N_r  area of each row
        sector = grid.azimuth_span / (2 * np.pi)  # the share of each ring the columns cover (1: a full turn)
        return float(grid.n_azimuth * np.sum(ring / full)), float(np.sum(ring)) * sector
    covered = float(rect_annulus_area(x0=grid.x_min, x1=grid.x_max, y0=grid.y_min, y1=grid.y_max, lo=lo, hi=hi))
    return covered / (grid.x_step * grid.y_step), covered


def cell_areas_in_annulus(*, grid: PolarGrid | CartesianGrid, lo: float, hi: float) -> np.ndarray:
    """Area of every cell inside [lo, hi): (rows, cols) = `grid.shape`, m²."""
    if isinstance(grid, PolarGrid):
        rho = radius_edges(grid)
        sector = grid.azimuth_span / (2 * np.pi)
        ring = ring_annulus_area(r0=rho[:-1], r1=rho[1:], lo=lo, hi=hi) * sector / grid.n_azimuth  # N_r
        return np.repeat(ring[:, None], grid.n_azimuth, axis=1)  # N_r, N_θ
    xe = _axis_edges(grid.x_min, grid.x_max, grid.n_x)  # N_x + 1
    ye = _axis_edges(grid.y_min, grid.y_max, grid.n_y)  # N_y + 1
    return rect_annulus_area(x0=xe[None, :-1], x1=xe[None, 1:], y0=ye[:-1, None], y1=ye[1:, None],
                             lo=lo, hi=hi)  # N_y, N_x


def density_table(*, grids: Sequence[NamedGrid], edges: Sequence[float]):
    """Long table (pandas DataFrame, `COLUMNS`): one row per grid and interval [lo, hi)."""
    import pandas as pd

    edges = parse_bins(edges, finite=True)
    rows = []
    for g in grids:
        for lo, hi in zip(edges, edges[1:]):
            cells, covered = cells_in_annulus(grid=g.grid, lo=lo, hi=hi)
            area = float(annulus_area(lo=lo, hi=hi))
            rows.append({"grid": g.name, "lo": lo, "hi": hi, "cells_per_m2": cells / area,
                         "covered_fraction": covered / area, "cells": cells, "spec": g.spec})
    return pd.DataFrame(rows, columns=list(COLUMNS))

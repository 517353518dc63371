"""BEV grids: the polar grid (azimuth × radius) and the Cartesian grid (x × y). See docs/conventions.md.

A BEV feature map is a tensor (B, C, rows, cols):
- polar:     rows = radius bins (N_r), cols = azimuth bins (N_θ) over [θ0, θ1) (default [-π, π), a full turn).
             Column i covers the half-open azimuth interval [θ0 + iΔθ, θ0 + (i+1)Δθ), Δθ = (θ1 - θ0)/N_θ, row j
             the radius interval [r_min + jΔr, r_min + (j+1)Δr). θ = atan2(y, x) ∈ [-π, π); with the default
             range azimuth 0 (+x, forward) is at the left edge of column N_θ/2.
- Cartesian: rows = y bins (N_y), cols = x bins (N_x). Column i covers [x_min + iΔx, x_min + (i+1)Δx),
             row j covers [y_min + jΔy, y_min + (j+1)Δy).
Indices are floor((value - lower) / step); cell centres are lower + (index + 0.5) · step. Both grids have
one height bin [z_min, z_max) that is collapsed (sum) by the view transformer.

Azimuth range (`theta_min`, `theta_max`; θ0 ∈ [-π, π), θ0 < θ1 ≤ θ0 + 2π). The azimuth of a point relative to
θ0 is `azimuth_offset(θ)`:
- a **full turn** (θ1 - θ0 = 2π within `FULL_TURN_TOL`, `periodic`): θ - θ0 folded into [0, 2π) (+2π where
  negative; for θ0 = -π nothing is ever folded, so the rule is exactly the historical (θ + π)/Δθ). Every point
  has a column: the last column neighbours the first (θ just below θ0 + 2π rounding to N_θ is clamped to
  N_θ - 1), and Δθ is exactly 2π/N_θ;
- a **partial** range has two ends: θ - θ0 is taken in the 2π window centred on the grid's middle azimuth,
  [Δ/2 - π, Δ/2 + π) with Δ = θ1 - θ0 (one ±2π fold, the cut lies opposite the grid), so the offset is
  continuous across both ends; points with offset / Δθ outside [0, N_θ) are outside the grid (invalid), exactly
  like radii outside [r_min, r_max).

`cell_index(points, binning="truncate")` is the authors' rule instead (facts §3.4, `.long()` of the bin
coordinate): truncation toward zero, so a coordinate within one step below a lower bound lands in the first bin
(z ∈ (z_min − Δz, z_max) for the single height bin; on a partial grid also the azimuth just below θ0), and the
polar azimuth is atan2 ∈ (−π, π] unwrapped, so on the default grid φ = π (and φ just below π rounding to N_θ) is
dropped instead of wrapping to column 0.

The functions here are numpy (float64) references; the model has torch equivalents tested against them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

Binning = Literal["floor", "truncate"]
BINNINGS: tuple[str, ...] = ("floor", "truncate")
TWO_PI = 2.0 * math.pi
FULL_TURN_TOL = 1e-9  # an azimuth range this close to 2π is a full (periodic) turn


def is_full_turn(theta_min: float, theta_max: float) -> bool:
    """θ1 - θ0 = 2π within `FULL_TURN_TOL`: a periodic azimuth range."""
    return abs(theta_max - theta_min - TWO_PI) <= FULL_TURN_TOL


def check_azimuth_range(theta_min: float, theta_max: float) -> str | None:
    """Why (θ0, θ1) is not a valid azimuth range (radians), or None: finite, θ0 ∈ [-π, π), θ0 < θ1 ≤ θ0 + 2π."""
    if not (math.isfinite(theta_min) and math.isfinite(theta_max)):
        return "the azimuth range must be finite"
    if not -math.pi <= theta_min < math.pi:
        return f"θ0={theta_min!r} must lie in [-π, π) (add or subtract 2π: the grid is the same)"
    if not theta_min < theta_max:
        return f"θ0={theta_min!r} must be below θ1={theta_max!r}"
    if theta_max - theta_min > TWO_PI + FULL_TURN_TOL:
        return f"θ1 - θ0 = {theta_max - theta_min!r} exceeds a full turn (2π)"
    return None


def bin_coordinate(u: np.ndarray, binning: Binning) -> np.ndarray:
    """Continuous bin coordinate -> integer bin (float array): floor, or truncation toward zero (`.long()`)."""
    if binning == "floor":
        return np.floor(u)
    if binning == "truncate":
        return np.trunc(u)
    raise ValueError(f"binning '{binning}': expected one of {', '.join(BINNINGS)}")


@dataclass(frozen=True)
class PolarGrid:
    n_azimuth: int = 256  # columns
    n_radius: int = 64  # rows
    r_min: float = 0.0
    r_max: float = 51.2
    z_min: float = -10.0
    z_max: float = 10.0
    theta_min: float = -math.pi  # θ0: the lower edge of column 0 (radians)
    theta_max: float = math.pi  # θ1: the upper edge of column N_θ - 1 (a full turn by default)

    kind = "polar"

    def __post_init__(self) -> None:
        why = check_azimuth_range(self.theta_min, self.theta_max)
        if why is not None:
            raise ValueError(f"PolarGrid azimuth range ({self.theta_min!r}, {self.theta_max!r}): {why}")

    @property
    def periodic(self) -> bool:
        """A full turn: columns are periodic (the last neighbours the first); otherwise the grid has two ends."""
        return is_full_turn(self.theta_min, self.theta_max)

    @property
    def azimuth_span(self) -> float:
        """θ1 - θ0 in radians (exactly 2π for a full turn)."""
        return TWO_PI if self.periodic else self.theta_max - self.theta_min

    @property
    def azimuth_step(self) -> float:
        return (2 * math.pi if self.periodic else self.theta_max - self.theta_min) / self.n_azimuth

    @property
    def radius_step(self) -> float:
        return (self.r_max - self.r_min) / self.n_radius

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) = (N_r, N_θ)."""
        return (self.n_radius, self.n_azimuth)

    def to_polar(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cartesian (..., 2) -> (θ ∈ [-π, π), r)."""
        xy = np.asarray(xy, dtype=np.float64)
        theta = np.arctan2(xy[..., 1], xy[..., 0])
        theta = np.where(theta >= math.pi, theta - 2 * math.pi, theta)
        return theta, np.hypot(xy[..., 0], xy[..., 1])

    def azimuth_offset(self, theta: np.ndarray) -> np.ndarray:
        """θ (radians, [-π, π]) -> θ - θ0 with the fold of the module docstring (float64)."""
        rel = np.asarray(theta, dtype=np.float64) - self.theta_min
        if self.periodic:
            return np.where(rel < 0, rel + TWO_PI, rel)  # θ0 = -π: never (θ ≥ -π)
        lo = 0.5 * self.azimuth_span - math.pi  # the window [lo, lo + 2π) is centred on the grid
        rel = np.where(rel < lo, rel + TWO_PI, rel)
        return np.where(rel >= lo + TWO_PI, rel - TWO_PI, rel)

    def cell_index(self, points: np.ndarray, binning: Binning = "floor") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points (N, 3) in the BEV frame -> (row, col, valid). Invalid = outside radius, azimuth (partial grids)
        or height range (floor), or outside [0, N) after truncation ("truncate", the module docstring)."""
        points = np.asarray(points, dtype=np.float64)  # the reference always bins in float64
        z = points[:, 2]
        if binning == "truncate":
            with np.errstate(invalid="ignore"):
                theta = np.arctan2(points[:, 1], points[:, 0])  # (-π, π], not wrapped
                r = np.hypot(points[:, 0], points[:, 1])
                col = bin_coordinate(self.azimuth_offset(theta) / self.azimuth_step, binning)
                row = bin_coordinate((r - self.r_min) / self.radius_step, binning)
                zi = bin_coordinate((z - self.z_min) / (self.z_max - self.z_min), binning)
                valid = (col >= 0) & (col < self.n_azimuth) & (row >= 0) & (row < self.n_radius) & (zi == 0)
            return (np.where(valid, row, 0).astype(np.int64), np.where(valid, col, 0).astype(np.int64), valid)
        theta, r = self.to_polar(points[:, :2])
        u = self.azimuth_offset(theta) / self.azimuth_step
        col = bin_coordinate(u, binning).astype(np.int64)
        if self.periodic:
            col = np.clip(col, 0, self.n_azimuth - 1)  # θ = θ0 + 2π - ε may round to N_θ
        row = np.floor((r - self.r_min) / self.radius_step).astype(np.int64)
        valid = (r >= self.r_min) & (row < self.n_radius) & (row >= 0) & (z >= self.z_min) & (z < self.z_max)
        if not self.periodic:
            valid &= (u >= 0) & (u < self.n_azimuth)  # beyond either end: outside the grid
        return row, col, valid

    def column_edges(self) -> np.ndarray:
        """(N_θ + 1,) azimuths θ0 + iΔθ of the column edges (the last is θ0 + N_θ·Δθ = θ1 up to rounding)."""
        return self.theta_min + np.arange(self.n_azimuth + 1) * self.azimuth_step

    def cell_centres(self) -> np.ndarray:
        """(N_r, N_θ, 2) Cartesian xy of every cell centre."""
        theta = self.theta_min + (np.arange(self.n_azimuth) + 0.5) * self.azimuth_step
        r = self.r_min + (np.arange(self.n_radius) + 0.5) * self.radius_step
        rr, tt = np.meshgrid(r, theta, indexing="ij")
        return np.stack([rr * np.cos(tt), rr * np.sin(tt)], axis=-1)


@dataclass(frozen=True)
class CartesianGrid:
    n_x: int = 128  # columns
    n_y: int = 128  # rows
    x_min: float = -51.2
    x_max: float = 51.2
    y_min: float = -51.2
    y_max: float = 51.2
    z_min: float = -10.0
    z_max: float = 10.0

    kind = "cartesian"

    @property
    def x_step(self) -> float:
        return (self.x_max - self.x_min) / self.n_x

    @property
    def y_step(self) -> float:
        return (self.y_max - self.y_min) / self.n_y

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) = (N_y, N_x)."""
        return (self.n_y, self.n_x)

    def cell_index(self, points: np.ndarray, binning: Binning = "floor") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points (N, 3) in the BEV frame -> (row, col, valid); `binning` as `PolarGrid.cell_index`."""
        points = np.asarray(points, dtype=np.float64)  # the reference always bins in float64
        z = points[:, 2]
        if binning == "truncate":
            with np.errstate(invalid="ignore"):
                col = bin_coordinate((points[:, 0] - self.x_min) / self.x_step, binning)
                row = bin_coordinate((points[:, 1] - self.y_min) / self.y_step, binning)
                zi = bin_coordinate((z - self.z_min) / (self.z_max - self.z_min), binning)
                valid = (col >= 0) & (col < self.n_x) & (row >= 0) & (row < self.n_y) & (zi == 0)
            return (np.where(valid, row, 0).astype(np.int64), np.where(valid, col, 0).astype(np.int64), valid)
        col = np.floor((points[:, 0] - self.x_min) / self.x_step).astype(np.int64)
        row = np.floor((points[:, 1] - self.y_min) / self.y_step).astype(np.int64)
        valid = (col >= 0) & (col < self.n_x) & (row >= 0) & (row < self.n_y) & (z >= self.z_min) & (z < self.z_max)
        return row, col, valid

    def cell_centres(self) -> np.ndarray:
        """(N_y, N_x, 2) xy of every cell centre."""
        x = self.x_min + (np.arange(self.n_x) + 0.5) * self.x_step
        y = self.y_min + (np.arange(self.n_y) + 0.5) * self.y_step
        yy, xx = np.meshgrid(y, x, indexing="ij")
        return np.stack([xx, yy], axis=-1)


BEVGrid = PolarGrid | CartesianGrid

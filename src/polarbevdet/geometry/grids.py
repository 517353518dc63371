"""BEV grids: the polar grid (azimuth × radius) and the Cartesian grid (x × y). See docs/conventions.md.

A BEV feature map is a tensor (B, C, rows, cols):
- polar:     rows = radius bins (N_r), cols = azimuth bins (N_θ). Column i covers the half-open azimuth
             interval [-π + iΔθ, -π + (i+1)Δθ), row j the radius interval [r_min + jΔr, r_min + (j+1)Δr).
             θ = atan2(y, x) ∈ [-π, π); azimuth 0 (+x, forward) is at the left edge of column N_θ/2.
- Cartesian: rows = y bins (N_y), cols = x bins (N_x). Column i covers [x_min + iΔx, x_min + (i+1)Δx),
             row j covers [y_min + jΔy, y_min + (j+1)Δy).
Indices are floor((value - lower) / step); cell centres are lower + (index + 0.5) · step. Both grids have
one height bin [z_min, z_max) that is collapsed (sum) by the view transformer.

`cell_index(points, binning="truncate")` is the authors' rule instead (facts §3.4, `.long()` of the bin
coordinate): truncation toward zero, so a coordinate within one step below a lower bound lands in the first bin
(z ∈ (z_min − Δz, z_max) for the single height bin), and the polar azimuth is atan2 ∈ (−π, π] unwrapped, so
φ = π (and φ just below π rounding to N_θ) is dropped instead of wrapping to column 0.

The functions here are numpy (float64) references; the model has torch equivalents tested against them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

Binning = Literal["floor", "truncate"]
BINNINGS: tuple[str, ...] = ("floor", "truncate")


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

    kind = "polar"

    @property
    def azimuth_step(self) -> float:
        return 2 * math.pi / self.n_azimuth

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

    def cell_index(self, points: np.ndarray, binning: Binning = "floor") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points (N, 3) in the BEV frame -> (row, col, valid). Invalid = outside radius or height range (floor), or
        outside [0, N) after truncation ("truncate", the module docstring)."""
        points = np.asarray(points, dtype=np.float64)  # the reference always bins in float64
        z = points[:, 2]
        if binning == "truncate":
            with np.errstate(invalid="ignore"):
                theta = np.arctan2(points[:, 1], points[:, 0])  # (-π, π], not wrapped
                r = np.hypot(points[:, 0], points[:, 1])
                col = bin_coordinate((theta + math.pi) / self.azimuth_step, binning)
                row = bin_coordinate((r - self.r_min) / self.radius_step, binning)
                zi = bin_coordinate((z - self.z_min) / (self.z_max - self.z_min), binning)
                valid = (col >= 0) & (col < self.n_azimuth) & (row >= 0) & (row < self.n_radius) & (zi == 0)
            return (np.where(valid, row, 0).astype(np.int64), np.where(valid, col, 0).astype(np.int64), valid)
        theta, r = self.to_polar(points[:, :2])
        col = bin_coordinate((theta + math.pi) / self.azimuth_step, binning).astype(np.int64)
        col = np.clip(col, 0, self.n_azimuth - 1)  # θ = π - ε may round to N_θ
        row = np.floor((r - self.r_min) / self.radius_step).astype(np.int64)
        valid = (r >= self.r_min) & (row < self.n_radius) & (row >= 0) & (z >= self.z_min) & (z < self.z_max)
        return row, col, valid

    def cell_centres(self) -> np.ndarray:
        """(N_r, N_θ, 2) Cartesian xy of every cell centre."""
        theta = -math.pi + (np.arange(self.n_azimuth) + 0.5) * self.azimuth_step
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

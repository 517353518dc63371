"""BEV grids: the polar grid (azimuth × radius) and the Cartesian grid (x × y). See docs/conventions.md.

A BEV feature map is a tensor (B, C, rows, cols):
- polar:     rows = radius bins (N_r), cols = azimuth bins (N_θ). Column i covers the half-open azimuth
             interval [-π + iΔθ, -π + (i+1)Δθ), row j the radius interval [r_min + jΔr, r_min + (j+1)Δr).
             θ = atan2(y, x) ∈ [-π, π); azimuth 0 (+x, forward) is at the left edge of column N_θ/2.
- Cartesian: rows = y bins (N_y), cols = x bins (N_x). Column i covers [x_min + iΔx, x_min + (i+1)Δx),
             row j covers [y_min + jΔy, y_min + (j+1)Δy).
Indices are floor((value - lower) / step); cell centres are lower + (index + 0.5) · step. Both grids have
one height bin [z_min, z_max) that is collapsed (sum) by the view transformer.

The functions here are numpy (float64) references; the model has torch equivalents tested against them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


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

    def cell_index(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points (N, 3) in the BEV frame -> (row, col, valid). Invalid = outside radius or height range."""
        points = np.asarray(points, dtype=np.float64)  # the reference always bins in float64
        theta, r = self.to_polar(points[:, :2])
        col = np.floor((theta + math.pi) / self.azimuth_step).astype(np.int64)
        col = np.clip(col, 0, self.n_azimuth - 1)  # θ = π - ε may round to N_θ
        row = np.floor((r - self.r_min) / self.radius_step).astype(np.int64)
        z = points[:, 2]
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

    def cell_index(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points (N, 3) in the BEV frame -> (row, col, valid)."""
        points = np.asarray(points, dtype=np.float64)  # the reference always bins in float64
        col = np.floor((points[:, 0] - self.x_min) / self.x_step).astype(np.int64)
        row = np.floor((points[:, 1] - self.y_min) / self.y_step).astype(np.int64)
        z = points[:, 2]
        valid = (col >= 0) & (col < self.n_x) & (row >= 0) & (row < self.n_y) & (z >= self.z_min) & (z < self.z_max)
        return row, col, valid

    def cell_centres(self) -> np.ndarray:
        """(N_y, N_x, 2) xy of every cell centre."""
        x = self.x_min + (np.arange(self.n_x) + 0.5) * self.x_step
        y = self.y_min + (np.arange(self.n_y) + 0.5) * self.y_step
        yy, xx = np.meshgrid(y, x, indexing="ij")
        return np.stack([xx, yy], axis=-1)


BEVGrid = PolarGrid | CartesianGrid

"""A static synthetic world in global coordinates, rendered into BEV maps seen from given BEV frames.

A BEV map of frame `global_T_bev` holds, at every cell centre c (the convention of pooling and heads), the
value of a world function at global_T_bev · c (z = 0): an honest stand-in for what a BEV encoder sees of a
static world. Aligning frame a's map to frame b must then reproduce frame b's map up to interpolation error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from polarbevdet.data.loading.augment import BDAParams, bev_T_ego_matrix
from polarbevdet.geometry.grids import BEVGrid, PolarGrid
from polarbevdet.geometry.grids_torch import cell_centres
from polarbevdet.model.temporal.align import transform_xy


def ego_pose(x: float, y: float, yaw: float) -> torch.Tensor:
    """global_T_ego (4, 4) float64 of a planar pose."""
    m = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    m[0, 0], m[0, 1], m[1, 0], m[1, 1] = c, -s, s, c
    m[0, 3], m[1, 3] = x, y
    return m


def global_T_bev(global_T_ego: torch.Tensor, bda: BDAParams = BDAParams(), origin=(0.0, 0.0)) -> torch.Tensor:
    """As the dataset: global_T_bev = global_T_ego @ inv(BDA · T(-origin)) (not rigid under BDA)."""
    bev_T_ego = bev_T_ego_matrix(bda, np.array([origin[0], origin[1], 0.0]))
    return global_T_ego @ torch.from_numpy(np.linalg.inv(bev_T_ego))


@dataclass(frozen=True)
class WaveField:
    """f(p) = Σ_k a_k cos(k_k · p + φ_k): smooth, with known bounds on its derivatives."""

    wavelength: float  # the shortest wavelength (m)
    channels: int = 2
    waves: int = 6
    seed: int = 0

    def _params(self):
        g = torch.Generator().manual_seed(self.seed)
        n = self.channels * self.waves
        angle = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
        length = self.wavelength * (1.0 + torch.rand(n, generator=g, dtype=torch.float64))  # [λ, 2λ)
        phase = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
        k = (2 * math.pi / length)[:, None] * torch.stack([torch.cos(angle), torch.sin(angle)], dim=1)  # n, 2
        return k, phase, 1.0 / math.sqrt(self.waves)

    @property
    def amplitude_sum(self) -> float:
        """Σ|a_k| per channel: bounds |f|; |∇f| ≤ k_max Σ|a|; second directional derivatives ≤ k_max² Σ|a|."""
        return math.sqrt(self.waves)

    @property
    def k_max(self) -> float:
        return 2 * math.pi / self.wavelength

    def __call__(self, xy: torch.Tensor) -> torch.Tensor:
        """xy (..., 2) global -> (..., C)."""
        k, phase, a = self._params()
        waves = torch.cos(xy.to(torch.float64) @ k.T + phase) * a  # ..., C·W
        return waves.reshape(*xy.shape[:-1], self.channels, self.waves).sum(-1)


@dataclass(frozen=True)
class Blobs:
    """Gaussian blobs (objects) at fixed global positions, one channel."""

    centres: torch.Tensor  # K, 2 global
    sigma: float = 2.5

    def __call__(self, xy: torch.Tensor) -> torch.Tensor:
        d2 = ((xy.to(torch.float64)[..., None, :] - self.centres) ** 2).sum(-1)  # ..., K
        return torch.exp(-0.5 * d2 / self.sigma**2).sum(-1, keepdim=True)  # ..., 1


def render(grid: BEVGrid, world, g_T_bev: torch.Tensor) -> torch.Tensor:
    """BEV maps of `world` seen from frames g_T_bev (B, 4, 4) or (4, 4): (B, C, rows, cols) float64."""
    poses = g_T_bev.reshape(-1, 4, 4).to(torch.float64)
    rows, cols = grid.shape
    centres = cell_centres(grid, torch.float64).reshape(1, rows * cols, 2)  # 1, R·C, 2
    values = world(transform_xy(poses, centres))  # B, R·C, C
    return values.permute(0, 2, 1).reshape(poses.shape[0], -1, rows, cols)


def interpolation_bound(grid: BEVGrid, wave: WaveField, scale: float = 1.0) -> float:
    """Bilinear interpolation error bound (1/8)(h_u² sup|f_uu| + h_v² sup|f_vv|) in the grid's own coordinates.

    Polar: f_rr ≤ k²A, f_θθ ≤ r²k²A + r k A (chain rule for f(r cos θ, r sin θ)); Cartesian: f_xx, f_yy ≤ k²A.
    `scale`: the BEV scale of the sampled frame (BDA scale s shrinks metres per cell by 1/s).
    """
    k, a = wave.k_max / scale, wave.amplitude_sum
    if isinstance(grid, PolarGrid):
        r = grid.r_max
        return (grid.azimuth_step**2 * (r * r * k * k * a + r * k * a) + grid.radius_step**2 * k * k * a) / 8
    return (grid.x_step**2 + grid.y_step**2) * k * k * a / 8

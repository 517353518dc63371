"""The LSS view transformer with one code path for the polar and the Cartesian grid (paper §"Polar View Transformer").

lift:  frustum points (u, v, d) of every feature cell and depth bin -> BEV frame (`frustum.frustum_to_bev`);
bin:   BEV point -> grid cell (polar: θ = atan2(y, x), r = |xy|; Cartesian: x, y), height range collapsed; by
       floor (θ = π wraps to column 0) or the authors' truncation (`binning="truncate"`, `grids_torch.cell_index`);
       on a partial azimuth range [θ0, θ1) the points beyond either end fall outside the grid (dropped, like
       points beyond r_max);
splat: out[b, :, cell] = Σ depth · context over the points of the cell (sum pooling, paper eq. 4–5, `bev_pool`).

The binning (a `PoolingPlan`) depends only on the geometry values. It is cached, keyed on the exact values of
pix_T_cam, post_T_img and bev_T_cam (and their shapes, device, grid and frustum), never on tensor identity, so
a geometry tensor modified in place, or a new augmentation, always rebuilds it. With random image/BEV augmentation
every training step misses (the cost is one plan build, see scripts/bench_pooling.py); repeated inference on a
fixed rig, benchmarks and the revolve test's unchanged views hit.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn

from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.geometry.grids import BINNINGS, BEVGrid, Binning, CartesianGrid, PolarGrid
from polarbevdet.geometry.grids_torch import flat_cell_index
from polarbevdet.model.bev_pool import PoolingPlan, bev_pool, bev_pool_naive, make_plan
from polarbevdet.model.frustum import DepthBins, Placement, frustum_to_bev, make_frustum


class ViewTransformer(nn.Module):
    """Depth probabilities × context features -> BEV feature map (B, C, rows, cols) on `grid`.

    Args:
        grid: PolarGrid (rows = radius, cols = azimuth) or CartesianGrid (rows = y, cols = x).
        depth_bins: the D depth values of the depth distribution.
        image_size: (H, W) of the augmented network input, in pixels.
        feature_size: (Hf, Wf) of the depth/context maps.
        fast_pooling: sparse-product pooling (True) or the materialising reference (False).
        cache_plan: keep the binning of the last `cache_size` geometries.
        frustum_placement: "centre" (feature-cell centres) or "official" (end-aligned linspace); see frustum.py.
        binning: "floor" or "truncate" (the authors' `.long()`), `geometry.grids_torch.cell_index`.
    """

    def __init__(
        self,
        *,
        grid: BEVGrid,
        depth_bins: DepthBins,
        image_size: tuple[int, int],
        feature_size: tuple[int, int],
        fast_pooling: bool = True,
        cache_plan: bool = True,
        frustum_placement: Placement = "centre",
        cache_size: int = 1,
        binning: Binning = "floor",
    ) -> None:
        super().__init__()
        if not isinstance(grid, (PolarGrid, CartesianGrid)):
            raise TypeError(f"grid must be a PolarGrid or CartesianGrid, got {type(grid).__name__}")
        if binning not in BINNINGS:
            raise ValueError(f"binning '{binning}': expected one of {', '.join(BINNINGS)}")
        self.binning = binning
        self.grid = grid
        self.depth_bins = depth_bins
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.feature_size = (int(feature_size[0]), int(feature_size[1]))
        self.fast_pooling = fast_pooling
        self.cache_plan = cache_plan
        self.frustum_placement = frustum_placement
        self.cache_size = max(1, int(cache_size))
        # float64 master copy, deliberately not a buffer: module.half()/.float() must not round it.
        self._frustum = make_frustum(self.image_size, self.feature_size, depth_bins, placement=frustum_placement)
        self._cache: OrderedDict[tuple, PoolingPlan | torch.Tensor] = OrderedDict()
        self.cache_hits = 0
        self.cache_misses = 0

    @property
    def frustum(self) -> torch.Tensor:
        """(D, Hf, Wf, 3) frustum points (u, v, d), float64."""
        return self._frustum

    @property
    def out_shape(self) -> tuple[int, int]:
        return self.grid.shape

    def extra_repr(self) -> str:
        return (f"grid={self.grid}, depth_bins={self.depth_bins}, image_size={self.image_size}, "
                f"feature_size={self.feature_size}, fast_pooling={self.fast_pooling}, cache_plan={self.cache_plan}, "
                f"binning={self.binning}")

    # -- geometry ------------------------------------------------------------------------------------
    def bev_points(self, geometry: CameraGeometry) -> torch.Tensor:
        """(B, N, D, Hf, Wf, 3) float64 frustum points in the BEV frame."""
        return frustum_to_bev(self._frustum, geometry)

    @torch.no_grad()
    def cells(self, geometry: CameraGeometry) -> torch.Tensor:
        """(B, N, D, Hf, Wf) int64 grid cell row·cols + col of every frustum point, -1 outside the grid."""
        return flat_cell_index(self.grid, self.bev_points(geometry), self.binning)

    def plan(self, geometry: CameraGeometry) -> PoolingPlan:
        """The (cached) pooling plan of this geometry."""
        return self._lookup(geometry, want_plan=True)

    def clear_cache(self) -> None:
        self._cache.clear()

    def _key(self, geometry: CameraGeometry, want_plan: bool) -> tuple:
        parts = [geometry.pix_T_cam, geometry.post_T_img, geometry.bev_T_cam]
        values = torch.cat([p.detach().reshape(-1).to(torch.float64) for p in parts]).cpu()
        return (
            want_plan,
            str(geometry.bev_T_cam.device),
            tuple(tuple(p.shape) for p in parts),
            values.numpy().tobytes(),
            self.grid,
            self.depth_bins,
            self.image_size,
            self.feature_size,
            self.frustum_placement,
            self.binning,
        )

    def _lookup(self, geometry: CameraGeometry, want_plan: bool) -> PoolingPlan | torch.Tensor:
        key = self._key(geometry, want_plan) if self.cache_plan else None
        if key is not None and key in self._cache:
            self.cache_hits += 1
            self._cache.move_to_end(key)
            return self._cache[key]
        self.cache_misses += 1
        cells = self.cells(geometry)
        entry = make_plan(cells, self.grid.shape) if want_plan else cells
        if key is not None:
            self._cache[key] = entry
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return entry

    # -- forward -------------------------------------------------------------------------------------
    def forward(self, depth: torch.Tensor, context: torch.Tensor, geometry: CameraGeometry) -> torch.Tensor:
        """depth (B, N, D, Hf, Wf) probabilities, context (B, N, C, Hf, Wf) -> BEV (B, C, rows, cols)."""
        b, n = geometry.batch_size, geometry.num_cameras
        expected = (b, n, self.depth_bins.num_bins, *self.feature_size)
        if tuple(depth.shape) != expected:
            raise ValueError(f"depth has shape {tuple(depth.shape)}, expected (B, N, D, Hf, Wf) = {expected}")
        if context.dim() != 5 or tuple(context.shape[:2]) + tuple(context.shape[3:]) != (b, n, *self.feature_size):
            raise ValueError(f"context has shape {tuple(context.shape)}, expected (B, N, C, Hf, Wf) = ({b}, {n}, C, "
                             f"{self.feature_size[0]}, {self.feature_size[1]})")
        if self.fast_pooling:
            return bev_pool(depth, context, self._lookup(geometry, want_plan=True))
        return bev_pool_naive(depth, context, self._lookup(geometry, want_plan=False), self.grid.shape)

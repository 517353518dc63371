"""BEV pooling (paper eq. 4–5, "splat"): sum depth × context of every frustum point into its BEV cell.

For frustum point p = (b, n, d, h, w) falling in BEV cell c(p) (or outside the grid):

    out[b, :, c] = Σ_{p : c(p) = c} depth[b, n, d, h, w] · context[b, n, :, h, w]

Three implementations, all pure PyTorch, CPU and CUDA, differentiable w.r.t. depth and context:

- `bev_pool` (fast, the default): a sparse matrix product. Points of the same (cell, pixel) pair are merged, giving
  a sparse matrix A (B·cells × B·N·Hf·Wf) whose value at (c, q) is the sum of the depths of pixel q's points in c;
  then out = A @ F with F = context as (B·N·Hf·Wf, C). Backward: ∂F = Aᵀ @ G and, per pair,
  ∂A = ⟨G[c], F[q]⟩ (a sampled dense-dense product, `torch.sparse.sampled_addmm`), copied to every point of the
  pair. No tensor of size B·N·D·Hf·Wf·C exists at any time (138 MB per sample at the paper's size); the largest
  temporaries are the output and its gradient. The sparsity structure (both A and Aᵀ in CSR) is a `PoolingPlan`
  that depends only on the geometry, built once by `make_plan` and cached by the view transformer.
- `bev_pool_naive` (reference): materialise depth · context for every point inside the grid (P × C, ≈ 0.87 of
  B·N·D·Hf·Wf·C on the paper's grid), then `index_add_` into the cells. Obviously correct, memory-hungry;
  tests check the fast path against it (and against an explicit loop), gradients included.
- `bev_pool_cumsum` (baseline for scripts/bench_pooling.py): the Lift-Splat-Shoot "cumsum trick" — materialise,
  sort by cell, cumulative sum, differences at interval ends, and the LSS backward (gradient of each point = the
  gradient of its interval's cell).

The official code uses BEVDet's compiled bev_pool_v2 (ranks sorted by cell, one summation per interval); the
sum, not the mean, is pooled there too (facts §1, §3.5).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, fields

import torch

_HALF = (torch.float16, torch.bfloat16)


@dataclass(frozen=True)
class PoolingPlan:
    """Sparsity structure of the splat for one geometry (B samples × N cameras).

    Index tensors are int64, except the CSR structure (crow_*, col_*), int32 when the sizes allow it.

    P = number of frustum points inside the grid, K ≤ P = number of distinct (cell, pixel) pairs.
    Pixels are numbered q = (b·N + n)·Hf·Wf + h·Wf + w, cells b·rows·cols + row·cols + col.
    """

    depth_shape: tuple[int, int, int, int, int]  # B, N, D, Hf, Wf
    grid_shape: tuple[int, int]  # rows, cols
    cells: torch.Tensor  # B, N, D, Hf, Wf  cell row·cols + col of every frustum point, -1 = outside the grid
    point_depth: torch.Tensor  # P  flat index into depth (B·N·D·Hf·Wf) of every point inside the grid
    point_pair: torch.Tensor  # P  its (cell, pixel) pair, numbered in Aᵀ order
    crow_t: torch.Tensor  # B·N·Hf·Wf + 1  CSR rows of Aᵀ (pixels)
    col_t: torch.Tensor  # K  cell of each pair (sorted within each pixel)
    crow_a: torch.Tensor  # B·rows·cols + 1  CSR rows of A (cells)
    col_a: torch.Tensor  # K  pixel of each pair in A order (sorted within each cell)
    order_a: torch.Tensor  # K  A order -> Aᵀ order: pair order_a[k] is the k-th entry of A

    @property
    def num_points(self) -> int:
        return int(self.point_depth.shape[0])

    @property
    def num_pairs(self) -> int:
        return int(self.col_t.shape[0])

    @property
    def num_pixels(self) -> int:
        b, n, _, h, w = self.depth_shape
        return b * n * h * w

    @property
    def num_cells(self) -> int:
        return self.depth_shape[0] * self.grid_shape[0] * self.grid_shape[1]

    @property
    def device(self) -> torch.device:
        return self.cells.device

    def points_per_cell(self) -> torch.Tensor:
        """(B, rows, cols) number of frustum points in every BEV cell (grid density)."""
        b = self.depth_shape[0]
        ids = self.cells + torch.arange(b, device=self.device).view(b, 1, 1, 1, 1) * (self.num_cells // b)
        counts = torch.bincount(ids[self.cells >= 0], minlength=self.num_cells)
        return counts.view(b, *self.grid_shape)

    def to(self, device: torch.device | str) -> "PoolingPlan":
        moved = {f.name: getattr(self, f.name) for f in fields(self)}
        return PoolingPlan(**{k: v.to(device) if torch.is_tensor(v) else v for k, v in moved.items()})


@torch.no_grad()
def make_plan(cells: torch.Tensor, grid_shape: tuple[int, int]) -> PoolingPlan:
    """Build the sparse structure from the cell of every frustum point.

    cells: (B, N, D, Hf, Wf) int64 flat cell index row·cols + col in the grid of `grid_shape` = (rows, cols),
    or -1 for points outside the grid (see `polarbevdet.geometry.grids_torch.flat_cell_index`).
    Cost: one sort of each pixel's D cells, one stable sort of the K pairs by cell.
    """
    if cells.dim() != 5 or cells.dtype != torch.int64:
        raise ValueError(f"cells must be an int64 tensor (B, N, D, Hf, Wf), got {tuple(cells.shape)} {cells.dtype}")
    b, n, d, h, w = cells.shape
    rows, cols = int(grid_shape[0]), int(grid_shape[1])
    per_sample = rows * cols
    if cells.numel() and int(cells.max()) >= per_sample:
        raise ValueError(f"cells has index {int(cells.max())} outside a {rows} × {cols} grid")
    dev = cells.device
    num_pix, num_cells = b * n * h * w, b * per_sample
    c = cells.permute(0, 1, 3, 4, 2).reshape(num_pix, d)  # B·N·Hf·Wf, D  (pixel-major)
    sample = torch.arange(b, device=dev).repeat_interleave(n * h * w).unsqueeze(1)  # B·N·Hf·Wf, 1
    # int32 keys when they fit: torch's CPU sorts are several times faster on them (CSR indices too, below)
    small = max(num_pix, num_cells + 1, b * n * d * h * w) < 2**31 - 1
    index_dtype = torch.int32 if small else torch.int64
    key = torch.where(c >= 0, c + sample * per_sample, torch.full_like(c, num_cells)).to(index_dtype)  # outside last
    key, depth_bin = torch.sort(key, dim=1)  # B·N·Hf·Wf, D
    inside = key < num_cells
    first = inside.clone()
    first[:, 1:] &= key[:, 1:] != key[:, :-1]  # first point of each (cell, pixel) pair
    pair = torch.cumsum(first.reshape(-1), 0) - 1  # B·N·Hf·Wf·D
    crow_t = _crow(first.sum(dim=1))
    col_t = key[first]  # K
    q = torch.arange(num_pix, device=dev).unsqueeze(1)  # B·N·Hf·Wf, 1
    depth_index = ((q // (h * w)) * d + depth_bin) * (h * w) + q % (h * w)  # B·N·Hf·Wf, D
    order_a = torch.sort(col_t, stable=True).indices  # K  (pixel order is kept within each cell)
    pixel_of_pair = torch.repeat_interleave(torch.arange(num_pix, device=dev), crow_t[1:] - crow_t[:-1])  # K
    crow_a = _crow(torch.bincount(col_t, minlength=num_cells))
    # CSR structure in int32 when it fits: MKL / cuSPARSE work in int32, int64 indices are converted per call
    csr = lambda t: t.to(index_dtype)  # noqa: E731
    return PoolingPlan(
        depth_shape=(b, n, d, h, w),
        grid_shape=(rows, cols),
        cells=cells,
        point_depth=depth_index[inside],
        point_pair=pair.view(num_pix, d)[inside],
        crow_t=csr(crow_t),
        col_t=csr(col_t),
        crow_a=csr(crow_a),
        col_a=csr(pixel_of_pair[order_a]),
        order_a=order_a,
    )


def _crow(counts: torch.Tensor) -> torch.Tensor:
    return torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)])


def _csr(crow: torch.Tensor, col: torch.Tensor, values: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    with warnings.catch_warnings():  # "Sparse CSR tensor support is in beta state"
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, col, values, size, check_invariants=False)


class _SparseSplat(torch.autograd.Function):
    """out (B·cells, C) = A(depth) @ F, with the custom backward described in the module docstring."""

    @staticmethod
    def forward(ctx, depth_flat: torch.Tensor, feat: torch.Tensor, plan: PoolingPlan) -> torch.Tensor:
        with torch.autocast(device_type=feat.device.type, enabled=False):
            vals_t = feat.new_zeros(plan.num_pairs).index_add_(0, plan.point_pair, depth_flat[plan.point_depth])  # K
            if plan.num_pairs == 0:  # no point inside the grid (sparse kernels may reject nnz = 0)
                out = feat.new_zeros(plan.num_cells, feat.shape[1])
            else:
                a = _csr(plan.crow_a, plan.col_a, vals_t[plan.order_a], (plan.num_cells, plan.num_pixels))
                out = a @ feat  # B·cells, C
        ctx.save_for_backward(vals_t, feat)
        ctx.plan = plan
        return out

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        vals_t, feat = ctx.saved_tensors
        plan: PoolingPlan = ctx.plan
        grad_out = grad_out.contiguous()  # B·cells, C
        grad_depth = grad_feat = None
        if plan.num_pairs == 0:
            b, n, d, h, w = plan.depth_shape
            return (feat.new_zeros(b * n * d * h * w) if ctx.needs_input_grad[0] else None,
                    torch.zeros_like(feat) if ctx.needs_input_grad[1] else None, None)
        with torch.autocast(device_type=feat.device.type, enabled=False):
            if ctx.needs_input_grad[1]:
                a_t = _csr(plan.crow_t, plan.col_t, vals_t, (plan.num_pixels, plan.num_cells))
                grad_feat = a_t @ grad_out  # B·N·Hf·Wf, C
            if ctx.needs_input_grad[0]:
                mask = _csr(plan.crow_t, plan.col_t, vals_t, (plan.num_pixels, plan.num_cells))  # values unused
                grad_pairs = torch.sparse.sampled_addmm(mask, feat, grad_out.t(), beta=0.0).values()  # K: F[q]·G[c]
                b, n, d, h, w = plan.depth_shape
                grad_depth = feat.new_zeros(b * n * d * h * w)
                grad_depth[plan.point_depth] = grad_pairs[plan.point_pair]  # each point once: no accumulation
        return grad_depth, grad_feat, None


def bev_pool(depth: torch.Tensor, context: torch.Tensor, plan: PoolingPlan) -> torch.Tensor:
    """Fast splat. depth (B, N, D, Hf, Wf), context (B, N, C, Hf, Wf) -> BEV (B, C, rows, cols).

    Computes in float32 for float16/bfloat16 inputs (and returns float32), otherwise in the inputs' dtype.
    """
    _check(depth, context, plan.depth_shape)
    if plan.device != depth.device:
        raise ValueError(f"the plan is on {plan.device}, the inputs on {depth.device} (use plan.to(device))")
    dtype = _compute_dtype(depth, context)
    b, n, c, h, w = context.shape
    feat = context.to(dtype).permute(0, 1, 3, 4, 2).reshape(b * n * h * w, c)  # B·N·Hf·Wf, C
    out = _SparseSplat.apply(depth.to(dtype).reshape(-1), feat, plan)  # B·cells, C
    rows, cols = plan.grid_shape
    return out.view(b, rows, cols, c).permute(0, 3, 1, 2).contiguous()  # B, C, rows, cols


def bev_pool_naive(
    depth: torch.Tensor, context: torch.Tensor, cells: torch.Tensor, grid_shape: tuple[int, int]
) -> torch.Tensor:
    """Reference splat: materialise the frustum feature depth·context of every point inside the grid (P × C),
    then `index_add_` it into its cell — the plain-PyTorch replacement of bev_pool_v2 (facts §1). Same I/O as
    `bev_pool`; cells: (B, N, D, Hf, Wf) int64 cell index row·cols + col, -1 = outside the grid.
    """
    _check(depth, context, tuple(cells.shape))
    dtype = _compute_dtype(depth, context)
    b, n, c, h, w = context.shape
    d = depth.shape[2]
    rows, cols = grid_shape
    p = (cells.reshape(-1) >= 0).nonzero().squeeze(1)  # P  flat index (b, n, d, h, w) of the points inside
    pixel = (p // (d * h * w)) * (h * w) + p % (h * w)  # P  (b·N + n)·Hf·Wf + h·Wf + w
    target = cells.reshape(-1)[p] + (p // (n * d * h * w)) * (rows * cols)  # P  b·rows·cols + cell
    feat = context.to(dtype).permute(0, 1, 3, 4, 2).reshape(b * n * h * w, c)  # B·N·Hf·Wf, C
    # index_select rather than [] indexing: its backward is index_add_, not the much slower index_put_(accumulate)
    frustum_feat = depth.to(dtype).reshape(-1).index_select(0, p).unsqueeze(1) * feat.index_select(0, pixel)  # P, C
    out = frustum_feat.new_zeros(b * rows * cols, c).index_add_(0, target, frustum_feat)  # B·cells, C
    return out.view(b, rows, cols, c).permute(0, 3, 1, 2).contiguous()  # B, C, rows, cols


@dataclass(frozen=True)
class CumsumOrder:
    """Points sorted by cell for the LSS cumsum trick (LSS sorts in every forward; cache it to compare fairly)."""

    point_depth: torch.Tensor  # P  flat depth index of each point, sorted by cell
    point_pixel: torch.Tensor  # P  its pixel
    ranks: torch.Tensor  # P  its cell b·rows·cols + row·cols + col (non-decreasing)


@torch.no_grad()
def cumsum_order(cells: torch.Tensor, grid_shape: tuple[int, int]) -> CumsumOrder:
    """Sort the frustum points of `cells` (B, N, D, Hf, Wf) by cell, as Lift-Splat-Shoot's voxel pooling does."""
    b, n, d, h, w = cells.shape
    flat = cells.reshape(-1)
    p = (flat >= 0).nonzero().squeeze(1)  # P
    ranks = flat[p] + (p // (n * d * h * w)) * (grid_shape[0] * grid_shape[1])  # P  b·rows·cols + cell
    ranks, order = torch.sort(ranks)
    p = p[order]
    pixel = (p // (d * h * w)) * (h * w) + p % (h * w)  # P  (b·N + n)·Hf·Wf + h·Wf + w
    return CumsumOrder(point_depth=p, point_pixel=pixel, ranks=ranks)


class _QuickCumsum(torch.autograd.Function):
    """LSS: x (P, C) sorted by rank -> per-interval sums (U, C); backward: each point gets its interval's gradient."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, ranks: torch.Tensor) -> torch.Tensor:
        x = x.cumsum(0)  # P, C
        kept = torch.ones(x.shape[0], device=x.device, dtype=torch.bool)
        kept[:-1] = ranks[1:] != ranks[:-1]  # last point of each interval
        x = x[kept]  # U, C
        x = torch.cat([x[:1], x[1:] - x[:-1]])  # U, C
        ctx.save_for_backward(kept)
        return x

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (kept,) = ctx.saved_tensors
        back = torch.cumsum(kept, 0)  # P
        back[kept] -= 1
        return grad[back], None  # P, C


def bev_pool_cumsum(
    depth: torch.Tensor,
    context: torch.Tensor,
    cells: torch.Tensor,
    grid_shape: tuple[int, int],
    order: CumsumOrder | None = None,
) -> torch.Tensor:
    """Lift-Splat-Shoot's cumsum trick (baseline). Same I/O as `bev_pool_naive`; `order` = cached `cumsum_order`."""
    _check(depth, context, tuple(cells.shape))
    order = order if order is not None else cumsum_order(cells, grid_shape)
    dtype = _compute_dtype(depth, context)
    b, n, c, h, w = context.shape
    rows, cols = grid_shape
    feat = context.to(dtype).permute(0, 1, 3, 4, 2).reshape(b * n * h * w, c)  # B·N·Hf·Wf, C
    x = depth.to(dtype).reshape(-1).index_select(0, order.point_depth).unsqueeze(1)  # P, 1
    x = x * feat.index_select(0, order.point_pixel)  # P, C  (materialised, sorted by cell)
    x = _QuickCumsum.apply(x, order.ranks)  # U, C
    kept = torch.ones_like(order.ranks, dtype=torch.bool)
    kept[:-1] = order.ranks[1:] != order.ranks[:-1]
    out = x.new_zeros(b * rows * cols, c).index_copy(0, order.ranks[kept], x)  # B·cells, C
    return out.view(b, rows, cols, c).permute(0, 3, 1, 2).contiguous()  # B, C, rows, cols


def _compute_dtype(depth: torch.Tensor, context: torch.Tensor) -> torch.dtype:
    dtype = torch.promote_types(depth.dtype, context.dtype)
    return torch.float32 if dtype in _HALF else dtype


def _check(depth: torch.Tensor, context: torch.Tensor, depth_shape: tuple[int, ...]) -> None:
    if tuple(depth.shape) != tuple(depth_shape):
        raise ValueError(f"depth has shape {tuple(depth.shape)}, the plan/cells expect (B, N, D, Hf, Wf) = "
                         f"{tuple(depth_shape)}")
    b, n, _, h, w = depth_shape
    if context.dim() != 5 or (context.shape[0], context.shape[1], context.shape[3], context.shape[4]) != (b, n, h, w):
        raise ValueError(f"context has shape {tuple(context.shape)}, expected (B, N, C, Hf, Wf) with "
                         f"B, N, Hf, Wf = {b}, {n}, {h}, {w}")

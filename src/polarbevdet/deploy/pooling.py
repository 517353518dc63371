"""The splat for export: out[b, :, cell] = Σ depth · context, as ScatterElements(reduction="add") + MatMul.

The model's fast pooling (`model.bev_pool.bev_pool`) is a sparse matrix product over a plan built from the
geometry with sorts and CSR structures: nothing ONNX has. Here the same product is written densely per sample:

    A[b, cell, pixel] = Σ_d depth[b, n, d, h, w] over the depth bins d whose point falls in `cell`
                        (pixel = n·Hf·Wf + h·Wf + w; points outside the grid go to an extra row, dropped)
    out[b] = A[b] @ context[b]   (cells × pixels) @ (pixels × C)

A is filled by one 1-D `ScatterElements(reduction="add")` of the P = N·D·Hf·Wf depth values per sample (duplicates
accumulate) and contracted by one batched `MatMul`. Why not one `ScatterND(reduction="add")` of the P × C rows
depth · context: ONNX Runtime's CPU ScatterND runs its updates in parallel without guarding duplicate rows, so with
more than one intra-op thread it loses updates (measured on onnxruntime 1.32: BEV cells off by up to 30 between two
runs of the same input); its ScatterElements is sequential and exact. Cost: A holds cells × N·Hf·Wf floats per
sample (17 MiB for the tiny presets, 264 MiB for the paper's 256 × 64 grid and 6 × 16 × 44 features) and the MatMul
cells × pixels × C multiply-adds (scripts/bench_inference.py measures both).

`cells` come from the graph (`graph_ops.flat_cell_index` of the frustum, recomputed from the geometry inputs every
call) or, with `--fixed-geometry`, are the model's own cells of one calibration stored as a constant (the "LSS
accelerate" trick: no geometry work at run time, wrong cells for any other calibration).
"""

from __future__ import annotations

import torch


def scatter_index(cells: torch.Tensor, grid_shape: tuple[int, int]) -> torch.Tensor:
    """cells (B, N, D, Hf, Wf) int64 (-1 outside) -> (B·N·D·Hf·Wf,) flat index into A (B, cells + 1, N·Hf·Wf):
    ((b·(cells + 1) + cell)·N·Hf·Wf + pixel), points outside the grid in row `cells` (the extra row)."""
    b, n, d, hf, wf = cells.shape
    per_sample = int(grid_shape[0]) * int(grid_shape[1])
    q = n * hf * wf  # pixels of one sample
    pixel = (torch.arange(n, dtype=torch.int64).view(1, n, 1, 1, 1) * (hf * wf)
             + torch.arange(hf * wf, dtype=torch.int64).view(1, 1, 1, hf, wf))  # 1, N, 1, Hf, Wf
    row = torch.where(cells >= 0, cells, torch.full_like(cells, per_sample))  # B, N, D, Hf, Wf
    sample = torch.arange(b, dtype=torch.int64).view(b, 1, 1, 1, 1) * (per_sample + 1)
    return ((sample + row) * q + pixel).reshape(-1)


def splat(depth: torch.Tensor, context: torch.Tensor, index: torch.Tensor,
          grid_shape: tuple[int, int]) -> torch.Tensor:
    """depth (B, N, D, Hf, Wf), context (B, N, C, Hf, Wf) float32, index (`scatter_index`) -> BEV (B, C, rows, cols)."""
    b, n, d, hf, wf = depth.shape
    c = context.shape[2]
    rows, cols = int(grid_shape[0]), int(grid_shape[1])
    q = n * hf * wf
    a = torch.zeros(b * (rows * cols + 1) * q, dtype=depth.dtype).scatter_add(0, index, depth.reshape(-1))
    a = a.reshape(b, rows * cols + 1, q)[:, : rows * cols]  # B, cells, N·Hf·Wf
    feat = context.permute(0, 1, 3, 4, 2).reshape(b, q, c)  # B, N·Hf·Wf, C
    out = a @ feat  # B, cells, C
    return out.reshape(b, rows, cols, c).permute(0, 3, 1, 2)  # B, C, rows, cols

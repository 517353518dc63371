"""The export's splat (deploy.pooling) equals the model's pooling, in PyTorch and in ONNX Runtime, deterministically."""

from __future__ import annotations

import io
import warnings

import numpy as np
import pytest
import torch

from polarbevdet.deploy.pooling import scatter_index, splat
from polarbevdet.model.bev_pool import bev_pool, bev_pool_naive, make_plan

ort = pytest.importorskip("onnxruntime")


def _case(b=2, n=3, d=9, h=4, w=6, c=5, grid=(7, 11), seed=0, outside=0.3):
    """Random depth/context and cells with many duplicates (a small grid) and points outside it."""
    g = torch.Generator().manual_seed(seed)
    depth = torch.rand(b, n, d, h, w, generator=g).softmax(dim=2)
    context = torch.randn(b, n, c, h, w, generator=g)
    cells = torch.randint(0, grid[0] * grid[1], (b, n, d, h, w), generator=g)
    cells[torch.rand(cells.shape, generator=g) < outside] = -1
    return depth, context, cells, grid


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_splat_equals_the_models_pooling(seed):
    depth, context, cells, grid = _case(seed=seed)
    out = splat(depth, context, scatter_index(cells, grid), grid)
    assert torch.allclose(out, bev_pool_naive(depth, context, cells, grid), atol=1e-5, rtol=1e-5)
    assert torch.allclose(out, bev_pool(depth, context, make_plan(cells, grid)), atol=1e-5, rtol=1e-5)


def test_splat_edge_cases():
    depth, context, cells, grid = _case(seed=3)
    empty = torch.full_like(cells, -1)  # every point outside: zeros
    assert torch.equal(splat(depth, context, scatter_index(empty, grid), grid), torch.zeros(2, 5, *grid))
    one = torch.zeros_like(cells)  # every point in cell 0 of its sample: the whole sum there
    out = splat(depth, context, scatter_index(one, grid), grid)
    want = (depth.sum(dim=2, keepdim=True) * context).sum(dim=(1, 3, 4))  # B, C
    assert torch.allclose(out[:, :, 0, 0], want, atol=1e-4) and float(out[:, :, 1:].abs().sum()) == 0.0


def test_splat_in_onnx_runtime_is_exact_and_deterministic_with_threads():
    depth, context, cells, grid = _case(b=1, n=6, d=40, h=8, w=22, c=16, grid=(32, 64), seed=4, outside=0.1)

    class Splat(torch.nn.Module):
        def forward(self, dep, ctx, cel):
            return splat(dep, ctx, scatter_index(cel, grid), grid)

    f = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(Splat(), (depth, context, cells), f, dynamo=False, opset_version=17)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    sess = ort.InferenceSession(f.getvalue(), so, providers=["CPUExecutionProvider"])
    feed = {i.name: a.numpy() for i, a in zip(sess.get_inputs(), (depth, context, cells))}
    ref = bev_pool_naive(depth, context, cells, grid).numpy()
    first = sess.run(None, feed)[0]
    assert np.abs(first - ref).max() < 1e-5
    for _ in range(30):  # ScatterND(reduction="add") loses updates across threads here; this formulation must not
        assert np.array_equal(sess.run(None, feed)[0], first)

"""The export's float64 geometry (deploy.graph_ops) equals the model's, in PyTorch and in ONNX Runtime."""

from __future__ import annotations

import io
import math
import warnings

import numpy as np
import pytest
import torch

from polarbevdet.deploy import graph_ops
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.geometry.grids_torch import flat_cell_index
from polarbevdet.model.frustum import DepthBins, frustum_to_bev, make_frustum, reference_rig_geometry

ort = pytest.importorskip("onnxruntime")

PARTIAL_GRIDS = [  # the authors' Waymo grid (±0.64π, 0-75 m) and one across ±π (behind the ego)
    PolarGrid(n_azimuth=256, n_radius=96, r_max=75.0, z_min=-3, z_max=4, theta_min=-0.64 * math.pi,
              theta_max=0.64 * math.pi),
    PolarGrid(n_azimuth=64, n_radius=16, r_min=1.0, r_max=40.0, theta_min=0.5 * math.pi, theta_max=1.5 * math.pi)]
GRIDS = [PolarGrid(n_azimuth=256, n_radius=64), PolarGrid(n_azimuth=128, n_radius=32, r_min=1.0, z_min=-3, z_max=5),
         CartesianGrid(n_x=128, n_y=128), CartesianGrid(n_x=64, n_y=32, x_min=-20, x_max=44, y_min=-8, y_max=8),
         *PARTIAL_GRIDS]


def _in_ort(fn, *args: torch.Tensor):
    """fn(*args) exported (TorchScript exporter, opset 17) and run in ONNX Runtime -> numpy outputs."""
    class Wrap(torch.nn.Module):
        def forward(self, *xs):
            return fn(*xs)

    f = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(Wrap(), args, f, dynamo=False, opset_version=17)
    sess = ort.InferenceSession(f.getvalue(), providers=["CPUExecutionProvider"])
    return sess.run(None, {i.name: a.numpy() for i, a in zip(sess.get_inputs(), args)})


def _adversarial_xy(n: int = 20000, seed: int = 0) -> torch.Tensor:
    """Random xy over 1e-6 .. 100 m, plus the axes, ±0, the seam (θ = ±π) and points a hair off it."""
    g = torch.Generator().manual_seed(seed)
    r = 10 ** (torch.rand(n, generator=g, dtype=torch.float64) * 8 - 6)
    t = (torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    xy = torch.stack([r * torch.cos(t), r * torch.sin(t)], dim=1)
    special = torch.tensor([[1, 0], [-1, 0], [0, 1], [0, -1], [-1, 0.0], [-1, -0.0], [-5, 1e-300], [-5, -1e-300],
                            [-50, 1e-12], [-50, -1e-12], [3, 3], [-3, -3], [1e-8, -1e-8], [40, -1e-15]],
                           dtype=torch.float64)
    return torch.cat([xy, special])


def test_atan2_is_float64_accurate_in_torch_and_onnx_runtime():
    xy = torch.cat([_adversarial_xy(), torch.tensor([[-0.0, 1.0], [-0.0, -1.0], [0.0, -0.0], [0.0, 0.0]],
                                                     dtype=torch.float64)])
    ref = torch.atan2(xy[:, 1], xy[:, 0])
    mine = graph_ops.atan2(xy[:, 1], xy[:, 0])

    def angle_error(a, b) -> float:  # ±π are the same direction
        d = np.remainder(np.asarray(a) - np.asarray(b) + math.pi, 2 * math.pi) - math.pi
        return float(np.abs(d).max())

    assert angle_error(mine, ref) < 4e-15
    assert bool(((mine >= -math.pi) & (mine <= math.pi)).all())
    (ort_out,) = _in_ort(lambda y, x: graph_ops.atan2(y, x), xy[:, 1].contiguous(), xy[:, 0].contiguous())
    assert ort_out.dtype == np.float64
    assert angle_error(ort_out, ref.numpy()) < 4e-15
    assert float(ort_out[-2]) == 0.0 and float(ort_out[-1]) == 0.0  # the origin, as torch.atan2
    # the float32 seed alone is 1e-7 off: the Newton step is what makes it float64
    seed = torch.atan2(xy[:, 1].float(), xy[:, 0].float()).double()
    assert float((seed - ref).abs().max()) > 1e-8


def test_polar_wraps_into_minus_pi_pi():
    xy = _adversarial_xy()
    theta, r = graph_ops.to_polar(xy)
    assert bool(((theta >= -math.pi) & (theta < math.pi)).all())
    assert torch.allclose(r, torch.hypot(xy[:, 0], xy[:, 1]), rtol=1e-15, atol=0)
    assert float(theta[-10]) == -math.pi  # atan2(+0, -1) = π goes to -π, as the grids do


def _grid_id(g) -> str:
    return f"{g.kind}-{g.shape}" + ("" if g.kind != "polar" or g.periodic else f"-from-{g.theta_min:.2f}")


@pytest.mark.parametrize("grid", GRIDS, ids=_grid_id)
def test_cell_index_equals_the_models_binning(grid):
    g = torch.Generator().manual_seed(1)
    n = 60000
    pts = torch.cat([torch.rand(n, 2, generator=g, dtype=torch.float64) * 140 - 70,
                     torch.rand(n, 1, generator=g, dtype=torch.float64) * 30 - 15], dim=1)
    centres = torch.from_numpy(grid.cell_centres()).reshape(-1, 2)
    # edge cases: near cell edges (1e-10 of a cell: inside the model's numpy re-binning band), z limits, NaN
    step = (grid.azimuth_step if grid.kind == "polar" else grid.x_step)
    if grid.kind == "polar":
        theta = torch.atan2(centres[:, 1], centres[:, 0]) + 0.5 * step * (1 - 1e-10)
        rad = torch.hypot(centres[:, 0], centres[:, 1])
        edge = torch.stack([rad * torch.cos(theta), rad * torch.sin(theta)], dim=1)
    else:
        edge = centres + 0.5 * step * (1 - 1e-10)
    z = torch.full((edge.shape[0], 1), 0.0, dtype=torch.float64)
    special = torch.tensor([[1, 1, grid.z_min], [1, 1, grid.z_max], [1, 1, float("nan")], [float("inf"), 0, 0],
                            [-10, 0, 0], [-10, -0.0, 0], [0, 0, 0], [51.2, 0, 0], [0, 51.2, 0]], dtype=torch.float64)
    pts = torch.cat([pts, torch.cat([edge, z], dim=1), special])
    ref = flat_cell_index(grid, pts)
    mine = graph_ops.flat_cell_index(grid, pts)
    assert torch.equal(mine, ref), int((mine != ref).sum())
    (ort_cells,) = _in_ort(lambda p: graph_ops.flat_cell_index(grid, p), pts)
    assert np.array_equal(ort_cells, ref.numpy()), int((ort_cells != ref.numpy()).sum())
    assert 0.03 < float((ref >= 0).double().mean()) < 0.99  # both inside and outside points are exercised


@pytest.mark.parametrize("grid", PARTIAL_GRIDS, ids=_grid_id)
def test_partial_grid_ends_bin_as_the_model_in_onnx_runtime(grid):
    """Both ends of a partial azimuth range (1e-10 of a cell either side: inside the model's re-binning band, outside
    the export's few-ulp disagreement; half a cell and more out), random azimuths, both binnings."""
    t = torch.tensor([grid.theta_min, grid.theta_max], dtype=torch.float64)
    d = grid.azimuth_step * torch.tensor([1e-10, -1e-10, 0.5, -0.5, 1.5, -1.5], dtype=torch.float64)
    theta = (t[:, None] + d[None]).reshape(-1)  # 12
    g = torch.Generator().manual_seed(2)
    theta = torch.cat([theta, (torch.rand(700, generator=g, dtype=torch.float64) * 2 - 1) * math.pi])
    r = grid.r_min + (torch.arange(0, grid.n_radius, 3, dtype=torch.float64) + 0.37) * grid.radius_step  # off edges
    tt, rr = torch.meshgrid(theta, r, indexing="ij")
    pts = torch.stack([rr * torch.cos(tt), rr * torch.sin(tt), torch.zeros_like(rr)], -1).reshape(-1, 3)
    for binning in ("floor", "truncate"):
        ref = flat_cell_index(grid, pts, binning)
        assert torch.equal(graph_ops.flat_cell_index(grid, pts, binning), ref), binning
        (ort_cells,) = _in_ort(lambda p: graph_ops.flat_cell_index(grid, p, binning), pts)
        assert np.array_equal(ort_cells, ref.numpy()), (binning, int((ort_cells != ref.numpy()).sum()))
        assert 0.2 < float((ref >= 0).double().mean()) < 0.8


def test_inverses_and_frustum_points_equal_the_models():
    geometry = reference_rig_geometry(2, image_size=(256, 704))
    geometry.bev_T_cam[1, :, :3, :3] *= 1.04  # BDA scales: the inverse must be a general one
    geometry.bev_T_cam[1, :, 1, :] *= -1.0  # and mirrors
    for m in (geometry.pix_T_cam, geometry.post_T_img):
        assert torch.allclose(graph_ops.inverse3(m), torch.linalg.inv(m), rtol=1e-13, atol=1e-13)
    assert torch.allclose(graph_ops.inverse_affine(geometry.bev_T_cam), torch.linalg.inv(geometry.bev_T_cam),
                          rtol=1e-13, atol=1e-13)
    frustum = make_frustum((256, 704), (16, 44), DepthBins())
    ref = frustum_to_bev(frustum, geometry)
    mine = graph_ops.frustum_points(frustum, geometry.pix_T_cam, geometry.post_T_img, geometry.bev_T_cam)
    assert float((mine - ref).abs().max()) < 1e-12
    (ort_points,) = _in_ort(lambda a, b, c: graph_ops.frustum_points(frustum, a, b, c), geometry.pix_T_cam,
                            geometry.post_T_img, geometry.bev_T_cam)
    assert float(np.abs(ort_points - ref.numpy()).max()) < 1e-12

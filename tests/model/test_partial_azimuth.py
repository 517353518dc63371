"""A model on a partial-azimuth polar grid (`grid.azimuth_range`): the grid has two ends, nothing wraps.

Heatmap peaks are clipped at an end (no mass reaches the other end), temporal alignment reads zeros beyond the ends
(fast path = gather reference, values and gradients), and the tiny preset runs forward, loss and predict."""

from __future__ import annotations

import math

import pytest
import torch

from polarbevdet.data.loading.dataset import DetectionDataset, collate
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.geometry.grids import PolarGrid
from polarbevdet.model.circular import BEVConv2d, circular_default
from polarbevdet.model.config import apply_overrides
from polarbevdet.model.detector import build_model
from polarbevdet.model.heads.center_head import CenterHead
from polarbevdet.model.presets import get_preset
from polarbevdet.model.temporal.align import (align_bev, bilinear_sample, bilinear_sample_reference, column_mode,
                                              sample_coords)

HALF = 0.64 * math.pi  # the authors' Waymo grid: ±0.64π
PARTIAL = PolarGrid(n_azimuth=64, n_radius=16, r_max=40.0, theta_min=-HALF, theta_max=HALF)
FULL = PolarGrid(n_azimuth=64, n_radius=16, r_max=40.0)
AZIMUTH_SET = f"grid.azimuth_range={-HALF!r},{HALF!r}"


def _car_at(theta: float, r: float = 20.0) -> torch.Tensor:
    return torch.tensor([[r * math.cos(theta), r * math.sin(theta), 0.0, 4.5, 2.0, 1.6, theta, 0.0, 0.0]])


def _heat(grid: PolarGrid, boxes: torch.Tensor) -> torch.Tensor:
    head = CenterHead(in_channels=8, grid=grid, circular_azimuth=True, share_channels=8, head_channels=8)
    return head.build_targets([boxes], [torch.zeros(len(boxes), dtype=torch.long)]).heatmap[0, 0]  # rows, cols


def test_heatmap_is_clipped_at_an_end_and_never_wraps():
    near_start = _car_at(-HALF + 0.4 * PARTIAL.azimuth_step)  # in column 0, a Gaussian wider than one cell
    heat = _heat(PARTIAL, near_start)  # rows, cols
    cols = heat.amax(0)  # per column
    assert cols[0] == 1.0 and cols[1] > 0.1 and cols[2] > 0.0  # the peak, spreading into the grid
    assert (cols[PARTIAL.n_azimuth // 2:] == 0).all()  # nothing at the other end
    # the same place on the full turn, with its seam moved there: the peak wraps (what the partial grid must not do)
    full = PolarGrid(n_azimuth=64, n_radius=16, r_max=40.0, theta_min=-HALF, theta_max=-HALF + 2 * math.pi)
    assert _heat(full, near_start).amax(0)[-1] > 0.1
    # a centre beyond either end is no target at all
    for theta in (-HALF - 0.01, HALF + 0.01, math.pi):
        assert _heat(PARTIAL, _car_at(theta)).sum() == 0
    assert _heat(FULL, _car_at(math.pi)).sum() > 0


def _turn(angle: float, b: int = 1) -> torch.Tensor:
    """prev_T_cur (B, 4, 4): the previous BEV frame is the current one turned by `angle` (θ' = θ + angle)."""
    m = torch.eye(4, dtype=torch.float64).repeat(b, 1, 1)
    c, s = math.cos(angle), math.sin(angle)
    m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1] = c, -s, s, c
    return m


@pytest.mark.parametrize("positions,padding", [("centre", "inside"), ("edge", "zeros")])
def test_alignment_reads_zeros_beyond_the_ends(positions, padding):
    rows, cols = PARTIAL.shape
    k = 5  # the ego turned by 5 columns: the current first columns look beyond θ0 in the previous frame
    prev_T_cur = _turn(-k * PARTIAL.azimuth_step)
    ones = torch.ones(1, 2, rows, cols)
    aligned = align_bev(ones, prev_T_cur, PARTIAL, circular_azimuth=True, positions=positions, padding=padding)
    assert column_mode(PARTIAL, True, padding) == ("clamp" if padding == "inside" else "zeros")
    aligned = aligned[..., 1:-1, :]  # the rows of r_min and r_max aside (the authors' row 0 sits at r = 0 itself)
    assert (aligned[..., : k - 1] == 0).all()  # beyond the end: zeros (never the other end's columns)
    assert torch.allclose(aligned[..., k + 1:], torch.ones(()))  # well inside: the map itself
    # a map that is non-zero only at the far end (θ near θ1): wrapping would carry it into the first columns
    far = torch.zeros(1, 1, rows, cols)
    far[..., -8:] = 1.0
    out = align_bev(far, prev_T_cur, PARTIAL, circular_azimuth=True, positions=positions, padding=padding)
    assert (out[..., 1:, :cols // 2] == 0).all()
    wrapped = align_bev(far, prev_T_cur, FULL, circular_azimuth=True, positions=positions, padding=padding)
    assert wrapped[..., 1:, :k - 1].sum() > 0  # on the full turn the same motion does wrap


@pytest.mark.parametrize("positions", ["centre", "edge"])
def test_fast_alignment_equals_the_reference_on_a_partial_grid(positions):
    g = torch.Generator().manual_seed(3)
    rows, cols = PARTIAL.shape
    maps = torch.randn(2, 3, rows, cols, generator=g, dtype=torch.float64).requires_grad_(True)
    prev_T_cur = _turn(0.07, 2)
    prev_T_cur[1] = _turn(-0.3)[0]
    prev_T_cur[:, 0, 3] = torch.tensor([1.5, -2.0], dtype=torch.float64)  # and a translation
    u, v, inside = sample_coords(PARTIAL, prev_T_cur, positions=positions)
    assert (~inside).any() and inside.any()
    for padding in ("inside", "zeros"):
        columns = column_mode(PARTIAL, True, padding)
        rows_mode = "zeros" if padding == "zeros" else "clamp"
        ins = torch.ones_like(inside) if padding == "zeros" else inside
        fast = bilinear_sample(maps, u, v, ins, columns=columns, rows=rows_mode)
        ref = bilinear_sample_reference(maps, u, v, ins, columns=columns, rows=rows_mode)
        torch.testing.assert_close(fast, ref, atol=1e-12, rtol=0)
        w = torch.randn(fast.shape, generator=g, dtype=torch.float64)
        gf, = torch.autograd.grad(fast, maps, w)
        gr, = torch.autograd.grad(ref, maps, w)
        torch.testing.assert_close(gf, gr, atol=1e-12, rtol=0)
    fast = align_bev(maps, prev_T_cur, PARTIAL, circular_azimuth=True, positions=positions)
    torch.testing.assert_close(fast, align_bev(maps, prev_T_cur, PARTIAL, circular_azimuth=True, positions=positions,
                                               reference=True), atol=1e-12, rtol=0)


@pytest.fixture(scope="module")
def real_batch(real_a):
    cfg = apply_overrides(get_preset("tiny-polar"), [AZIMUTH_SET, "data.image_size=128,352",
                                                    "image_encoder.frozen_stages=0"])
    ds = DetectionDataset(load_samples(real_a, "v1.0-mini")[:1], dataroot=real_a, cfg=cfg, train=True, seed=0)
    return cfg, collate([ds[0]])


def test_tiny_model_on_a_partial_grid_runs_forward_loss_and_predict(real_batch):
    cfg, batch = real_batch
    torch.manual_seed(0)
    model = build_model(cfg)
    grid = cfg.grid.build()
    assert not grid.periodic and not cfg.grid.circular
    assert not any(m.circular_azimuth for m in model.modules() if isinstance(m, BEVConv2d))  # zero padding along θ
    assert not model.head.circular and not circular_default(grid) and circular_default(PolarGrid())
    model.train()
    out = model(batch)
    assert out.bev.shape[-2:] == grid.shape
    losses = model.loss(batch, out)
    assert all(torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    assert model.head.shared[0].weight.grad.abs().sum() > 0
    # the real sample has GT on every side: only the centres inside [θ0, θ1) became targets
    targets = model.head.build_targets(batch.gt_boxes, batch.gt_labels)
    theta = torch.atan2(batch.gt_boxes[0][:, 1], batch.gt_boxes[0][:, 0])
    r = torch.hypot(batch.gt_boxes[0][:, 0], batch.gt_boxes[0][:, 1])
    inside = (theta.abs() < HALF) & (r < grid.r_max)
    assert 0 < len(targets.row) == int(inside.sum()) < len(theta)
    model.eval()
    with torch.no_grad():
        dets = model.predict(batch)
    centre_theta = torch.atan2(dets[0].boxes[:, 1], dets[0].boxes[:, 0])
    assert len(dets[0]) > 0 and (centre_theta.abs() < HALF + grid.azimuth_step).all()  # decoded from its cells


def test_decoding_keeps_far_boxes_of_a_75_m_grid():
    from polarbevdet.geometry.grids import CartesianGrid
    from polarbevdet.model.heads.center_head import default_post_center_range

    old = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)  # the range every nuScenes preset decoded with: unchanged
    assert default_post_center_range(PolarGrid()) == old == default_post_center_range(CartesianGrid())
    grid = PolarGrid(n_azimuth=64, n_radius=48, r_max=75.0, z_min=-3.0, z_max=4.0, theta_min=-HALF, theta_max=HALF)
    head = CenterHead(in_channels=8, grid=grid, share_channels=8, head_channels=8)
    assert head.decode_cfg.post_center_range == (-85.0, -85.0, -10.0, 85.0, 85.0, 10.0)
    rows, cols = grid.shape
    maps = {"heatmap": torch.full((1, 10, rows, cols), -20.0), "reg": torch.full((1, 2, rows, cols), 0.5),
            "height": torch.zeros(1, 1, rows, cols), "dim": torch.zeros(1, 3, rows, cols),
            "rot": torch.zeros(1, 2, rows, cols), "vel": torch.zeros(1, 2, rows, cols)}
    maps["rot"][:, 1] = 1.0
    maps["heatmap"][0, 0, 45, cols // 2] = 5.0  # one car (45 + ½) · 1.5625 = 71.1 m ahead: beyond the old ±61.2
    (det,) = head.decode(maps)
    assert len(det) == 1 and float(torch.hypot(*det.boxes[0, :2])) == pytest.approx(45.5 * 75.0 / 48, abs=1e-4)
    assert float(det.boxes[0, 0]) > 61.2

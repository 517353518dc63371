"""Partial-azimuth polar grids (`PolarGrid(theta_min, theta_max)`): the numpy reference and its torch twin bin alike
at and around both ends (θ0, θ1 exactly, a few ulps either side, half a cell out, the fold opposite the grid, NaN),
cell centres and boxes round-trip, and the default full turn bins exactly as the historical (θ + π)/Δθ rule."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from polarbevdet.errors import UserError
from polarbevdet.geometry import grids_torch as gt
from polarbevdet.geometry.grids import PolarGrid, check_azimuth_range
from polarbevdet.model.config import apply_overrides, config_from_json, config_to_json
from polarbevdet.model.heads.box_coder import PolarBoxCoder
from polarbevdet.model.presets import get_preset

RNG = np.random.default_rng(25)
WAYMO = PolarGrid(n_azimuth=256, n_radius=96, r_min=0.0, r_max=75.0, z_min=-3.0, z_max=4.0,
                  theta_min=-0.64 * math.pi, theta_max=0.64 * math.pi)  # facts §8: π/200 per column
REAR = PolarGrid(n_azimuth=64, n_radius=16, r_min=1.0, r_max=40.0, theta_min=0.5 * math.pi, theta_max=1.5 * math.pi)
ASYM = PolarGrid(n_azimuth=96, n_radius=24, r_max=60.0, theta_min=-0.2, theta_max=2.9)  # the fold is not at ±π
PARTIAL = [WAYMO, REAR, ASYM]
FULL_SHIFTED = PolarGrid(n_azimuth=128, n_radius=32, theta_min=0.0, theta_max=2 * math.pi)  # seam straight ahead


def _xy(theta: np.ndarray, r: np.ndarray) -> np.ndarray:
    return np.stack([r * np.cos(theta), r * np.sin(theta)], -1)


def end_points(grid: PolarGrid, n: int = 4000) -> np.ndarray:
    """(M, 3): every column edge incl. both ends, ulps either side, half a cell beyond each end, the opposite side
    (where the fold cuts), random azimuths, radius and height limits, NaN / inf."""
    edges = grid.column_edges()
    theta = np.concatenate([
        edges, edges + np.spacing(np.abs(edges)), edges - np.spacing(np.abs(edges)),
        edges + 3 * np.spacing(np.abs(edges)), edges - 3 * np.spacing(np.abs(edges)),
        [grid.theta_min - 0.5 * grid.azimuth_step, grid.theta_max + 0.5 * grid.azimuth_step,
         grid.theta_min + 0.5 * grid.azimuth_step, grid.theta_max - 0.5 * grid.azimuth_step,
         0.5 * (grid.theta_min + grid.theta_max) + math.pi,  # straight opposite the grid: the fold
         0.5 * (grid.theta_min + grid.theta_max) + math.pi - 1e-12, 0.5 * (grid.theta_min + grid.theta_max) - math.pi],
        RNG.uniform(-math.pi, math.pi, n)])
    r = RNG.uniform(grid.r_min, grid.r_max, theta.shape[0])
    pts = np.c_[_xy(theta, r), RNG.uniform(grid.z_min, grid.z_max, theta.shape[0])]
    special = np.array([[np.nan, 1.0, 0.0], [1.0, np.nan, 0.0], [np.inf, 0.0, 0.0], [0.0, 0.0, 0.0],
                        [-10.0, 0.0, 0.0], [-10.0, -0.0, 0.0], [10.0, 0.0, grid.z_max], [grid.r_max, 0.0, 0.0]])
    rand = np.c_[RNG.uniform(-1.2 * grid.r_max, 1.2 * grid.r_max, (n, 2)),
                 RNG.uniform(grid.z_min - 1, grid.z_max + 1, n)]
    return np.concatenate([pts, special, rand])


@pytest.mark.parametrize("binning", ["floor", "truncate"])
@pytest.mark.parametrize("grid", PARTIAL + [FULL_SHIFTED], ids=["waymo", "rear", "asym", "full-from-0"])
def test_torch_equals_the_numpy_reference_at_the_ends(grid, binning):
    pts = end_points(grid)
    with np.errstate(invalid="ignore"):
        ref_row, ref_col, ref_valid = grid.cell_index(pts, binning)
    row, col, valid = gt.cell_index(grid, torch.from_numpy(pts), binning)
    np.testing.assert_array_equal(valid.numpy(), ref_valid)
    np.testing.assert_array_equal(row.numpy()[ref_valid], ref_row[ref_valid])
    np.testing.assert_array_equal(col.numpy()[ref_valid], ref_col[ref_valid])
    assert (col[valid] >= 0).all() and (col[valid] < grid.n_azimuth).all()
    assert 0.05 < ref_valid.mean() < 0.95  # inside and outside both exercised


def test_the_ends_exactly():
    g = WAYMO
    t0, t1, eps = g.theta_min, g.theta_max, 1e-9
    theta = np.array([t0, t0 + eps, t1 - eps, t1, t1 + eps, t0 - eps, t0 - 0.5 * g.azimuth_step, 0.0, math.pi])
    pts = np.c_[_xy(theta, np.full(theta.shape, 30.0)), np.zeros(theta.shape)]
    _, col, valid = g.cell_index(pts)
    assert valid.tolist() == [True, True, True, False, False, False, False, True, False]
    assert col[:3].tolist() == [0, 0, 255] and col[7] == 128  # azimuth 0 is the left edge of the middle column
    _, tcol, tvalid = gt.cell_index(g, torch.from_numpy(pts))
    assert tvalid.tolist() == valid.tolist() and tcol[tvalid].tolist() == col[valid].tolist()
    # the authors' truncation keeps the azimuth within one column below θ0 in column 0 (as it does for z)
    _, ccol, cvalid = g.cell_index(pts, "truncate")
    assert cvalid.tolist() == [True, True, True, False, False, True, True, True, False] and ccol[6] == 0
    # a radius or height outside is outside whatever the azimuth
    assert not g.cell_index(np.array([[80.0, 0.0, 0.0], [10.0, 0.0, 4.0]]))[2].any()


def test_the_default_full_turn_bins_as_the_historical_rule():
    g = PolarGrid()
    assert g.periodic and g.azimuth_step == 2 * math.pi / 256 and (g.theta_min, g.theta_max) == (-math.pi, math.pi)
    pts = end_points(g, 20000)
    theta, r = g.to_polar(pts[:, :2])
    with np.errstate(invalid="ignore"):
        legacy = np.clip(np.floor((theta + math.pi) / (2 * math.pi / 256)).astype(np.int64), 0, 255)
        _, col, valid = g.cell_index(pts)
    np.testing.assert_array_equal(col[valid], legacy[valid])
    th = -math.pi + (np.arange(256) + 0.5) * (2 * math.pi / 256)  # the historical centres, bit for bit
    rr, tt = np.meshgrid(g.r_min + (np.arange(64) + 0.5) * g.radius_step, th, indexing="ij")
    assert np.array_equal(g.cell_centres(), np.stack([rr * np.cos(tt), rr * np.sin(tt)], axis=-1))


def test_a_full_turn_from_another_azimuth_is_periodic():
    g = FULL_SHIFTED
    theta = RNG.uniform(-math.pi, math.pi, 5000)
    pts = np.c_[_xy(theta, np.full(theta.shape, 20.0)), np.zeros(theta.shape)]
    _, col, valid = g.cell_index(pts)
    assert valid.all()  # a full turn has no ends
    np.testing.assert_array_equal(col, np.floor(np.remainder(theta, 2 * math.pi) / g.azimuth_step).astype(int))
    assert g.cell_index(np.array([[20.0, -1e-12, 0.0]]))[1].tolist() == [127]  # just right of ahead: the last column


@pytest.mark.parametrize("grid", PARTIAL + [FULL_SHIFTED], ids=["waymo", "rear", "asym", "full-from-0"])
def test_cell_centres_round_trip(grid):
    centres = gt.cell_centres(grid)  # rows, cols, 2
    np.testing.assert_allclose(centres.numpy(), grid.cell_centres(), atol=1e-12)
    z = torch.zeros(centres.shape[:2] + (1,), dtype=torch.float64)
    row, col, valid = gt.cell_index(grid, torch.cat([centres, z], -1))
    assert valid.all()
    assert (row == torch.arange(grid.n_radius)[:, None]).all() and (col == torch.arange(grid.n_azimuth)[None]).all()
    tr = gt.cell_centres_polar(grid)
    assert float(tr[0, 0, 0]) == pytest.approx(grid.theta_min + 0.5 * grid.azimuth_step, abs=1e-15)


@pytest.mark.parametrize("grid", PARTIAL, ids=["waymo", "rear", "asym"])
def test_box_coder_round_trip_and_outside_boxes(grid):
    coder = PolarBoxCoder(grid)
    n = 400
    u = RNG.uniform(0, grid.n_azimuth, n)  # continuous columns inside
    theta = grid.theta_min + u * grid.azimuth_step
    r = RNG.uniform(grid.r_min + 1, grid.r_max - 1, n)
    xy = _xy(theta, r)
    boxes = torch.from_numpy(np.c_[xy, RNG.uniform(-1, 1, n), RNG.uniform(1, 5, (n, 3)), RNG.uniform(-3, 3, n),
                                   RNG.normal(size=(n, 2))]).double()
    t = coder.encode(boxes)
    assert t.valid.all() and (t.col >= 0).all() and (t.col < grid.n_azimuth).all()
    back = coder.decode(t.row, t.col, t.reg, t.height, t.dim, t.rot, t.vel)
    torch.testing.assert_close(back[:, :6], boxes[:, :6], atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(back[:, 7:], boxes[:, 7:], atol=1e-9, rtol=1e-9)
    # column / row from the coder = the grid's own binning of the centre
    ref_row, ref_col, _ = grid.cell_index(np.c_[xy, np.zeros(n)])
    assert t.col.tolist() == ref_col.tolist() and t.row.tolist() == ref_row.tolist()
    # centres beyond either end are not targets (no clamping into the first / last column)
    out = boxes.clone()
    out_theta = np.r_[grid.theta_min - 0.01, grid.theta_max + 0.01]
    out[:2, :2] = torch.from_numpy(_xy(out_theta, np.full(2, 20.0)))
    assert not coder.encode(out[:2]).valid.any()


def test_azimuth_range_validation():
    assert check_azimuth_range(-math.pi, math.pi) is None and check_azimuth_range(0.5, 0.5 + 2 * math.pi) is None
    for bad, why in [((1.0, 0.5), "below"), ((-4.0, 0.0), "[-π, π)"), ((math.pi, 4.0), "[-π, π)"),
                     ((-1.0, 6.0), "full turn"), ((float("nan"), 1.0), "finite")]:
        assert why in check_azimuth_range(*bad)
        with pytest.raises(ValueError):
            PolarGrid(theta_min=bad[0], theta_max=bad[1])


def test_config_field_overrides_and_json():
    base = get_preset("tiny-polar")
    assert base.grid.azimuth_range == (-math.pi, math.pi) and base.grid.circular and base.grid.full_turn
    cfg = apply_overrides(base, [f"grid.azimuth_range={-0.64 * math.pi!r},{0.64 * math.pi!r}"])
    grid = cfg.grid.build()
    assert (grid.theta_min, grid.theta_max) == (-0.64 * math.pi, 0.64 * math.pi) and not grid.periodic
    assert not cfg.grid.circular  # a partial range has ends: every conv pads with zeros (circular_azimuth ignored)
    assert cfg.grid.circular_azimuth  # the flag itself is untouched
    assert config_from_json(config_to_json(cfg)).grid == cfg.grid  # exact round trip
    near_full = apply_overrides(base, ["grid.azimuth_range=-3.1415926535,3.1415926535"])  # 2π within 1e-9
    assert near_full.grid.circular and near_full.grid.build().azimuth_step == 2 * math.pi / 128
    for value, part in [("1,0", "must be below"), ("-3.5,0", "[-π, π)"), ("-3,3.5", "full turn"), ("1", "2 comma")]:
        with pytest.raises(UserError, match="grid.azimuth_range") as exc:
            apply_overrides(base, [f"grid.azimuth_range={value}"])
        assert part in str(exc.value) and "\n" not in str(exc.value)

"""Ego-motion alignment of BEV maps: a static world seen from a moving, turning ego (polar and Cartesian)."""

from __future__ import annotations

import math

import pytest
import torch

from polarbevdet.data.loading.augment import BDAParams
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.model.temporal.align import (
    align_bev,
    align_cartesian,
    align_polar,
    bilinear_sample,
    bilinear_sample_reference,
    relative_motion,
    sample_coords,
)
from temporal_world import Blobs, WaveField, ego_pose, global_T_bev, interpolation_bound, render

POLAR = PolarGrid()  # the paper's 256 azimuth x 64 radius bins over 0-51.2 m
CART = CartesianGrid()  # 128 x 128 over ±51.2 m
GRIDS = {"polar": POLAR, "cartesian": CART}
# previous and current ego poses: 3 m forward and a 10° left turn between the frames
POSE_PREV = ego_pose(100.0, 50.0, 0.3)
POSE_CUR = ego_pose(100.0 + 3.0 * math.cos(0.3), 50.0 + 3.0 * math.sin(0.3), 0.3 + math.radians(10.0))


def _regions(grid, prev_T_cur):
    """Cells visible in both frames (`inside`), split into the interior (between the outer cell centres of the
    previous map) and the clamped half-cell margins (r < Δr/2, r > r_max − Δr/2; Cartesian: the outer half cells)."""
    u, v, inside = sample_coords(grid, prev_T_cur)
    rows, cols = grid.shape
    interior = inside & (v >= 0) & (v <= rows - 1)
    if isinstance(grid, CartesianGrid):
        interior &= (u >= 0) & (u <= cols - 1)
    return inside[0], interior[0], (inside & ~interior)[0]


def _margin_bound(grid, wave, scale=1.0):
    step = grid.radius_step if isinstance(grid, PolarGrid) else max(grid.x_step, grid.y_step)
    return interpolation_bound(grid, wave, scale) + 0.5 * step * wave.k_max / scale * wave.amplitude_sum


def _errors(grid, wave, g_prev, g_cur, **kw):
    prev_T_cur = relative_motion(g_prev[None], g_cur[None])  # 1, 4, 4
    aligned = align_bev(render(grid, wave, g_prev), prev_T_cur, grid, circular_azimuth=True, **kw)  # 1, C, rows, cols
    err = (aligned - render(grid, wave, g_cur)).abs().amax(1)[0]  # rows, cols
    inside, interior, margin = _regions(grid, prev_T_cur)
    return err, aligned, inside, interior, margin


@pytest.mark.parametrize("name", ["polar", "cartesian"])
def test_static_world_from_moving_turning_ego(name):
    grid = GRIDS[name]
    coarse, fine = WaveField(wavelength=20.0), WaveField(wavelength=40.0)
    err, aligned, inside, interior, margin = _errors(grid, coarse, POSE_PREV, POSE_CUR)
    assert interior.sum() > 0.8 * inside.numel() * (0.85 if name == "polar" else 0.9)
    bound = interpolation_bound(grid, coarse)
    print(f"{name}: interior max {err[interior].max():.4f} mean {err[interior].mean():.5f} (bound {bound:.4f}); "
          f"margin max {err[margin].max():.4f}")
    assert err[interior].max() < bound
    assert err[margin].max() < _margin_bound(grid, coarse)
    assert torch.all(aligned[0][:, ~inside] == 0)  # zero exactly where the previous grid does not reach
    # the error is interpolation error: doubling every wavelength divides it by ~4 (measured 3.2-3.3; the polar
    # f_θθ has a first-order curvature term). A half-cell offset bug: 28x the error and a ratio of 1.6-1.9.
    err_fine = _errors(grid, fine, POSE_PREV, POSE_CUR)[0]
    assert err[interior].mean() / err_fine[interior].mean() > 2.7


@pytest.mark.parametrize("name", ["polar", "cartesian"])
def test_identity_motion_is_identity(name):
    grid = GRIDS[name]
    maps = torch.randn(2, 3, *grid.shape, dtype=torch.float64)
    eye = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    out = align_bev(maps, eye, grid, circular_azimuth=True)
    torch.testing.assert_close(out, maps, rtol=0, atol=1e-9)
    out32 = align_bev(maps.float(), eye, grid, circular_azimuth=True)
    torch.testing.assert_close(out32, maps.float(), rtol=0, atol=1e-4)  # float32 grid: positions to ~1e-5 cell
    # a pure BEV-frame pose change of both frames alike is still the identity
    g = global_T_bev(POSE_CUR, BDAParams(rot_deg=12.0, scale=1.04, flip_dx=True), origin=(1.2, 0.1))
    torch.testing.assert_close(align_bev(maps, relative_motion(g, g).expand(2, 4, 4), grid, circular_azimuth=True),
                               maps, rtol=0, atol=1e-9)


@pytest.mark.parametrize("flip", ["dx", "dy"])
@pytest.mark.parametrize("name", ["polar", "cartesian"])
def test_flip_is_an_exact_permutation_at_cell_centres(name, flip):
    """BDA flips map cell centres onto cell centres (the reason for the cell-centre convention): aligning a
    flipped frame with no ego motion permutes columns (polar: θ -> -θ or π - θ; Cartesian: x or y mirrored)."""
    grid = GRIDS[name]
    maps = torch.randn(1, 2, *grid.shape, dtype=torch.float64)
    flipped = global_T_bev(POSE_CUR, BDAParams(flip_dx=flip == "dx", flip_dy=flip == "dy"))
    out = align_bev(maps, relative_motion(flipped, global_T_bev(POSE_CUR))[None], grid, circular_azimuth=True)
    rows, cols = grid.shape
    if name == "polar":
        i = torch.arange(cols)
        src = (cols - 1 - i) if flip == "dy" else (cols // 2 - 1 - i) % cols
        expected = maps[..., src]
    else:
        expected = maps.flip(-1) if flip == "dx" else maps.flip(-2)
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", ["polar", "cartesian"])
def test_two_motions_equal_their_composition(name):
    grid = GRIDS[name]
    wave = WaveField(wavelength=20.0, seed=3)
    g0, g1 = global_T_bev(POSE_PREV), global_T_bev(POSE_CUR)
    g2 = global_T_bev(ego_pose(104.0, 52.5, 0.3 + math.radians(18.0)))
    m01, m12, m02 = (relative_motion(a[None], b[None]) for a, b in ((g0, g1), (g1, g2), (g0, g2)))
    torch.testing.assert_close(m01 @ m12, m02, rtol=0, atol=1e-12)  # the motions compose exactly (float64)
    f0 = render(grid, wave, g0)
    twice = align_bev(align_bev(f0, m01, grid, circular_azimuth=True), m12, grid, circular_azimuth=True)
    once = align_bev(f0, m02, grid, circular_azimuth=True)
    both = _regions(grid, m02)[1] & _regions(grid, m12)[1]  # interior cells of the direct and the last step
    # ... whose intermediate sample was itself interior in frame 0 (no zeros or clamping on the way)
    interior01 = _regions(grid, m01)[1].to(torch.float64)[None, None]  # 1, 1, rows, cols (in frame 1)
    seen = align_bev(interior01, m12, grid, circular_azimuth=True)[0, 0] > 1 - 1e-9
    diff = (twice - once).abs().amax(1)[0][both & seen]
    print(f"{name}: two steps vs one: max {diff.max():.4f} mean {diff.mean():.5f}")
    assert diff.max() < 2 * interpolation_bound(grid, wave)


BDAS = [BDAParams(rot_deg=17.0, scale=1.05, flip_dx=True), BDAParams(rot_deg=-22.5, scale=0.95, flip_dy=True),
        BDAParams(rot_deg=5.0, scale=0.97, flip_dx=True, flip_dy=True)]


@pytest.mark.parametrize("which", ["previous", "current", "both"])
@pytest.mark.parametrize("name", ["polar", "cartesian"])
def test_bev_augmentation_does_not_change_alignment(name, which):
    grid = GRIDS[name]
    wave = WaveField(wavelength=20.0, seed=1)
    origin = (0.9, 0.05)  # the camera-centre origin shift, as the dataset
    plain = _errors(grid, wave, global_T_bev(POSE_PREV, origin=origin), global_T_bev(POSE_CUR, origin=origin))
    for k, bda in enumerate(BDAS):
        other = BDAS[(k + 1) % len(BDAS)]
        bda_prev = bda if which in ("previous", "both") else BDAParams()
        bda_cur = (other if which == "both" else bda) if which in ("current", "both") else BDAParams()
        g_prev, g_cur = global_T_bev(POSE_PREV, bda_prev, origin), global_T_bev(POSE_CUR, bda_cur, origin)
        err, aligned, _, interior, _ = _errors(grid, wave, g_prev, g_cur)
        scale = min(bda_prev.scale, 1.0)  # a shrinking BEV scale makes the previous cells larger in metres
        assert err[interior].max() < interpolation_bound(grid, wave, scale)
        if which == "previous":  # same current frame: the aligned maps agree with the un-augmented alignment
            common = interior & plain[3]
            assert (aligned - plain[1]).abs().amax(1)[0][common].max() < 2 * interpolation_bound(grid, wave, scale)


def test_objects_crossing_the_seam_polar():
    """Blobs straddle θ = ±π in the previous frame; the ego turns 10°, so in the current frame they sit off the
    seam and their current cells sample the previous map across it. Wrap on: interpolation error only.
    Wrap off (the authors' zero padding): samples near the seam lose up to half their weight.
    The turn is 7.5 columns, so those samples fall between the last and the first column centre."""
    turn = 7.5 * POLAR.azimuth_step
    g_prev = global_T_bev(POSE_PREV)
    g_cur = global_T_bev(ego_pose(100.0 + 3.0 * math.cos(0.3), 50.0 + 3.0 * math.sin(0.3), 0.3 + turn))
    behind = [(r, math.pi + d * POLAR.azimuth_step) for r in (12.0, 25.0, 40.0) for d in (-2.0, -0.5, 0.0, 0.5, 1.5)]
    local = torch.tensor([[r * math.cos(t), r * math.sin(t)] for r, t in behind], dtype=torch.float64)
    centres = local @ g_prev[:2, :2].T + g_prev[:2, 3]  # K, 2 global
    world = Blobs(centres=centres, sigma=2.5)
    prev_map, cur_map = render(POLAR, world, g_prev), render(POLAR, world, g_cur)
    m = relative_motion(g_prev[None], g_cur[None])
    u = sample_coords(POLAR, m)[0][0]
    near_seam = ((u < 1.0) | (u > POLAR.n_azimuth - 2.0)) & (cur_map[0, 0] > 0.2)
    assert near_seam.sum() > 20  # the test does exercise the seam
    wrap = align_polar(prev_map, m, POLAR, circular_azimuth=True)
    nowrap = align_polar(prev_map, m, POLAR, circular_azimuth=False)
    err_wrap = (wrap - cur_map).abs()[0, 0]
    err_nowrap = (nowrap - cur_map).abs()[0, 0]
    # bilinear error bound of a sum of Gaussians (|f''| ≤ peak / σ² along any line) at the outermost blob radius
    peak = float(cur_map.max())
    bound = peak * ((POLAR.azimuth_step * 40.0) ** 2 + POLAR.radius_step**2) / 2.5**2 / 8
    print(f"seam (peak {peak:.2f}, bound {bound:.3f}): wrap max {err_wrap[near_seam].max():.4f}, "
          f"no wrap max {err_nowrap[near_seam].max():.4f}")
    assert err_wrap.max() < bound
    assert err_nowrap[near_seam].max() > 0.3 * peak
    strip = (u < 0) | (u > POLAR.n_azimuth - 1)  # samples between the last and the first column centre
    assert torch.equal(wrap[..., ~strip], nowrap[..., ~strip])  # elsewhere the two modes are the same


@pytest.mark.parametrize("columns", ["wrap", "zeros", "clamp"])
def test_fast_sampler_matches_reference_values_and_gradients(columns):
    torch.manual_seed(0)
    maps = torch.randn(3, 4, 8, 16, dtype=torch.float64, requires_grad=True)
    u = torch.rand(3, 8, 16, dtype=torch.float64) * 18.0 - 1.5  # beyond both ends too
    v = torch.rand(3, 8, 16, dtype=torch.float64) * 9.0 - 1.0
    u[0, 0, :4] = torch.tensor([-0.5, 15.5, 0.0, 15.0], dtype=torch.float64)  # exact edges and centres
    inside = (u >= -0.5) & (u < 15.5) & (v >= -0.5) & (v < 7.5)
    fast = bilinear_sample(maps, u, v, inside, columns=columns)
    ref = bilinear_sample_reference(maps, u, v, inside, columns=columns)
    torch.testing.assert_close(fast, ref, rtol=0, atol=1e-12)
    g = torch.randn_like(fast)
    (grad_fast,) = torch.autograd.grad(fast, maps, g)
    (grad_ref,) = torch.autograd.grad(ref, maps, g)
    torch.testing.assert_close(grad_fast, grad_ref, rtol=0, atol=1e-12)
    small = torch.randn(1, 2, 3, 5, dtype=torch.float64, requires_grad=True)
    uu, vv = u[:1, :3, :5] * 5 / 16, v[:1, :3, :5] * 3 / 8
    ins = inside[:1, :3, :5]
    assert torch.autograd.gradcheck(lambda x: bilinear_sample(x, uu, vv, ins, columns=columns), (small,))


@pytest.mark.parametrize("name", ["polar", "cartesian"])
def test_align_fast_equals_reference_on_a_moving_batch(name):
    grid = PolarGrid(n_azimuth=64, n_radius=16) if name == "polar" else CartesianGrid(n_x=32, n_y=32)
    maps = torch.randn(2, 3, *grid.shape, dtype=torch.float64, requires_grad=True)
    g_prev = torch.stack([global_T_bev(POSE_PREV, BDAS[0]), global_T_bev(POSE_CUR)])
    g_cur = torch.stack([global_T_bev(POSE_CUR, BDAS[1]), global_T_bev(POSE_PREV, BDAS[2])])
    m = relative_motion(g_prev, g_cur)
    fast = align_bev(maps, m, grid, circular_azimuth=True)
    ref = align_bev(maps, m, grid, circular_azimuth=True, reference=True)
    torch.testing.assert_close(fast, ref, rtol=0, atol=1e-12)
    g = torch.randn_like(fast)
    torch.testing.assert_close(torch.autograd.grad(fast, maps, g)[0], torch.autograd.grad(ref, maps, g)[0],
                               rtol=0, atol=1e-12)
    out32 = align_bev(maps.detach().float(), m, grid, circular_azimuth=True)
    torch.testing.assert_close(out32.double(), ref.detach(), rtol=0, atol=1e-4)


def test_typed_entry_points_check_the_grid():
    maps = torch.zeros(1, 1, *POLAR.shape)
    eye = torch.eye(4, dtype=torch.float64)[None]
    with pytest.raises(TypeError, match="PolarGrid"):
        align_polar(maps, eye, CART)
    with pytest.raises(TypeError, match="CartesianGrid"):
        align_cartesian(maps, eye, POLAR)
    with pytest.raises(ValueError, match="does not match the grid"):
        align_bev(maps, eye, CART, circular_azimuth=False)

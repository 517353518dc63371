"""Frustum geometry and the torch BEV-grid functions (polarbevdet.model.frustum, polarbevdet.geometry.grids_torch).

Round trips pixel + depth -> BEV -> pixel, an independent numpy pipeline as the oracle for frustum_to_bev,
Cartesian <-> polar, grid index <-> cell centre, and torch binning == numpy binning, exactly, including
adversarial points on cell edges, at θ = ±π, and float32 inputs.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.geometry import grids_torch as gt
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.geometry.transforms import make_transform, quat_to_matrix, transform_points, unproject_from_image
from polarbevdet.model.frustum import (
    DepthBins,
    bev_to_pixels,
    feature_pixel_centres,
    frustum_to_bev,
    make_frustum,
    pixel_to_feature_cell,
    reference_rig_geometry,
)

RNG = np.random.default_rng(7)
GRIDS = [PolarGrid(), PolarGrid(n_azimuth=90, n_radius=20, r_min=1.0, r_max=41.0, z_min=-3.0, z_max=5.0),
         CartesianGrid(), CartesianGrid(n_x=50, n_y=30, x_min=-20, x_max=30, y_min=-9, y_max=21)]


def random_geometry(b: int, n: int, image_size=(256, 704)) -> CameraGeometry:
    """Random cameras (any orientation), random BDA flips/scale, random resize/crop/flip/rotate image augmentations."""
    h, w = image_size
    pix, post, bev = [], [], []
    for _ in range(b * n):
        f = RNG.uniform(800, 1600)
        pix.append([[f, 0, RNG.uniform(700, 900)], [0, f * RNG.uniform(0.98, 1.02), RNG.uniform(400, 500)], [0, 0, 1]])
        s, a = RNG.uniform(0.3, 0.6), RNG.uniform(-0.1, 0.1)
        flip = RNG.random() < 0.5
        m = np.array([[s, 0, -RNG.uniform(0, 100)], [0, s, -RNG.uniform(0, 150)], [0, 0, 1]])
        if flip:
            m = np.array([[-1, 0, w - 1], [0, 1, 0], [0, 0, 1]]) @ m
        c, sn = math.cos(a), math.sin(a)
        rot = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
        centre = np.array([[1, 0, w / 2], [0, 1, h / 2], [0, 0, 1]])
        post.append(centre @ rot @ np.linalg.inv(centre) @ m)
        q = RNG.normal(size=4)
        bda = np.diag([RNG.choice([-1.0, 1.0]), RNG.choice([-1.0, 1.0]), 1.0, 1.0])  # BEV flips and scale
        bda[:3, :3] *= RNG.uniform(0.95, 1.05)
        bev.append(bda @ make_transform(q / np.linalg.norm(q), RNG.normal(scale=2.0, size=3)))
    t = lambda x, k: torch.tensor(np.array(x), dtype=torch.float64).view(b, n, k, k)  # noqa: E731
    return CameraGeometry(pix_T_cam=t(pix, 3), post_T_img=t(post, 3), bev_T_cam=t(bev, 4))


# -- depth bins and frustum ------------------------------------------------------------------------
def test_depth_bins_paper_defaults():
    bins = DepthBins()
    assert bins.num_bins == 102
    v = bins.values()
    assert v[0] == 1.0 and v[-1] == 51.5 and torch.allclose(v.diff(), torch.full((101,), 0.5, dtype=torch.float64))
    np.testing.assert_array_equal(v.numpy(), np.arange(1.0, 52.0, 0.5))  # official arange
    assert DepthBins(start=2.0, stop=58.0, step=0.5).num_bins == 112
    assert DepthBins(start=1.0, stop=2.0, step=0.3).num_bins == len(np.arange(1.0, 2.0, 0.3))


def test_depth_bin_index_nearest_and_floor():
    bins = DepthBins()
    d = torch.tensor([0.5, 0.74, 0.75, 1.0, 1.24, 1.25, 1.49, 1.5, 51.5, 51.74, 51.75, 52.0, -1.0, float("nan")])
    near = bins.bin_index(d)
    floor = bins.bin_index(d, rounding="floor")
    assert near.tolist() == [-1, -1, 0, 0, 0, 1, 1, 1, 101, 101, -1, -1, -1, -1]
    assert floor.tolist() == [-1, -1, -1, 0, 0, 0, 0, 1, 101, 101, 101, -1, -1, -1]
    # nearest: every depth is within step/2 of its bin's frustum depth
    x = torch.from_numpy(RNG.uniform(0.75, 51.75, 10000))
    k = bins.bin_index(x)
    assert (k >= 0).all() and ((bins.values()[k] - x).abs() <= 0.25 + 1e-12).all()
    with pytest.raises(ValueError):
        bins.bin_index(x, rounding="round")  # type: ignore[arg-type]


def test_frustum_points_are_feature_cell_centres():
    bins = DepthBins()
    f = make_frustum((256, 704), (16, 44), bins)
    assert f.shape == (102, 16, 44, 3) and f.dtype == torch.float64
    assert f[0, 0, 0].tolist() == [7.5, 7.5, 1.0]
    assert f[-1, -1, -1].tolist() == [695.5, 247.5, 51.5]
    # each frustum column is the centre of the cell pixel_to_feature_cell assigns to its pixels
    v, u = feature_pixel_centres((256, 704), (16, 44))
    row, col, inside = pixel_to_feature_cell(torch.stack(torch.meshgrid(u, v, indexing="xy"), -1), (256, 704), (16, 44))
    assert inside.all()
    assert (row == torch.arange(16)[:, None]).all() and (col == torch.arange(44)[None, :]).all()
    # cell boundaries: pixel j·16 - 0.5 starts cell j; -0.5 - ε and W - 0.5 are outside
    uv = torch.tensor([[-0.5, 0.0], [15.49, 0.0], [15.5, 0.0], [703.49, 255.49],  # inside
                       [-0.51, 0.0], [703.5, 0.0], [0.0, 255.5]])  # outside
    r, c, ok = pixel_to_feature_cell(uv, (256, 704), (16, 44))
    assert c.tolist()[:4] == [0, 0, 1, 43] and r.tolist()[3] == 15 and ok.tolist() == [True] * 4 + [False] * 3
    # non-integer strides (tiny presets)
    v2, u2 = feature_pixel_centres((128, 352), (8, 22))
    assert u2[0] == 7.5 and u2[-1] == 343.5 and v2[-1] == 119.5


def test_official_placement_is_end_aligned():
    f = make_frustum((256, 704), (16, 44), DepthBins(), placement="official")
    np.testing.assert_allclose(f[0, 0, :, 0].numpy(), np.linspace(0, 703, 44))
    np.testing.assert_allclose(f[0, :, 0, 1].numpy(), np.linspace(0, 255, 16))
    centre = make_frustum((256, 704), (16, 44), DepthBins())
    offset = (f[0, 0, :, 0] - centre[0, 0, :, 0]).abs()
    assert offset.max() == pytest.approx(7.5) and offset.min() < 0.2  # the stretch documented in frustum.py
    with pytest.raises(ValueError):
        make_frustum((256, 704), (16, 44), DepthBins(), placement="corner")  # type: ignore[arg-type]


def test_frustum_to_bev_matches_an_independent_numpy_pipeline():
    geom = random_geometry(2, 3)
    frustum = make_frustum((256, 704), (16, 44), DepthBins(start=2.0, stop=40.0, step=3.0))
    pts = frustum_to_bev(frustum, geom)
    assert pts.shape == (2, 3, *frustum.shape[:3], 3) and pts.dtype == torch.float64
    uvd = frustum.reshape(-1, 3).numpy()
    for b in range(2):
        for n in range(3):
            post = geom.post_T_img[b, n].numpy()
            uv1 = np.c_[uvd[:, :2], np.ones(len(uvd))] @ np.linalg.inv(post).T  # original-image pixels
            cam = unproject_from_image(geom.pix_T_cam[b, n].numpy(), uv1[:, :2], uvd[:, 2])
            expected = transform_points(geom.bev_T_cam[b, n].numpy(), cam)
            np.testing.assert_allclose(pts[b, n].reshape(-1, 3).numpy(), expected, atol=1e-9)


def test_round_trip_pixel_depth_bev_pixel():
    geom = random_geometry(2, 4)
    uvd = torch.from_numpy(np.c_[RNG.uniform(-50, 750, (5000, 2)), RNG.uniform(0.5, 80, 5000)])  # also off-image
    bev = frustum_to_bev(uvd, geom)  # B, N, P, 3
    back = bev_to_pixels(bev, geom)
    torch.testing.assert_close(back, uvd.expand_as(back), atol=1e-8, rtol=0)
    # and BEV -> pixel -> BEV for points in front of each camera
    first = CameraGeometry(geom.pix_T_cam[:1, :1], geom.post_T_img[:1, :1], geom.bev_T_cam[:1, :1])
    again = frustum_to_bev(back[0, 0], first)
    torch.testing.assert_close(again[0, 0], bev[0, 0], atol=1e-8, rtol=0)


def test_bev_to_pixels_of_points_behind_the_camera_have_negative_depth():
    geom = random_geometry(1, 1)
    cam_back = torch.tensor([[[[0.3, -0.2, -5.0]]]], dtype=torch.float64)  # camera frame, behind
    bev = cam_back @ geom.bev_T_cam[0, 0, :3, :3].T + geom.bev_T_cam[0, 0, :3, 3]
    assert bev_to_pixels(bev, geom)[0, 0, 0, 2] == pytest.approx(-5.0)


def test_reference_rig_geometry_looks_like_nuscenes():
    g = reference_rig_geometry(2)
    assert g.pix_T_cam.shape == (2, 6, 3, 3) and g.bev_T_cam.shape == (2, 6, 4, 4)
    # the front camera's optical axis points along ego +x, the back one along -x
    axes = g.bev_T_cam[0, :, :3, 2]
    assert axes[0, 0] > 0.99 and axes[3, 0] < -0.99
    # the image centre of CAM_FRONT lands near its principal point after resize 0.44 and bottom crop
    k_aug = g.post_T_img[0, 0] @ g.pix_T_cam[0, 0]
    assert k_aug[0, 0] == pytest.approx(1266.417 * 0.44, rel=1e-4)
    assert 300 < k_aug[0, 2] < 400 and 50 < k_aug[1, 2] < 120


# -- grids: torch vs numpy -------------------------------------------------------------------------
def adversarial_points(grid, n: int = 20000) -> np.ndarray:
    """Random points plus points exactly on cell edges, at θ = ±π (±0 in y), r = 0, range limits."""
    if isinstance(grid, PolarGrid):
        theta = -math.pi + RNG.integers(0, grid.n_azimuth + 1, n) * grid.azimuth_step
        r = grid.r_min + RNG.integers(0, grid.n_radius + 1, n) * grid.radius_step
        edges = np.c_[r * np.cos(theta), r * np.sin(theta), RNG.uniform(grid.z_min, grid.z_max, n)]
        special = np.array([[-10.0, 0.0, 0.0], [-10.0, -0.0, 0.0], [-1e-300, 0.0, 0.0], [-10.0, 1e-17, 0.0],
                            [-10.0, -1e-17, 0.0], [0.0, 0.0, 0.0], [grid.r_max, 0.0, 0.0], [0.0, grid.r_min, 0.0],
                            [5.0, 5.0, grid.z_min], [5.0, 5.0, grid.z_max], [np.nan, 1.0, 0.0], [np.inf, 0.0, 0.0]])
        extent = grid.r_max * 1.2
    else:
        xs = grid.x_min + RNG.integers(-1, grid.n_x + 2, n) * grid.x_step
        ys = grid.y_min + RNG.integers(-1, grid.n_y + 2, n) * grid.y_step
        edges = np.c_[xs, ys, RNG.uniform(grid.z_min - 1, grid.z_max + 1, n)]
        special = np.array([[grid.x_max, 0.0, 0.0], [grid.x_min, grid.y_min, 0.0], [0.0, 0.0, grid.z_max],
                            [np.nan, 0.0, 0.0]])
        extent = max(abs(grid.x_min), grid.x_max, abs(grid.y_min), grid.y_max) * 1.2
    rand = np.c_[RNG.uniform(-extent, extent, (n, 2)), RNG.uniform(grid.z_min - 2, grid.z_max + 2, n)]
    return np.concatenate([rand, edges, special])


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: f"{g.kind}{g.shape}")
def test_torch_cell_index_equals_numpy_reference_exactly(grid):
    pts = adversarial_points(grid)
    with np.errstate(invalid="ignore"):
        ref_row, ref_col, ref_valid = grid.cell_index(pts)
    row, col, valid = gt.cell_index(grid, torch.from_numpy(pts))
    np.testing.assert_array_equal(valid.numpy(), ref_valid)
    np.testing.assert_array_equal(row.numpy()[ref_valid], ref_row[ref_valid])
    np.testing.assert_array_equal(col.numpy()[ref_valid], ref_col[ref_valid])
    flat = gt.flat_cell_index(grid, torch.from_numpy(pts)[None]).reshape(-1).numpy()  # (1, P, 3): any leading shape
    np.testing.assert_array_equal(flat[ref_valid], ref_row[ref_valid] * grid.shape[1] + ref_col[ref_valid])
    assert (flat[~ref_valid] == -1).all()
    assert valid.sum() > len(pts) // 4  # the test exercises many valid points


def test_points_within_ulps_of_azimuth_edges_follow_the_numpy_reference():
    """Points a few ulps either side of every azimuth cell edge bin exactly as the float64 numpy reference.

    (torch.atan2 and numpy.arctan2 may differ by one ulp on some CPUs and not on others; this test does not
    depend on whether they do: it only asserts that our binning equals the reference on edge-hugging points.)"""
    grid = PolarGrid()
    n = 100000
    edge = -math.pi + RNG.integers(0, grid.n_azimuth + 1, n) * grid.azimuth_step
    edge = edge + RNG.integers(-3, 4, n) * np.spacing(np.abs(edge) + 1e-300)  # a few ulps either side
    r = RNG.uniform(1.0, 50.0, n)
    pts = np.c_[r * np.cos(edge), r * np.sin(edge), np.zeros(n)]
    _, ref_col, ref_valid = grid.cell_index(pts)
    # the points really straddle edges: the reference puts them in more than one column per edge
    edge_id = np.rint((edge + math.pi) / grid.azimuth_step).astype(int) % grid.n_azimuth
    cols_per_edge = {}
    for e, c in zip(edge_id[:5000], ref_col[:5000]):
        cols_per_edge.setdefault(e, set()).add(int(c))
    assert sum(len(v) > 1 for v in cols_per_edge.values()) > grid.n_azimuth // 2
    _, col, valid = gt.cell_index(grid, torch.from_numpy(pts))
    np.testing.assert_array_equal(valid.numpy(), ref_valid)
    np.testing.assert_array_equal(col.numpy(), ref_col)


def test_seam_theta_pi_goes_to_column_zero_and_nothing_is_dropped():
    grid = PolarGrid()
    pts = torch.tensor([[-10.0, 0.0, 0.0], [-10.0, -0.0, 0.0], [-10.0, -1e-300, 0.0], [-10.0, 1e-300, 0.0],
                        [-10.0, -1e-9, 0.0], [-10.0, 1e-9, 0.0]], dtype=torch.float64)
    row, col, valid = gt.cell_index(grid, pts)
    assert valid.all()
    # θ = π (atan2(+0, -1)) and values that round to ±π are θ = -π: column 0; θ just below π: the last column
    assert col.tolist() == [0, 0, 0, 0, 0, 255]
    np.testing.assert_array_equal(col.numpy(), grid.cell_index(pts.numpy())[1])
    assert (row == 12).all()


def test_float32_points_are_binned_in_float64():
    """torch binning of float32 points == numpy binning of the same values in float64 (not in float32)."""
    grid = PolarGrid()
    pts32 = adversarial_points(grid, 50000).astype(np.float32)
    pts32 = pts32[np.isfinite(pts32).all(1)]
    row, col, valid = gt.cell_index(grid, torch.from_numpy(pts32))
    r64, c64, v64 = grid.cell_index(pts32.astype(np.float64))
    np.testing.assert_array_equal(valid.numpy(), v64)
    np.testing.assert_array_equal(col.numpy()[v64], c64[v64])
    np.testing.assert_array_equal(row.numpy()[v64], r64[v64])
    # float32 arithmetic would mis-bin some of these edge points (why everything runs in float64)
    t32 = torch.atan2(torch.from_numpy(pts32[:, 1]), torch.from_numpy(pts32[:, 0]))
    c32 = torch.floor((t32 + math.pi) / np.float32(grid.azimuth_step)).clamp(0, 255).numpy()
    assert (c32[v64] != c64[v64]).any()


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: f"{g.kind}{g.shape}")
def test_cell_centres_round_trip(grid):
    centres = gt.cell_centres(grid)
    np.testing.assert_allclose(centres.numpy(), grid.cell_centres(), atol=1e-12)
    rows, cols = grid.shape
    z = torch.full(centres.shape[:2] + (1,), 0.5 * (grid.z_min + grid.z_max), dtype=torch.float64)
    row, col, valid = gt.cell_index(grid, torch.cat([centres, z], -1))
    assert valid.all()
    assert (row == torch.arange(rows)[:, None]).all() and (col == torch.arange(cols)[None, :]).all()


def test_cartesian_polar_round_trip():
    xy = torch.from_numpy(RNG.normal(scale=30, size=(10000, 2)))
    theta, r = gt.cartesian_to_polar(xy)
    assert (theta >= -math.pi).all() and (theta < math.pi).all()
    torch.testing.assert_close(gt.polar_to_cartesian(theta, r), xy, atol=1e-10, rtol=0)
    ref_t, ref_r = PolarGrid().to_polar(xy.numpy())
    np.testing.assert_allclose(theta.numpy(), ref_t, atol=1e-15)
    np.testing.assert_array_equal(r.numpy(), ref_r)
    tp = gt.cell_centres_polar(PolarGrid())
    torch.testing.assert_close(gt.polar_to_cartesian(tp[..., 0], tp[..., 1]), gt.cell_centres(PolarGrid()))
    w = gt.wrap_angle(torch.tensor([math.pi, -math.pi, 3 * math.pi + 0.1, -0.2], dtype=torch.float64))
    torch.testing.assert_close(w, torch.tensor([-math.pi, -math.pi, -math.pi + 0.1, -0.2], dtype=torch.float64))


def test_quaternion_helper_consistency():
    """bev_T_cam built from quaternions keeps the camera optical axis (sanity of the fixtures above)."""
    q = np.array([0.5, -0.5, 0.5, -0.5])  # nuScenes-like front camera: z_cam -> +x_ego
    np.testing.assert_allclose(quat_to_matrix(q) @ [0, 0, 1], [1, 0, 0], atol=1e-12)

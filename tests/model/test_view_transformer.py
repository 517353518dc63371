"""View transformer: view symmetry of the polar grid (the paper's core claim), the plan cache, fast == naive,
and on the REAL fixtures: LiDAR points inside GT boxes, lifted at their true depth through the frustum, land in
the polar cells of those boxes — point by point and through a full forward pass."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.data.loading.sensor_io import read_lidar_points
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.geometry.transforms import invert_transform, transform_points
from polarbevdet.model.frustum import DepthBins, pixel_to_feature_cell, reference_rig_geometry
from polarbevdet.model.view_transformer import ViewTransformer

GEN = torch.Generator().manual_seed(5)
IMAGE, FEAT = (256, 704), (16, 44)
BINS = DepthBins()


def rot_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    m = torch.eye(4, dtype=torch.float64)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    return m


def rotated(geom: CameraGeometry, angle: float) -> CameraGeometry:
    """Every camera's extrinsics rotated about the BEV z-axis (the grid origin)."""
    return CameraGeometry(geom.pix_T_cam.clone(), geom.post_T_img.clone(), rot_z(angle) @ geom.bev_T_cam)


def vt(grid, **kw) -> ViewTransformer:
    return ViewTransformer(grid=grid, depth_bins=BINS, image_size=IMAGE, feature_size=FEAT, **kw)


def random_inputs(b: int, n: int, c: int = 8):
    depth = torch.randn((b, n, BINS.num_bins, *FEAT), generator=GEN).softmax(dim=2)
    return depth, torch.randn((b, n, c, *FEAT), generator=GEN)


@pytest.fixture(scope="module")
def rig() -> CameraGeometry:
    """The real nuScenes rig, turned by a generic angle so that no frustum ray sits on a cell edge."""
    return rotated(reference_rig_geometry(1), 0.37 * PolarGrid().azimuth_step)


# -- view symmetry -------------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [1, 7, 64, 200])
def test_rotating_all_cameras_by_k_bins_rolls_the_polar_map_by_k_columns(rig, k):
    grid = PolarGrid()
    model = vt(grid)
    depth, context = random_inputs(1, 6)
    angle = k * grid.azimuth_step
    base, turned = model(depth, context, rig), model(depth, context, rotated(rig, angle))
    assert base.abs().sum() > 0
    torch.testing.assert_close(turned, torch.roll(base, k, dims=-1), rtol=1e-5, atol=1e-6)
    # the binning itself: same row, column + k (mod N_θ), nothing gained or dropped
    cells, cells_turned = model.cells(rig), model.cells(rotated(rig, angle))
    inside = cells >= 0
    assert torch.equal(inside, cells_turned >= 0)
    rows, cols = cells[inside] // grid.n_azimuth, cells[inside] % grid.n_azimuth
    expected = rows * grid.n_azimuth + (cols + k) % grid.n_azimuth
    assert torch.equal(cells_turned[inside], expected)


@pytest.mark.parametrize("k", [1, 7])
def test_the_cartesian_map_does_not_shift_by_whole_cells(rig, k):
    grid = CartesianGrid()
    model = vt(grid)
    depth, context = random_inputs(1, 6)
    base = model(depth, context, rig)
    turned = model(depth, context, rotated(rig, k * PolarGrid().azimuth_step))
    best = min(
        float((turned - torch.roll(base, (dy, dx), dims=(-2, -1))).norm() / base.norm())
        for dy in range(-4, 5) for dx in range(-4, 5)
    )
    assert best > 0.2  # no integer shift reproduces the rotated map
    # the polar analogue of the same comparison is exact (see the test above), so the failure is the grid's


def test_ring_of_identical_cameras_gives_identical_per_view_slices():
    grid = PolarGrid()
    n = 8
    base = reference_rig_geometry(1, channels=("CAM_FRONT",))
    offset = 0.41 * grid.azimuth_step
    bev_T_cam = torch.stack([rot_z(offset + i * 2 * math.pi / n) @ base.bev_T_cam[0, 0] for i in range(n)])[None]
    ring = CameraGeometry(base.pix_T_cam.expand(1, n, 3, 3).clone(), base.post_T_img.expand(1, n, 3, 3).clone(),
                          bev_T_cam)
    depth, context = random_inputs(1, 1)
    depth, context = depth.expand(1, n, *depth.shape[2:]), context.expand(1, n, *context.shape[2:])  # same "images"
    bev = vt(grid)(depth, context, ring)
    width = grid.n_azimuth // n
    slices = bev.unflatten(-1, (n, width))  # B, C, rows, view, width
    assert slices[..., 0, :].abs().sum() > 0
    for i in range(1, n):
        torch.testing.assert_close(slices[..., i, :], slices[..., 0, :], rtol=1e-5, atol=1e-6)
    # a ring with one camera turned by half a cell breaks it (the test can fail)
    bev_T_cam[0, 3] = rot_z(0.5 * grid.azimuth_step) @ bev_T_cam[0, 3]
    broken = vt(grid)(depth, context, ring)
    assert (broken.unflatten(-1, (n, width)) - slices[..., :1, :]).abs().max() > 1e-2


# -- cache and reference ---------------------------------------------------------------------------------
def test_plan_cache_is_keyed_on_geometry_values(rig):
    model = vt(PolarGrid())
    depth, context = random_inputs(1, 6)
    first = model(depth, context, rig)
    copy = CameraGeometry(rig.pix_T_cam.clone(), rig.post_T_img.clone(), rig.bev_T_cam.clone())
    torch.testing.assert_close(model(depth, context, copy), first)
    assert (model.cache_misses, model.cache_hits) == (1, 1)
    copy.bev_T_cam[0, 2, 0, 3] += 0.25  # in-place change of the same tensor object: must not be stale
    moved = model(depth, context, copy)
    assert (model.cache_misses, model.cache_hits) == (2, 1)
    torch.testing.assert_close(moved, vt(PolarGrid(), cache_plan=False)(depth, context, copy))
    assert (moved - first).abs().max() > 1e-3
    copy.post_T_img[0, 0, 0, 2] -= 3.0  # image augmentation changed
    model(depth, context, copy)
    copy.pix_T_cam[0, 1, 1, 1] *= 1.01  # intrinsics changed
    model(depth, context, copy)
    assert model.cache_misses == 4
    model(depth, context, CameraGeometry(rig.pix_T_cam.float(), rig.post_T_img.float(), rig.bev_T_cam.float()))
    assert model.cache_misses == 5  # float32 rounding of the geometry is a different geometry
    uncached = vt(PolarGrid(), cache_plan=False)
    uncached(depth, context, rig), uncached(depth, context, rig)
    assert uncached.cache_hits == 0 and len(uncached._cache) == 0
    model.clear_cache()
    assert len(model._cache) == 0


@pytest.mark.parametrize("grid", [PolarGrid(), CartesianGrid(n_x=64, n_y=96, x_min=-30, x_max=34, y_min=-40, y_max=56)],
                         ids=["polar", "cartesian"])
def test_fast_equals_naive_through_the_view_transformer(rig, grid):
    depth, context = random_inputs(1, 6, c=5)
    geom = CameraGeometry(rig.pix_T_cam, rig.post_T_img, rot_z(0.3) @ rig.bev_T_cam)
    outs = []
    for fast in (True, False):
        d, c = depth.clone().requires_grad_(True), context.clone().requires_grad_(True)
        out = vt(grid, fast_pooling=fast)(d, c, geom)
        (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        outs.append((out.detach(), d.grad, c.grad))
    for a, b in zip(*outs):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    assert outs[0][0].shape == (1, 5, *grid.shape)


def test_bad_shapes_are_rejected(rig):
    model = vt(PolarGrid())
    depth, context = random_inputs(1, 6)
    with pytest.raises(ValueError, match="depth has shape"):
        model(depth[:, :, :-1], context, rig)
    with pytest.raises(ValueError, match="context has shape"):
        model(depth, context[..., :-1], rig)
    with pytest.raises(TypeError):
        ViewTransformer(grid="polar", depth_bins=BINS, image_size=IMAGE, feature_size=FEAT)  # type: ignore[arg-type]


def test_module_dtype_casts_do_not_round_the_frustum():
    model = vt(PolarGrid()).half()
    assert model.frustum.dtype == torch.float64 and model.frustum[-1, -1, -1, 0] == 695.5


# -- the real fixtures -----------------------------------------------------------------------------------
def _real_setup(root, version):
    rec = load_samples(root, version, check_files=True)[0]
    keyego_T_cam = np.stack([c.keyego_T_cam(rec.global_T_ego) for c in rec.cameras])  # N, 4, 4
    pts = transform_points(rec.lidar.ego_T_lidar, read_lidar_points(root / rec.lidar.path)[:, :3])  # key ego
    return rec, keyego_T_cam, pts


def _augmentations():
    """(post_T_img, bev_T_ego-builder) pairs: test-time resize/crop; and flip + rotate + BDA with origin shift."""
    s, crop_top = 0.44, 900 * 0.44 - 256
    test = np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5 - crop_top], [0, 0, 1]])
    a = math.radians(4.0)
    centre = np.array([[1, 0, 352], [0, 1, 128], [0, 0, 1]])
    rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    flip = np.array([[-1, 0, 703], [0, 1, 0], [0, 0, 1]])
    train = centre @ rot @ np.linalg.inv(centre) @ flip @ test
    bda = np.eye(4)
    bda[:3, :3] = np.diag([1.0, -1.0, 1.0]) @ (1.03 * rot_z(math.radians(17.0))[:3, :3].numpy())
    return [("test-time", test, lambda c: np.eye(4)), ("flip+rotate+BDA", train, lambda c: bda @ _shift(-c))]


def _shift(t):
    m = np.eye(4)
    m[:3, 3] = t
    return m


def _points_in_boxes(pts, gt):
    d = pts[:, None, :] - gt.center_ego[None]  # P, M, 3
    c, s = np.cos(gt.yaw_ego), np.sin(gt.yaw_ego)
    lx, ly = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
    half = gt.size_lwh / 2
    inside = (np.abs(lx) <= half[:, 0]) & (np.abs(ly) <= half[:, 1]) & (np.abs(d[..., 2]) <= half[:, 2])
    return inside.any(1), inside.argmax(1)


def _box_cells(gt, m, bev_T_ego, grid, step=0.02) -> set[tuple[int, int]]:
    l, w = gt.size_lwh[m, :2]
    xx, yy = np.meshgrid(np.arange(-l / 2, l / 2 + 1e-9, step), np.arange(-w / 2, w / 2 + 1e-9, step))
    c, s = math.cos(gt.yaw_ego[m]), math.sin(gt.yaw_ego[m])
    xy = gt.center_ego[m, :2] + np.c_[xx.ravel() * c - yy.ravel() * s, xx.ravel() * s + yy.ravel() * c]
    r, col, v = grid.cell_index(transform_points(bev_T_ego, np.c_[xy, np.full(len(xy), gt.center_ego[m, 2])]))
    return set(zip(r[v].tolist(), col[v].tolist()))


def _near(cell, cells, n_az) -> bool:
    return any((cell[0] + dr, (cell[1] + dc) % n_az) in cells for dr in (-1, 0, 1) for dc in (-1, 0, 1))


@pytest.mark.parametrize("which", ["real_a", "real_b"])
def test_real_lidar_points_lifted_at_their_depth_land_in_their_boxes_cells(which, request):
    root = request.getfixturevalue(which)
    version = "v1.0-mini" if which == "real_a" else "v1.0-trainval"
    rec, keyego_T_cam, pts = _real_setup(root, version)
    grid = PolarGrid()
    model = vt(grid)
    has_box, box_of = _points_in_boxes(pts, rec.gt)
    assert has_box.sum() > 500
    intrinsics = torch.from_numpy(np.stack([c.intrinsics for c in rec.cameras]))[None]
    for name, post, bev_builder in _augmentations():
        bev_T_ego = bev_builder(np.r_[keyego_T_cam[:, :2, 3].mean(0), 0.0])
        geoms = {
            "right": CameraGeometry(intrinsics, torch.from_numpy(np.broadcast_to(post, (6, 3, 3)).copy())[None],
                                    torch.from_numpy(bev_T_ego @ keyego_T_cam)[None]),
            "post_T_img ignored": CameraGeometry(intrinsics, torch.eye(3, dtype=torch.float64).expand(1, 6, 3, 3),
                                                 torch.from_numpy(bev_T_ego @ keyego_T_cam)[None]),
        }
        lidar_row, _, lidar_ok = grid.cell_index(transform_points(bev_T_ego, pts[has_box]))
        in_grid = lidar_ok & (lidar_row < grid.n_radius - 1)  # the lifted point cannot leave the grid radially
        box_cells: dict[int, set] = {}
        for label, geom in geoms.items():
            cells = model.cells(geom)[0]  # N, D, Hf, Wf  — exactly what the pooling uses
            total = exact = near = 0
            for n in range(6):
                p_cam = transform_points(invert_transform(keyego_T_cam[n]), pts[has_box])
                uvw = p_cam @ (post @ rec.cameras[n].intrinsics).T
                front = p_cam[:, 2] > 0.5
                uv = torch.from_numpy(uvw[:, :2] / np.where(front, uvw[:, 2], 1.0)[:, None])
                row, col, inside = pixel_to_feature_cell(uv, IMAGE, FEAT)
                k = BINS.bin_index(torch.from_numpy(p_cam[:, 2]))
                sel = np.flatnonzero(front & inside.numpy() & (k >= 0).numpy() & in_grid)
                frustum_cells = cells[n, k[sel], row[sel], col[sel]]
                for i, fc in zip(sel.tolist(), frustum_cells.tolist()):
                    m = int(box_of[has_box][i])
                    if m not in box_cells:
                        box_cells[m] = _box_cells(rec.gt, m, bev_T_ego, grid)
                    cell = (fc // grid.n_azimuth, fc % grid.n_azimuth) if fc >= 0 else (-99, -99)
                    total += 1
                    exact += cell in box_cells[m]
                    near += _near(cell, box_cells[m], grid.n_azimuth)
            assert total > 500, (name, label)
            if label == "right":
                assert near == total, f"{name}: {total - near} of {total} points more than one cell from their box"
                assert exact / total > 0.95, f"{name}: only {exact}/{total} in their box's cells"
            else:  # negative control: the test sees a wrong geometry
                assert exact / total < 0.5, f"{label}: {exact}/{total} still in their boxes"


def test_real_forward_pass_puts_each_boxes_features_in_its_cells(real_b):
    """Full forward: depth one-hot at the nearest in-box LiDAR point of each feature cell, context = that box's
    indicator; the pooled map of every box channel lies in that box's polar cells (±1 cell)."""
    rec, keyego_T_cam, pts = _real_setup(real_b, "v1.0-trainval")
    grid = PolarGrid()
    name, post, bev_builder = _augmentations()[1]
    bev_T_ego = bev_builder(np.r_[keyego_T_cam[:, :2, 3].mean(0), 0.0])
    geom = CameraGeometry(torch.from_numpy(np.stack([c.intrinsics for c in rec.cameras]))[None],
                          torch.from_numpy(np.broadcast_to(post, (6, 3, 3)).copy())[None],
                          torch.from_numpy(bev_T_ego @ keyego_T_cam)[None])
    has_box, box_of = _points_in_boxes(pts, rec.gt)
    boxes = sorted(set(box_of[has_box].tolist()))
    channel = {m: i for i, m in enumerate(boxes)}
    depth = torch.zeros((1, 6, BINS.num_bins, *FEAT))
    context = torch.zeros((1, 6, len(boxes), *FEAT))
    nearest = torch.full((6, *FEAT), np.inf)
    for n in range(6):
        p_cam = transform_points(invert_transform(keyego_T_cam[n]), pts[has_box])
        uvw = p_cam @ (post @ rec.cameras[n].intrinsics).T
        front = p_cam[:, 2] > 0.5
        uv = torch.from_numpy(uvw[:, :2] / np.where(front, uvw[:, 2], 1.0)[:, None])
        row, col, inside = pixel_to_feature_cell(uv, IMAGE, FEAT)
        k = BINS.bin_index(torch.from_numpy(p_cam[:, 2]))
        for i in np.flatnonzero(front & inside.numpy() & (k >= 0).numpy()):
            r, c, z = int(row[i]), int(col[i]), float(p_cam[i, 2])
            if z < nearest[n, r, c]:
                nearest[n, r, c] = z
                depth[0, n, :, r, c] = 0
                depth[0, n, int(k[i]), r, c] = 1
                context[0, n, :, r, c] = 0
                context[0, n, channel[int(box_of[has_box][i])], r, c] = 1
    bev = vt(grid)(depth, context, geom)[0]  # boxes, rows, cols
    checked, inside_mass, total_mass = 0, 0.0, 0.0
    for m, ch in channel.items():
        mass = bev[ch]
        if mass.sum() == 0:  # all its points beyond the grid or behind nearer points of other boxes
            continue
        cells = _box_cells(rec.gt, m, bev_T_ego, grid)
        nz = mass.nonzero().tolist()
        assert all(_near((r, c), cells, grid.n_azimuth) for r, c in nz), f"box {m}: features outside its cells"
        inside_mass += sum(float(mass[r, c]) for r, c in nz if (r, c) in cells)
        total_mass += float(mass.sum())
        checked += 1
    assert checked >= 10 and inside_mass / total_mass > 0.95

"""LiDAR depth targets (real fixture, devkit oracle) and the camera-aware depth net + its loss."""

from __future__ import annotations

import json
import math
import subprocess
import textwrap

import numpy as np
import pytest
import torch

from polarbevdet.data.loading.augment import ImageAug, image_aug_matrix
from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.data.loading.depth_target import depth_map, lidar_to_camera, project_points
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.data.loading.sensor_io import read_lidar_points
from polarbevdet.model.depth_net import DepthNet, camera_parameters, depth_loss
from polarbevdet.model.frustum import DepthBins, make_frustum, pixel_to_feature_cell

# The devkit's own projection (NuScenesExplorer.map_pointcloud_to_image: lidar -> ego -> global -> camera
# ego -> camera -> pixels, min_dist 1 m, 1-pixel margin), run in the devkit environment.
ORACLE = textwrap.dedent("""
    import json, sys
    import numpy as np
    from nuscenes.nuscenes import NuScenes
    nusc = NuScenes(version="v1.0-mini", dataroot=sys.argv[1], verbose=False)
    s = nusc.sample[0]
    out = {}
    for ch in ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]:
        pts, depth, _ = nusc.explorer.map_pointcloud_to_image(s["data"]["LIDAR_TOP"], s["data"][ch])
        out[ch] = {"uv": pts[:2].T.tolist(), "depth": depth.tolist()}
    print(json.dumps(out))
""")


@pytest.fixture(scope="module")
def real_sample(real_a):
    rec = load_samples(real_a, "v1.0-mini")[0]
    points = read_lidar_points(real_a / rec.lidar.path)
    return rec, points


@pytest.mark.devkit
def test_lidar_projection_matches_devkit(real_a, real_sample, devkit_python, tmp_path):
    script = tmp_path / "oracle.py"
    script.write_text(ORACLE)
    res = subprocess.run([devkit_python, str(script), str(real_a)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    oracle = json.loads(res.stdout.strip().splitlines()[-1])
    rec, points = real_sample
    for cam in rec.cameras:
        uv, d = project_points(lidar_to_camera(points, rec.lidar, cam), cam.intrinsics, np.eye(3))
        keep = (d > 1.0) & (uv[:, 0] > 1) & (uv[:, 0] < cam.width - 1) & (uv[:, 1] > 1) & (uv[:, 1] < cam.height - 1)
        ref_uv = np.asarray(oracle[cam.channel]["uv"])
        ref_d = np.asarray(oracle[cam.channel]["depth"])
        assert keep.sum() == len(ref_d) > 500, cam.channel
        # the devkit transforms the cloud in float32: agreement to its precision (max 0.023 px measured)
        np.testing.assert_allclose(uv[keep], ref_uv, atol=0.05)
        np.testing.assert_allclose(d[keep], ref_d, atol=2e-3)


def _reference_depth_cells(uv: np.ndarray, d: np.ndarray, h: int, w: int, stride: int, lo: float, hi: float):
    """Plain-python min depth per cell (pixel-centre convention: cell c covers [c·s - ½, (c+1)·s - ½))."""
    best: dict[tuple[int, int], float] = {}
    for (u, v), z in zip(uv, d):
        if not (np.isfinite(u) and np.isfinite(v)) or not (lo <= z < hi):
            continue
        c, r = math.floor((u + 0.5) / stride), math.floor((v + 0.5) / stride)
        if 0 <= r < h // stride and 0 <= c < w // stride:
            best[(r, c)] = min(best.get((r, c), math.inf), z)
    return best


@pytest.mark.parametrize("aug", [ImageAug(resize=1.0, crop_xy=(0, 4), out_size=(896, 1600)),
                                 ImageAug(resize=0.44, crop_xy=(0, 140), out_size=(256, 704)),
                                 ImageAug(resize=0.52, crop_xy=(71, 212), out_size=(256, 704), flip=True,
                                          rotate_deg=-4.9)])
def test_depth_target_is_min_depth_of_projected_points(real_sample, aug):
    rec, points = real_sample
    post = image_aug_matrix(aug)
    h, w = aug.out_size
    total_fg = 0
    for cam in rec.cameras:
        pts = lidar_to_camera(points, rec.lidar, cam)
        dm = depth_map(pts, cam.intrinsics, post, image_size=(h, w), stride=16, depth_range=(1.0, 52.0))
        assert dm.shape == (h // 16, w // 16) and dm.dtype == np.float32
        # reference: project with the ORIGINAL intrinsics, then move the pixels with post_T_img
        uv0, d = project_points(pts, cam.intrinsics, np.eye(3))
        uv = uv0 @ post[:2, :2].T + post[:2, 2]
        best = _reference_depth_cells(uv, d, h, w, 16, 1.0, 52.0)
        fg = np.argwhere(dm > 0)
        assert {(int(r), int(c)) for r, c in fg} == set(best)  # no point -> background, and vice versa
        for (r, c), z in best.items():
            assert dm[r, c] == pytest.approx(z, abs=1e-5)
        total_fg += len(best)
        # the cells agree with the frustum's rule
        row, col, inside = pixel_to_feature_cell(torch.from_numpy(uv[np.isfinite(uv).all(1)]), (h, w), (h // 16, w // 16))
        assert set(zip(row[inside].tolist(), col[inside].tolist())) >= set(best)
    assert total_fg > 300


def test_depth_range_and_points_behind():
    k = np.array([[100.0, 0, 31.5], [0, 100.0, 15.5], [0, 0, 1]])
    pts = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 7.0], [0.0, 0.0, 60.0], [0.0, 0.0, -5.0], [0.05, 0.0, 0.5]])
    dm = depth_map(pts, k, np.eye(3), image_size=(32, 64), stride=16, depth_range=(1.0, 52.0))
    # (31.5, 15.5) lies in cell (1, 2): c = floor(32 / 16) = 2, r = floor(16 / 16) = 1
    assert dm[1, 2] == pytest.approx(7.0) and (dm > 0).sum() == 1
    # without a range the 0.5 m point (u = 31.5 + 100·0.05/0.5 = 41.5, the same cell) is the minimum;
    # the point behind the camera never projects
    dm = depth_map(pts, k, np.eye(3), image_size=(32, 64), stride=16)
    assert dm[1, 2] == pytest.approx(0.5) and (dm > 0).sum() == 1 and dm.min() == 0.0


def _geometry(b: int, n: int, seed: int = 0) -> CameraGeometry:
    g = torch.Generator().manual_seed(seed)
    k = torch.tensor([[500.0, 0, 352], [0, 500.0, 128], [0, 0, 1]]).expand(b, n, 3, 3).clone()
    k[..., 0, 0] += torch.rand(b, n, generator=g) * 50
    post = torch.eye(3).expand(b, n, 3, 3).clone()
    post[..., :2, :2] *= 0.44
    post[..., 1, 2] = -140.0
    bev = torch.eye(4).expand(b, n, 4, 4).clone()
    bev[..., :3, 3] = torch.randn(b, n, 3, generator=g)
    return CameraGeometry(pix_T_cam=k, post_T_img=post, bev_T_cam=bev)


def test_camera_parameters_layout():
    geo = _geometry(2, 3)
    p = camera_parameters(geo)
    assert p.shape == (2, 3, 33)
    torch.testing.assert_close(p[..., :9], geo.pix_T_cam.reshape(2, 3, 9))
    post_rot = p[..., 9:18].reshape(2, 3, 3, 3)
    torch.testing.assert_close(post_rot[..., :2, :2], geo.post_T_img[..., :2, :2])
    assert torch.all(post_rot[..., :2, 2] == 0) and torch.all(post_rot[..., 2, 2] == 1)
    torch.testing.assert_close(p[..., 18:21], torch.cat([geo.post_T_img[..., :2, 2], torch.zeros(2, 3, 1)], -1))
    torch.testing.assert_close(p[..., 21:30], geo.bev_T_cam[..., :3, :3].reshape(2, 3, 9))
    torch.testing.assert_close(p[..., 30:], geo.bev_T_cam[..., :3, 3])


def test_depth_net_shapes_and_camera_gating():
    torch.manual_seed(0)
    net = DepthNet(in_channels=48, mid_channels=32, context_channels=16, num_bins=26, num_res_blocks=1)
    feats = torch.randn(2, 3, 48, 8, 22)
    geo = _geometry(2, 3)
    net.train()
    net(feats, geo)  # give the camera BN some statistics
    net.eval()
    logits, ctx = net(feats, geo)
    assert logits.shape == (2, 3, 26, 8, 22) and ctx.shape == (2, 3, 16, 8, 22)
    geo2 = _geometry(2, 3, seed=5)
    logits2, ctx2 = net(feats, geo2)
    torch.testing.assert_close(ctx, ctx2)  # context ignores the cameras
    assert not torch.allclose(logits, logits2)  # depth depends on them
    blind = DepthNet(in_channels=48, mid_channels=32, context_channels=16, num_bins=26, num_res_blocks=1,
                     camera_aware=False).eval()
    torch.testing.assert_close(blind(feats, geo)[0], blind(feats, geo2)[0])
    # views are independent
    feats2 = feats.clone()
    feats2[:, 1] = torch.randn_like(feats2[:, 1])
    l3, _ = net(feats2, geo)
    torch.testing.assert_close(l3[:, [0, 2]], logits[:, [0, 2]])


def test_depth_loss_values():
    bins = DepthBins(start=1.0, stop=52.0, step=2.0)  # 26 bins, d_k = 1 + 2k
    d = bins.num_bins
    target = torch.zeros(1, 2, 4, 5)
    target[0, 0, 1, 2] = 5.2  # nearest: bin 2 (d = 5); floor: bin 2
    target[0, 1, 3, 4] = 6.4  # nearest: bin 3 (d = 7); floor: bin 2
    target[0, 1, 0, 0] = 80.0  # beyond the bins: background
    probs = torch.full((1, 2, d, 4, 5), 1.0 / d)
    uniform = -math.log(1.0 / d) - (d - 1) * math.log(1.0 - 1.0 / d)
    assert depth_loss(probs, target, bins=bins).item() == pytest.approx(uniform, rel=1e-5)
    # perfect one-hot at the right bins -> ~0; at the floor bins it is wrong for the second cell
    perfect = torch.full_like(probs, 1e-6)
    perfect[0, 0, 2, 1, 2] = 1.0
    perfect[0, 1, 3, 3, 4] = 1.0
    assert depth_loss(perfect, target, bins=bins).item() < 1e-4
    assert depth_loss(perfect, target, bins=bins, rounding="floor").item() > 5.0
    # background cells do not matter
    other = perfect.clone()
    other[0, :, :, 0, 0] = 0.5
    assert depth_loss(other, target, bins=bins).item() == pytest.approx(depth_loss(perfect, target, bins=bins).item())
    # no foreground: zero, with a gradient path
    p = probs.clone().requires_grad_(True)
    z = depth_loss(p, torch.zeros(1, 2, 4, 5), bins=bins)
    z.backward()
    assert z.item() == 0.0 and p.grad is not None
    assert make_frustum((64, 80), (4, 5), bins).shape == (d, 4, 5, 3)

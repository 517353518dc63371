"""Image and BEV augmentation: the warped image and the boxes agree with the matrices, exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from polarbevdet.data.loading.augment import (
    BDAParams,
    ImageAug,
    bda_matrix,
    bev_T_ego_matrix,
    camera_center,
    image_aug_matrix,
    sample_bda,
    sample_image_aug,
    transform_boxes,
    warp_image,
)
from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.data.loading.depth_target import lidar_to_camera, project_points
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.data.loading.sensor_io import read_image_rgb, read_lidar_points
from polarbevdet.geometry.transforms import box_corners, transform_points
from polarbevdet.model.config import AugmentConfig
from polarbevdet.model.frustum import bev_to_pixels, frustum_to_bev

AUGS = [
    ImageAug(resize=0.44, crop_xy=(0, 140), out_size=(256, 704)),  # the test-time augmentation
    ImageAug(resize=0.5, crop_xy=(37, 150), out_size=(256, 704), flip=True),
    ImageAug(resize=0.47, crop_xy=(12, 167), out_size=(256, 704), flip=True, rotate_deg=4.7),
    ImageAug(resize=0.39, crop_xy=(-9, 95), out_size=(256, 704), rotate_deg=-5.3),  # window leaves the image
]


def _ramp(h: int, w: int) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)  # pixel-centre coordinates
    return np.stack([u, v], axis=-1).astype(np.float32)  # H, W, 2: each pixel holds its own (u, v)


@pytest.mark.parametrize("aug", AUGS)
def test_warped_image_follows_post_T_img(aug):
    """Warp an image whose pixels hold their own coordinates: output pixel p' must hold post_T_img⁻¹ p'."""
    src = _ramp(900, 1600)
    out = warp_image(src, aug)  # H', W', 2
    inv = np.linalg.inv(image_aug_matrix(aug))
    v, u = np.mgrid[0:aug.out_size[0], 0:aug.out_size[1]].astype(np.float64)
    expect_u = inv[0, 0] * u + inv[0, 1] * v + inv[0, 2]
    expect_v = inv[1, 0] * u + inv[1, 1] * v + inv[1, 2]
    margin = 3.0 / aug.resize  # away from the source border (the resize filter is truncated there)
    inside = (expect_u > margin) & (expect_u < 1600 - 1 - margin) & (expect_v > margin) & (expect_v < 900 - 1 - margin)
    assert inside.mean() > 0.8
    err = np.hypot(out[..., 0] - expect_u, out[..., 1] - expect_v)[inside] * aug.resize  # in output pixels
    assert err.max() < 0.06, err.max()
    # outside the source: black
    outside = (expect_u < -1) | (expect_u > 1600) | (expect_v < -1) | (expect_v > 900)
    assert np.all(out[outside] == 0)


def test_uint8_and_float_warps_agree():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (90, 160, 3), dtype=np.uint8)
    for aug in (ImageAug(resize=0.5, crop_xy=(4, 9), out_size=(32, 64), flip=True),
                ImageAug(resize=0.45, crop_xy=(4, 9), out_size=(32, 64), rotate_deg=3.0)):
        a = warp_image(img, aug).astype(np.float32)
        b = warp_image(img.astype(np.float32), aug)
        assert a.shape == b.shape == (32, 64, 3)
        assert np.abs(a - b).max() <= 2.0 and np.abs(a - b).mean() < 0.7  # 8-bit rounding, twice at most


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample (H, W, C) at pixel-centre coordinates uv (P, 2)."""
    u, v = uv[:, 0], uv[:, 1]
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = (u - u0)[:, None], (v - v0)[:, None]
    f = img.astype(np.float64)
    return ((1 - fu) * (1 - fv) * f[v0, u0] + fu * (1 - fv) * f[v0, u0 + 1]
            + (1 - fu) * fv * f[v0 + 1, u0] + fu * fv * f[v0 + 1, u0 + 1])


def test_lidar_points_hit_the_same_content_in_the_warped_real_image(real_a):
    """A 3D point projected with post_T_img @ K sees what it saw in the original image (real fixture)."""
    rec = load_samples(real_a, "v1.0-mini")[0]
    cam = rec.cameras[0]
    img = read_image_rgb(real_a / cam.image_path)
    pts = lidar_to_camera(read_lidar_points(real_a / rec.lidar.path), rec.lidar, cam)
    aug = ImageAug(resize=0.5, crop_xy=(60, 180), out_size=(256, 704), flip=True, rotate_deg=5.0)
    post = image_aug_matrix(aug)
    warped = warp_image(img, aug)
    uv0, _ = project_points(pts, cam.intrinsics, np.eye(3))
    uv1, _ = project_points(pts, cam.intrinsics, post)
    ok = np.isfinite(uv0).all(1) & (uv0[:, 0] > 4) & (uv0[:, 0] < 1595) & (uv0[:, 1] > 4) & (uv0[:, 1] < 895)
    ok &= (uv1[:, 0] > 1) & (uv1[:, 0] < 702) & (uv1[:, 1] > 1) & (uv1[:, 1] < 254)
    assert ok.sum() > 1000
    # compare with the original image blurred to the same resolution, so only geometry can differ
    from PIL import Image, ImageFilter

    blurred = np.asarray(Image.fromarray(img).filter(ImageFilter.BoxBlur(1)))
    a = _bilinear(blurred, uv0[ok])
    b = _bilinear(warped, uv1[ok])
    err = np.abs(a - b).mean()
    # the same sampling with a 2-pixel error in the matrix is much worse
    shifted = np.array([[1.0, 0, 2.0], [0, 1.0, 0], [0, 0, 1]]) @ post
    uv2, _ = project_points(pts, cam.intrinsics, shifted)
    ok2 = (uv2[ok, 0] > 1) & (uv2[ok, 0] < 702)
    err_shifted = np.abs(a[ok2] - _bilinear(warped, uv2[ok][ok2])).mean()
    assert err < 2.0 and err < 0.4 * err_shifted, (err, err_shifted)  # measured 1.04 vs 4.28


def test_sample_image_aug_train_and_test():
    cfg = AugmentConfig()
    test = sample_image_aug(None, src_size=(900, 1600), out_size=(256, 704), cfg=cfg, train=False)
    assert test.resize == pytest.approx(0.44) and not test.flip and test.rotate_deg == 0.0
    new_h, new_w = int(900 * 0.44), int(1600 * 0.44)
    assert test.crop_xy == ((new_w - 704) // 2, new_h - 256)  # centred, bottom crop
    post = image_aug_matrix(test)
    # the bottom row of the source maps to the bottom row of the output
    bottom = post @ np.array([800.0, 899.5, 1.0])
    assert bottom[1] == pytest.approx(255.5, abs=0.5)

    rng = np.random.default_rng(0)
    draws = [sample_image_aug(rng, src_size=(900, 1600), out_size=(256, 704), cfg=cfg, train=True) for _ in range(400)]
    resizes = np.array([d.resize for d in draws])
    assert resizes.min() >= 0.44 - 0.06 and resizes.max() <= 0.44 + 0.11 and resizes.std() > 0.03
    assert 0.4 < np.mean([d.flip for d in draws]) < 0.6
    rots = np.array([d.rotate_deg for d in draws])
    assert np.abs(rots).max() <= 5.4 and rots.std() > 2
    for d in draws:  # bottom crop and a horizontal offset inside the resized image
        nh, nw = int(900 * d.resize), int(1600 * d.resize)
        assert d.crop_xy[1] == nh - 256 and 0 <= d.crop_xy[0] <= max(0, nw - 704)
    # sources of another size (the 800x450 sample data): resize relative to the source width
    small = sample_image_aug(None, src_size=(450, 800), out_size=(128, 352), cfg=cfg, train=False)
    assert small.resize == pytest.approx(0.44)
    off = AugmentConfig(image_aug=False)
    assert sample_image_aug(rng, src_size=(900, 1600), out_size=(256, 704), cfg=off, train=True) == test


def _random_boxes(rng, m=50):
    b = np.zeros((m, 9))
    b[:, :2] = rng.uniform(-50, 50, (m, 2))
    b[:, 2] = rng.uniform(-2, 2, m)
    b[:, 3:6] = rng.uniform(0.5, 10, (m, 3))
    b[:, 6] = rng.uniform(-math.pi, math.pi, m)
    b[:, 7:9] = rng.normal(0, 5, (m, 2))
    return b


def test_bda_flip_rules_and_rotation():
    rng = np.random.default_rng(1)
    boxes = _random_boxes(rng)
    fx = transform_boxes(boxes, bda_matrix(BDAParams(flip_dx=True)))
    np.testing.assert_allclose(np.cos(fx[:, 6]), np.cos(math.pi - boxes[:, 6]), atol=1e-12)
    np.testing.assert_allclose(np.sin(fx[:, 6]), np.sin(math.pi - boxes[:, 6]), atol=1e-12)
    np.testing.assert_allclose(fx[:, [0, 7]], -boxes[:, [0, 7]])
    fy = transform_boxes(boxes, bda_matrix(BDAParams(flip_dy=True)))
    np.testing.assert_allclose(np.sin(fy[:, 6]), -np.sin(boxes[:, 6]), atol=1e-12)
    np.testing.assert_allclose(fy[:, [1, 8]], -boxes[:, [1, 8]])
    r = transform_boxes(boxes, bda_matrix(BDAParams(rot_deg=30.0, scale=1.05)))
    d = np.angle(np.exp(1j * (r[:, 6] - boxes[:, 6] - math.radians(30.0))))
    np.testing.assert_allclose(d, 0.0, atol=1e-12)
    np.testing.assert_allclose(r[:, 3:6], 1.05 * boxes[:, 3:6])
    np.testing.assert_allclose(np.hypot(r[:, 7], r[:, 8]), 1.05 * np.hypot(boxes[:, 7], boxes[:, 8]))
    assert np.all((r[:, 6] >= -math.pi) & (r[:, 6] < math.pi))


@pytest.mark.parametrize("params", [BDAParams(rot_deg=17.0, scale=0.96, flip_dx=True),
                                    BDAParams(rot_deg=-22.0, scale=1.04, flip_dy=True),
                                    BDAParams(rot_deg=5.0, scale=1.0, flip_dx=True, flip_dy=True)])
def test_bda_boxes_corners_equal_transformed_corners(params):
    """The augmented box is exactly the augmented point set of the original box (all 8 corners)."""
    rng = np.random.default_rng(2)
    boxes = _random_boxes(rng)
    m = bev_T_ego_matrix(params, origin=np.array([1.3, -0.4, 0.0]))
    out = transform_boxes(boxes, m)
    c0 = box_corners(boxes[:, :3], boxes[:, 3:6], boxes[:, 6])  # M, 8, 3
    mapped = np.stack([transform_points(m, c) for c in c0])  # M, 8, 3
    c1 = box_corners(out[:, :3], out[:, 3:6], out[:, 6])
    # same corner sets (a mirror reverses the corner order)
    dist = np.linalg.norm(mapped[:, :, None, :] - c1[:, None, :, :], axis=-1)  # M, 8, 8
    assert dist.min(axis=2).max() < 1e-9


def test_sample_bda_ranges():
    cfg = AugmentConfig()
    assert sample_bda(None, cfg=cfg, train=False) == BDAParams()
    rng = np.random.default_rng(3)
    draws = [sample_bda(rng, cfg=cfg, train=True) for _ in range(400)]
    assert max(abs(d.rot_deg) for d in draws) <= 22.5
    assert all(0.95 <= d.scale <= 1.05 for d in draws)
    assert 0.4 < np.mean([d.flip_dx for d in draws]) < 0.6 and 0.4 < np.mean([d.flip_dy for d in draws]) < 0.6


def test_bda_on_real_fixture_keeps_boxes_on_their_pixels(real_a):
    """GT box centres and the frustum agree after origin shift + BDA: same pixels, same depths."""
    rec = load_samples(real_a, "v1.0-mini")[0]
    keyego_T_cams = np.stack([c.keyego_T_cam(rec.global_T_ego) for c in rec.cameras])  # N, 4, 4
    c = camera_center(keyego_T_cams)
    np.testing.assert_allclose(c[:2], keyego_T_cams[:, :2, 3].mean(0))
    assert c[2] == 0.0 and 0.3 < abs(c[0]) < 2.5  # the rig centre is ahead of the rear axle
    gt = rec.gt
    boxes = np.concatenate([gt.center_ego, gt.size_lwh, gt.yaw_ego[:, None], np.zeros((len(gt), 2))], 1)
    k = torch.from_numpy(np.stack([cm.intrinsics for cm in rec.cameras]))[None]
    post = torch.from_numpy(image_aug_matrix(AUGS[2]))[None, None].expand(1, 6, 3, 3)

    def pixels(bev_T_ego, b):
        bev_T_cam = bev_T_ego @ keyego_T_cams  # N, 4, 4 (not rigid: BDA scales and mirrors)
        geo = CameraGeometry(pix_T_cam=k, post_T_img=post, bev_T_cam=torch.from_numpy(bev_T_cam)[None])
        out = []
        for n in range(6):
            cam_pts = transform_points(np.linalg.inv(bev_T_cam[n]), b[:, :3])
            uv, d = project_points(cam_pts, k[0, n].numpy(), post[0, n].numpy())
            out.append(np.concatenate([uv, d[:, None]], axis=1))
        return geo, np.stack(out)  # N, M, 3 (u, v, depth)

    geo0, ref = pixels(np.eye(4), boxes)
    front = ref[..., 2] > 0
    lift = bev_to_pixels(torch.from_numpy(boxes[:, :3])[None, None].expand(1, 6, -1, 3), geo0)[0].numpy()
    np.testing.assert_allclose(lift[front], ref[front], atol=1e-6)  # rigid case: the frustum's inverse agrees
    for params in (BDAParams(rot_deg=21.0, scale=1.04, flip_dx=True), BDAParams(rot_deg=-13.0, scale=0.95, flip_dy=True)):
        m = bev_T_ego_matrix(params, origin=c)
        aug_boxes = transform_boxes(boxes, m)
        geo, got = pixels(m, aug_boxes)
        np.testing.assert_allclose(got, ref, atol=1e-6)
        # the frustum point of each visible centre, at its true depth, lands on the augmented centre
        vis = (ref[..., 2] > 1) & (ref[..., 0] > 0) & (ref[..., 0] < 703) & (ref[..., 1] > 0) & (ref[..., 1] < 255)
        assert vis.sum() > 20
        back = frustum_to_bev(torch.from_numpy(ref.reshape(6, -1, 3)), geo)[0].numpy()  # N, N, M, 3
        back = back[np.arange(6), np.arange(6)]  # camera n's frustum through camera n's geometry
        np.testing.assert_allclose(back[vis], np.broadcast_to(aug_boxes[:, :3], (6,) + aug_boxes[:, :3].shape)[vis],
                                   atol=1e-6)
    # the BEV->ego transform that the batch carries undoes the augmentation
    m = bev_T_ego_matrix(BDAParams(rot_deg=10.0, scale=1.03, flip_dx=True), origin=c)
    back = transform_boxes(transform_boxes(boxes, m), np.linalg.inv(m))
    np.testing.assert_allclose(back[:, :6], boxes[:, :6], atol=1e-9)
    np.testing.assert_allclose(np.cos(back[:, 6] - boxes[:, 6]), 1.0, atol=1e-12)

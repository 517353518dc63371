"""DetectionDataset / collate on the real fixture: geometry, GT in the BEV frame, depth targets, randomness."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from polarbevdet.data.loading.augment import BDAParams, image_aug_matrix, sample_image_aug, transform_boxes, warp_image
from polarbevdet.data.loading.dataset import (
    DetectionDataset,
    bev_frame,
    collate,
    depth_target_range,
    gt_boxes_ego,
    normalize_images,
)
from polarbevdet.data.loading.depth_target import depth_map, lidar_to_camera
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.data.loading.sensor_io import read_image_rgb, read_lidar_points
from polarbevdet.errors import UserError
from polarbevdet.geometry.transforms import transform_points
from polarbevdet.model.config import apply_overrides
from polarbevdet.model.presets import get_preset


@pytest.fixture(scope="module")
def records(real_a):
    return load_samples(real_a, "v1.0-mini")


def _project(bev_T_cam: np.ndarray, k_aug: np.ndarray, points: np.ndarray) -> np.ndarray:
    cam = transform_points(np.linalg.inv(bev_T_cam), points)
    uvw = cam @ k_aug.T
    return np.concatenate([uvw[:, :2] / uvw[:, 2:], cam[:, 2:]], axis=1)  # P, 3 (u, v, depth)


def test_test_mode_item(real_a, records):
    cfg = get_preset("tiny-polar")
    rec = records[0]
    item = DetectionDataset(records, dataroot=real_a, cfg=cfg, train=False)[0]
    assert item.images.shape == (6, 3, 128, 352) and item.images.dtype == torch.float32
    assert item.depth_target is None  # no LiDAR read at test time unless asked
    np.testing.assert_array_equal(item.pix_T_cam.numpy(), np.stack([c.intrinsics for c in rec.cameras]))
    test_aug = sample_image_aug(None, src_size=(900, 1600), out_size=(128, 352), cfg=cfg.augment, train=False)
    np.testing.assert_allclose(item.post_T_img.numpy(), np.broadcast_to(image_aug_matrix(test_aug), (6, 3, 3)))
    # the image is the test-time warp, normalised
    raw = read_image_rgb(real_a / rec.cameras[3].image_path)
    mean, std = np.array(cfg.data.mean, np.float32), np.array(cfg.data.std, np.float32)
    expect = (warp_image(raw, test_aug).astype(np.float32) - mean) / std
    np.testing.assert_array_equal(item.images[3].permute(1, 2, 0).numpy(), expect)  # bit for bit
    # no BDA: the BEV frame is the key ego shifted by the mean camera position
    keyego_T_cams = np.stack([c.keyego_T_cam(rec.global_T_ego) for c in rec.cameras])
    c = keyego_T_cams[:, :2, 3].mean(0)
    ego_T_bev = item.ego_T_bev.numpy()
    np.testing.assert_allclose(ego_T_bev[:2, 3], c, atol=1e-12)
    np.testing.assert_allclose(ego_T_bev @ item.bev_T_cam.numpy(), keyego_T_cams, atol=1e-12)
    # GT: boxes with points, inside ±51.2 m, moved by -c
    boxes, labels, npts = gt_boxes_ego(rec)
    keep = npts > 0
    shifted = boxes[keep].copy()
    shifted[:, :2] -= c
    inside = (np.abs(shifted[:, 0]) <= 51.2) & (np.abs(shifted[:, 1]) <= 51.2)
    assert 0 < inside.sum() < len(rec.gt) and item.gt_boxes.shape == (inside.sum(), 9)
    np.testing.assert_allclose(item.gt_boxes.numpy(), shifted[inside].astype(np.float32), atol=1e-5)
    np.testing.assert_array_equal(item.gt_labels.numpy(), labels[keep][inside])
    assert item.global_T_ego.dtype == torch.float64 and item.sample_token == rec.token


AUGMENTED = ["augment.image_aug=true", "augment.bda=true"]  # the authors' augmentation (tiny-polar trains without)


def test_train_items_are_consistent_and_reproducible(real_a, records):
    cfg = apply_overrides(get_preset("tiny-polar"), AUGMENTED)
    ds = DetectionDataset(records, dataroot=real_a, cfg=cfg, train=True, seed=7)
    a, b = ds[0], ds[0]
    torch.testing.assert_close(a.images, b.images)
    torch.testing.assert_close(a.bev_T_cam, b.bev_T_cam)
    ds.set_epoch(1)
    c = ds[0]
    assert not torch.allclose(a.bev_T_cam, c.bev_T_cam) and not torch.allclose(a.post_T_img, c.post_T_img)
    assert not torch.allclose(DetectionDataset(records, dataroot=real_a, cfg=cfg, train=True, seed=8)[0].bev_T_cam, a.bev_T_cam)

    rec = records[0]
    for item in (a, c):
        # boxes and cameras carry the same BDA: each GT centre projects where its un-augmented centre does
        ego = item.ego_T_bev.numpy()
        centres_ego = transform_points(ego, item.gt_boxes.numpy()[:, :3].astype(np.float64))
        for n, cam in enumerate(rec.cameras):
            k_aug = item.post_T_img[n].numpy() @ item.pix_T_cam[n].numpy()
            got = _project(item.bev_T_cam[n].numpy(), k_aug, item.gt_boxes.numpy()[:, :3].astype(np.float64))
            ref = _project(cam.keyego_T_cam(rec.global_T_ego), k_aug, centres_ego)
            front = ref[:, 2] > 0.5
            np.testing.assert_allclose(got[front], ref[front], atol=2e-3)  # float32 boxes
        # the depth target is the min-depth map of this item's own augmentation
        pts = read_lidar_points(real_a / rec.lidar.path)
        for n in (0, 4):
            cam = rec.cameras[n]
            dm = depth_map(lidar_to_camera(pts, rec.lidar, cam), cam.intrinsics, item.post_T_img[n].numpy(),
                           image_size=(128, 352), stride=16, depth_range=depth_target_range(cfg))
            np.testing.assert_array_equal(item.depth_target[n].numpy(), dm)
        assert (item.depth_target > 0).float().mean() > 0.5
    # mapped back with ego_T_bev, the augmented boxes are GT boxes of the record (with points), exactly
    boxes, _, npts = gt_boxes_ego(rec)
    boxes = boxes[npts > 0]
    for item in (a, c):
        back = transform_boxes(item.gt_boxes.numpy().astype(np.float64), item.ego_T_bev.numpy())
        dist = np.linalg.norm(back[:, None, :3] - boxes[None, :, :3], axis=-1)  # M', M
        match = dist.argmin(1)
        assert dist.min(1).max() < 1e-3 and len(set(match.tolist())) == len(back)
        np.testing.assert_allclose(back[:, 3:6], boxes[match, 3:6], atol=1e-4)
        np.testing.assert_allclose(np.cos(back[:, 6] - boxes[match, 6]), 1.0, atol=1e-6)


def test_bev_frame_kept_names_each_box(records):
    """`bev_frame.kept` points every BEV box at its own GT record (instance tokens, attributes travel by it), under
    a flipping, scaling BDA; with the point filter off more boxes are kept, never different ones."""
    rec = records[0]
    cfg = get_preset("tiny-polar")
    bda = BDAParams(rot_deg=-20.0, scale=1.05, flip_dx=True)
    f = bev_frame(rec, cfg, bda)
    boxes, labels, npts = gt_boxes_ego(rec)
    assert (npts[f.kept] > 0).all() and 0 < len(f.kept) < len(boxes)
    np.testing.assert_allclose(f.boxes, transform_boxes(boxes[f.kept], f.bev_T_ego), atol=1e-9)
    np.testing.assert_array_equal(f.labels, labels[f.kept])
    np.testing.assert_allclose(f.global_T_bev @ f.bev_T_ego, rec.global_T_ego, atol=1e-9)
    cfg.data.filter_empty_gt = False
    g = bev_frame(rec, cfg, bda)
    assert set(f.kept.tolist()) < set(g.kept.tolist())
    assert (npts[np.setdiff1d(g.kept, f.kept)] == 0).all()


def test_depth_target_range_follows_rounding():
    cfg = get_preset("paper-r50-polar")
    assert depth_target_range(cfg) == pytest.approx((0.75, 51.75))
    cfg = apply_overrides(cfg, ["depth.target_rounding=floor"])
    assert depth_target_range(cfg) == pytest.approx((1.0, 52.0))


def test_collate(real_a, records):
    cfg = get_preset("tiny-cartesian")
    ds = DetectionDataset(records + records, dataroot=real_a, cfg=cfg, train=True)
    batch = collate([ds[0], ds[1]])
    assert batch.images.shape == (2, 6, 3, 128, 352)
    assert batch.geometry.bev_T_cam.shape == (2, 6, 4, 4) and batch.geometry.pix_T_cam.dtype == torch.float64
    assert batch.depth_target.shape == (2, 6, 8, 22)
    assert len(batch.gt_boxes) == 2 and batch.ego_T_bev.shape == (2, 4, 4) and batch.global_T_ego.shape == (2, 4, 4)
    assert batch.sample_tokens == [records[0].token] * 2
    mixed = collate([ds[0], DetectionDataset(records, dataroot=real_a, cfg=cfg, train=False)[0]])
    assert mixed.depth_target is None
    with pytest.raises(ValueError):
        collate([])


def test_normalize_images_is_the_numpy_formula_bit_for_bit():
    rng = np.random.default_rng(3)
    images = rng.integers(0, 256, (5, 17, 23, 3), dtype=np.uint8)
    images[0, 0, 0] = (0, 255, 128)  # the ends of the range
    mean, std = (123.675, 116.28, 103.53), (58.395, 57.12, 57.375)
    expect = (images.astype(np.float32) - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    got = normalize_images(images, mean, std)
    assert got.shape == (5, 3, 17, 23) and got.dtype == torch.float32 and got.is_contiguous()
    np.testing.assert_array_equal(got.numpy(), expect.transpose(0, 3, 1, 2))
    with pytest.raises(AssertionError):  # the test can tell: another std is another image
        np.testing.assert_array_equal(normalize_images(images, mean, (1.0, 1.0, 1.0)).numpy(),
                                      expect.transpose(0, 3, 1, 2))


class _Pairs(torch.utils.data.Dataset):
    def __init__(self, ds):
        self.ds = ds

    def __len__(self):
        return 2

    def __getitem__(self, i):
        return self.ds[i]


def test_collate_in_a_worker_is_the_same_batch_in_shared_memory(real_a, records):
    """A DataLoader worker stacks the images and depth maps straight into shared memory (no second copy when
    the batch is sent); the values are those of an in-process collate."""
    cfg = get_preset("tiny-polar")
    ds = DetectionDataset(records + records, dataroot=real_a, cfg=cfg, train=True, with_depth=True)
    here = collate([ds[0], ds[1]])
    loader = torch.utils.data.DataLoader(_Pairs(ds), batch_size=2, num_workers=1, collate_fn=collate)
    (there,) = list(loader)
    assert there.images.is_shared() and there.depth_target.is_shared() and not here.images.is_shared()
    assert torch.equal(there.images, here.images) and torch.equal(there.depth_target, here.depth_target)
    assert there.images.shape == (2, 6, 3, 128, 352) and there.images.is_contiguous()


def test_bad_records(real_a, records):
    cfg = get_preset("tiny-polar")
    rec = records[0]
    missing = dataclasses.replace(rec, cameras=rec.cameras[:5])
    with pytest.raises(UserError, match="cameras CAM_FRONT, .*, CAM_BACK_LEFT; the detector needs all of CAM_FRONT, "
                                        ".*, CAM_BACK_RIGHT in that order"):
        DetectionDataset([rec, missing], dataroot=real_a, cfg=cfg, train=False)  # the first record's rig
    swapped = dataclasses.replace(rec, cameras=rec.cameras[1:] + rec.cameras[:1])
    with pytest.raises(UserError, match="in that order"):
        DetectionDataset([rec, swapped], dataroot=real_a, cfg=cfg, train=False)
    assert DetectionDataset([missing], dataroot=real_a, cfg=cfg, train=False).camera_channels == tuple(
        c.channel for c in rec.cameras[:5])  # records alone: a five-camera rig
    with pytest.raises(UserError, match="no camera; the detector needs images"):
        DetectionDataset([dataclasses.replace(rec, cameras=[])], dataroot=real_a, cfg=cfg, train=False)
    wrong = dataclasses.replace(rec, cameras=[dataclasses.replace(rec.cameras[0], width=800)] + rec.cameras[1:])
    with pytest.raises(UserError, match="image is 1600x900, the tables say 800x900"):
        DetectionDataset([wrong], dataroot=real_a, cfg=cfg, train=False)[0]
    gone = dataclasses.replace(rec, cameras=[dataclasses.replace(rec.cameras[0], image_path="samples/none.jpg")]
                               + rec.cameras[1:])
    with pytest.raises(UserError, match="image file not found"):
        DetectionDataset([gone], dataroot=real_a, cfg=cfg, train=False)[0]

"""The decoded-image / depth-map cache: identical items with and without it, files read once, the byte bound."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import polarbevdet.data.loading.dataset as dataset_module
from polarbevdet.data.loading.dataset import DetectionDataset
from polarbevdet.data.loading.decoded_cache import DecodedCache
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.engine.resources import resolve_workers_threads
from polarbevdet.errors import UserError
from polarbevdet.model.config import apply_overrides
from polarbevdet.model.presets import get_preset


@pytest.fixture(scope="module")
def records(real_a):
    return load_samples(real_a, "v1.0-mini")


def _assert_items_equal(a, b):
    for name in ("images", "pix_T_cam", "post_T_img", "bev_T_cam", "gt_boxes", "gt_labels", "depth_target",
                 "ego_T_bev", "global_T_bev"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:  # the same values, NaN (unknown velocity) included
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert np.array_equal(x.numpy(), y.numpy(), equal_nan=x.is_floating_point()), name


def _counting(monkeypatch):
    reads = {"image": 0, "lidar": 0}
    real_image, real_lidar = dataset_module.read_image_rgb, dataset_module.read_lidar_points

    def image(path):
        reads["image"] += 1
        return real_image(path)

    def lidar(path):
        reads["lidar"] += 1
        return real_lidar(path)

    monkeypatch.setattr(dataset_module, "read_image_rgb", image)
    monkeypatch.setattr(dataset_module, "read_lidar_points", lidar)
    return reads


@pytest.mark.parametrize("bda", [False, True])
def test_cached_training_items_equal_uncached_ones_and_files_are_read_once(real_a, records, monkeypatch, bda):
    # no random image augmentation: every epoch warps the same way; BDA still changes the geometry every epoch
    cfg = apply_overrides(get_preset("tiny-polar"), ["augment.image_aug=false", f"augment.bda={str(bda).lower()}"])
    plain = DetectionDataset(records, dataroot=real_a, cfg=cfg, train=True, seed=3)
    cached = DetectionDataset(records, dataroot=real_a, cfg=cfg, train=True, seed=3, cache_mib=64)
    reads = _counting(monkeypatch)
    for epoch in range(3):
        cached.set_epoch(epoch)
        plain.set_epoch(epoch)
        _assert_items_equal(cached[0], plain[0])
    # the uncached dataset read 6 images + 1 sweep per epoch, the cached one only in its first epoch
    assert reads == {"image": 6 * 3 + 6, "lidar": 3 + 1}
    assert cached.cache.hits == 2 * (6 + 6) and cached.cache.misses == 6 + 6
    if bda:  # the geometry did change between epochs, the images did not
        cached.set_epoch(0)
        a = cached[0]
        cached.set_epoch(1)
        b = cached[0]
        assert not torch.equal(a.bev_T_cam, b.bev_T_cam) and torch.equal(a.images, b.images)


def test_random_image_augmentation_with_a_cache_gives_the_uncached_items(real_a, records):
    cfg = apply_overrides(get_preset("tiny-polar"), ["augment.image_aug=true"])
    plain = DetectionDataset(records, dataroot=real_a, cfg=cfg, train=True, seed=5)
    cached = DetectionDataset(records, dataroot=real_a, cfg=cfg, train=True, seed=5, cache_mib=64)
    for epoch in range(2):
        plain.set_epoch(epoch)
        cached.set_epoch(epoch)
        _assert_items_equal(cached[0], plain[0])
    assert cached.cache.hits == 0  # every epoch draws another warp: nothing repeats


def test_test_mode_cache_and_a_wrong_image_size_is_still_an_error(real_a, records, monkeypatch):
    cfg = get_preset("tiny-polar")
    cached = DetectionDataset(records, dataroot=real_a, cfg=cfg, train=False, cache_mib=64)
    _assert_items_equal(cached[0], DetectionDataset(records, dataroot=real_a, cfg=cfg, train=False)[0])
    assert cached[0] is not None and cached.cache.hits == 6
    real_image = dataset_module.read_image_rgb
    monkeypatch.setattr(dataset_module, "read_image_rgb", lambda path: real_image(path)[:450])
    fresh = DetectionDataset(records, dataroot=real_a, cfg=cfg, train=False, cache_mib=64)
    with pytest.raises(UserError, match=r"image is 1600x450, the tables say 1600x900"):
        fresh[0]


def test_the_cache_keeps_the_newest_entries_within_its_byte_bound():
    cache = DecodedCache(max_bytes=3 * 800)
    made = []

    def make(i):
        made.append(i)
        return np.full(100, i, dtype=np.float64)  # 800 bytes

    for i in (0, 1, 2, 0, 3):  # 0 is used again before 3 arrives, so 1 is the oldest and goes
        assert (cache.get_or_make(i, lambda: make(i)) == i).all()
    assert made == [0, 1, 2, 3] and cache.bytes == 2400 and len(cache) == 3
    cache.get_or_make(1, lambda: make(1))
    assert made[-1] == 1 and cache.bytes <= cache.max_bytes
    big = cache.get_or_make("big", lambda: np.zeros(1000))  # larger than the whole cache: returned, not kept
    assert big.shape == (1000,) and "big" not in cache._items
    stored = cache.get_or_make(3, lambda: make(3))
    with pytest.raises(ValueError):  # stored arrays are read-only: a caller cannot corrupt the next epoch
        stored[0] = 7.0
    with pytest.raises(ValueError):
        DecodedCache(max_bytes=0)


def test_light_data_gives_the_compute_every_cpu():
    assert resolve_workers_threads(workers=-1, threads=-1, device_type="cpu", cpus=2) == (1, 1)
    assert resolve_workers_threads(workers=-1, threads=-1, device_type="cpu", cpus=2, light_data=True) == (1, 2)
    assert resolve_workers_threads(workers=-1, threads=-1, device_type="cpu", cpus=12, light_data=True) == (1, 12)
    assert resolve_workers_threads(workers=0, threads=3, device_type="cpu", cpus=2, light_data=True) == (0, 3)
    # CUDA keeps its policy
    assert resolve_workers_threads(workers=-1, threads=-1, device_type="cuda", cpus=16, light_data=True) == (8, 4)

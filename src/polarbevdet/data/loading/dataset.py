"""Detection dataset: `SampleRecord`s -> augmented images, exact camera geometry, BEV-frame GT, LiDAR depth.

`DetectionDataset(samples, dataroot=..., cfg=..., train=...)[key]` is a `DetectionItem`; `collate(items)` stacks
items into a `polarbevdet.data.loading.batch.Batch`. Per sample (docs/conventions.md for the frames):
1. keyego_T_cam of every camera (its own ego pose at its own timestamp, then the key frame's ego);
2. origin shift c = mean xy of the N camera positions (`data.align_camera_center`, facts §9.1) and a
   BDA draw (train only) -> bev_T_ego = BDA · T(-c), bev_T_cam = bev_T_ego · keyego_T_cam,
   ego_T_bev = bev_T_ego⁻¹ (BDA scales and mirrors, so this is a general inverse);
3. per camera an image augmentation draw (train) or the test-time resize + bottom crop -> post_T_img and
   the warped image (`polarbevdet.data.loading.augment`), normalised with `data.mean` / `data.std` (RGB, 0-255);
4. GT boxes (M, 9) = x, y, z, l, w, h, yaw, vx, vy: key ego -> BEV via `transform_boxes`; boxes without
   LiDAR/radar points are dropped (`data.filter_empty_gt`, as the authors' infos), then those whose BEV
   centre lies outside `data.gt_xy_range` (the authors' ObjectRangeFilter, after BDA). Unknown (NaN)
   velocities stay NaN: the head treats non-finite regression targets as unknown (`data.nan_velocity=
   "ignore"`); with "zero" a box whose vx is NaN gets velocity (0, 0), as the authors' data pipeline;
5. LiDAR depth targets (train, or `with_depth=True`): min depth per stride-16 cell of each augmented
   image (`polarbevdet.data.loading.depth_target`), restricted to the depth bins' range.

Keys and randomness: a key is a `SampleKey(index, epoch, sequence_start)` (what the samplers of
`polarbevdet.data.loading.samplers` yield) or a plain index (epoch = `self.epoch`, set by `set_epoch`). Item i of
epoch e draws from `numpy.random.default_rng((seed, e, i))`, so a run is reproducible regardless of worker
count or order, and the epoch travels with the key: persistent DataLoader workers, which hold their own
copy of the dataset, still see each epoch's augmentation. `sequence_start` marks the first frame of a
temporal sequence (the memory of a temporal model is reset there).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import torch

from polarbevdet.data.loading.augment import (
    BDAParams,
    bev_T_ego_matrix,
    camera_center,
    image_aug_matrix,
    sample_bda,
    sample_image_aug,
    transform_boxes,
    warp_image,
)
from polarbevdet.data.loading.batch import Batch, CameraGeometry
from polarbevdet.data.loading.decoded_cache import DecodedCache
from polarbevdet.data.loading.depth_target import depth_map, lidar_to_camera
from polarbevdet.data.infofiles.records import SampleRecord
from polarbevdet.data.loading.sensor_io import read_image_rgb, read_lidar_points
from polarbevdet.errors import UserError


class SampleKey(NamedTuple):
    """What a sampler hands the dataset: which sample, in which epoch (augmentation), starting a sequence?"""

    index: int
    epoch: int = 0
    sequence_start: bool = True


@dataclass
class DetectionItem:
    images: torch.Tensor  # N, 3, H, W float32, normalised
    pix_T_cam: torch.Tensor  # N, 3, 3 float64
    post_T_img: torch.Tensor  # N, 3, 3 float64
    bev_T_cam: torch.Tensor  # N, 4, 4 float64
    gt_boxes: torch.Tensor  # M, 9 float32 in the BEV frame
    gt_labels: torch.Tensor  # M int64
    depth_target: torch.Tensor | None  # N, Hf, Wf float32 metres (0 = no point)
    ego_T_bev: torch.Tensor  # 4, 4 float64
    global_T_ego: torch.Tensor  # 4, 4 float64
    global_T_bev: torch.Tensor  # 4, 4 float64 = global_T_ego @ ego_T_bev (not rigid under BDA)
    timestamp: int  # µs, the key frame's (LIDAR_TOP) timestamp
    sequence_start: bool  # first frame of a temporal sequence
    sample_token: str
    scene_token: str
    camera_channels: tuple[str, ...] = ()  # N  the rig


def depth_target_range(cfg) -> tuple[float, float]:
    """Metric range covered by the depth bins under `depth.target_rounding` (points outside are dropped)."""
    d = cfg.depth
    n = d.num_bins
    if d.target_rounding == "nearest":
        return (d.start - 0.5 * d.step, d.start + (n - 0.5) * d.step)
    return (d.start, d.start + n * d.step)


def gt_boxes_ego(rec: SampleRecord) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(boxes (M, 9) in the key ego frame, labels (M,), num_points (M,)) of a sample's GT."""
    gt = rec.gt
    boxes = np.concatenate([gt.center_ego, gt.size_lwh, gt.yaw_ego[:, None], gt.velocity_ego], axis=1)
    return boxes.reshape(-1, 9), gt.labels.astype(np.int64), gt.num_points


@dataclass(frozen=True)
class BEVFrame:
    """A sample's BEV frame under one BEV augmentation, and its training GT in that frame (steps 1, 2 and 4 of the
    module docstring; no file is read)."""

    bev_T_ego: np.ndarray  # 4, 4
    bev_T_cam: np.ndarray  # N, 4, 4
    ego_T_bev: np.ndarray  # 4, 4 (a general inverse: BDA scales and mirrors)
    global_T_bev: np.ndarray  # 4, 4 float64 = global_T_ego @ ego_T_bev
    boxes: np.ndarray  # M, 9 float64 in the BEV frame (x, y, z, l, w, h, yaw, vx, vy)
    labels: np.ndarray  # M int64
    kept: np.ndarray  # M int64 positions of the boxes in `rec.gt` (instance tokens, attributes, ...)


def bev_frame(rec: SampleRecord, cfg, bda: BDAParams) -> BEVFrame:
    """`rec` in the BEV frame of `cfg` (a `ModelConfig`) under augmentation `bda`: what `DetectionDataset` gives
    the model, and the one place its BEV frame and GT filters are defined (the temporal tests and
    scripts/velocity_probe.py use it too)."""
    keyego_T_cams = np.stack([c.keyego_T_cam(rec.global_T_ego) for c in rec.cameras])  # N, 4, 4
    origin = camera_center(keyego_T_cams) if cfg.data.align_camera_center else np.zeros(3)
    bev_T_ego = bev_T_ego_matrix(bda, origin)  # 4, 4
    boxes, labels, num_points = gt_boxes_ego(rec)
    if cfg.data.nan_velocity == "zero":  # the authors (mmdet3d infos): NaN vx -> velocity (0, 0)
        boxes[np.isnan(boxes[:, 7]), 7:9] = 0.0
    kept = np.flatnonzero(num_points > 0) if cfg.data.filter_empty_gt else np.arange(len(boxes))
    boxes = transform_boxes(boxes[kept], bev_T_ego)
    x0, y0, x1, y1 = cfg.data.gt_xy_range
    inside = (boxes[:, 0] >= x0) & (boxes[:, 0] <= x1) & (boxes[:, 1] >= y0) & (boxes[:, 1] <= y1)
    ego_T_bev = np.linalg.inv(bev_T_ego)
    return BEVFrame(bev_T_ego=bev_T_ego, bev_T_cam=bev_T_ego @ keyego_T_cams, ego_T_bev=ego_T_bev,
                    global_T_bev=np.asarray(rec.global_T_ego, dtype=np.float64) @ ego_T_bev, boxes=boxes[inside],
                    labels=labels[kept][inside], kept=kept[inside].astype(np.int64))


class DetectionDataset(torch.utils.data.Dataset):
    def __init__(
        self,
        samples: Sequence[SampleRecord],
        *,
        dataroot: str | os.PathLike,
        cfg,
        train: bool,
        seed: int = 0,
        with_depth: bool | None = None,
        cache_mib: float = 0.0,
    ) -> None:
        """`cfg` is a `ModelConfig`; `with_depth` defaults to `train` (LiDAR is only read for depth targets);
        `cache_mib` > 0 keeps up to that many MiB of warped images and depth maps whose augmentation repeats
        (`polarbevdet.data.loading.decoded_cache`: identical values, less data-worker CPU)."""
        # an InfoSet stays lazy (records are built per item from its memory-mapped columns); other sequences are
        # kept as given
        self.samples = samples if hasattr(samples, "arrays") and hasattr(samples, "__getitem__") else list(samples)
        self.cache = DecodedCache(max_bytes=int(cache_mib * 2**20)) if cache_mib > 0 else None
        self.dataroot = Path(dataroot)
        self.cfg = cfg
        self.train = bool(train)
        self.seed = int(seed)
        self.with_depth = self.train if with_depth is None else bool(with_depth)
        self.epoch = 0
        self.camera_channels = dataset_rig(self.samples)  # N  every sample has these cameras, in this order

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.samples)

    def _rng(self, index: int, epoch: int) -> np.random.Generator | None:
        return np.random.default_rng((self.seed, epoch, index)) if self.train else None

    def __getitem__(self, key: int | SampleKey) -> DetectionItem:
        if isinstance(key, tuple):
            key = SampleKey(*key)
        else:
            key = SampleKey(index=int(key), epoch=self.epoch, sequence_start=True)
        index = key.index
        cfg = self.cfg
        rec = self.samples[index]
        rng = self._rng(index, key.epoch)
        out_size = tuple(cfg.data.image_size)
        frame = bev_frame(rec, cfg, sample_bda(rng, cfg=cfg.augment, train=self.train))

        warped_all, posts, augs = [], [], []
        for cam in rec.cameras:
            path = self.dataroot / cam.image_path
            img = None
            if self.cache is not None and cam.width and cam.height:
                src_size = (cam.height, cam.width)  # checked against the file when it is decoded
            else:
                img = self._read_image(path, cam)
                src_size = img.shape[:2]
            aug = sample_image_aug(rng, src_size=src_size, out_size=out_size, cfg=cfg.augment, train=self.train)
            posts.append(image_aug_matrix(aug))
            augs.append(aug)
            if img is not None:
                warped_u8 = warp_image(img, aug)
            else:
                warped_u8 = self.cache.get_or_make(
                    ("image", cam.image_path, aug), lambda: warp_image(self._read_image(path, cam), aug))
            warped_all.append(warped_u8)  # H, W, 3 uint8
        post_T_img = np.stack(posts)  # N, 3, 3
        pix_T_cam = np.stack([c.intrinsics for c in rec.cameras])  # N, 3, 3

        depth = None
        if self.with_depth:
            depth = torch.from_numpy(np.stack(self._depth_maps(rec, posts, augs)))  # N, Hf, Wf

        global_T_ego = np.array(rec.global_T_ego, dtype=np.float64)  # copy: read-only views
        return DetectionItem(
            images=normalize_images(np.stack(warped_all), cfg.data.mean, cfg.data.std),  # N, 3, H, W
            pix_T_cam=torch.from_numpy(pix_T_cam),
            post_T_img=torch.from_numpy(post_T_img),
            bev_T_cam=torch.from_numpy(frame.bev_T_cam),
            gt_boxes=torch.from_numpy(frame.boxes.astype(np.float32)),
            gt_labels=torch.from_numpy(frame.labels),
            depth_target=depth,
            ego_T_bev=torch.from_numpy(frame.ego_T_bev),
            global_T_ego=torch.from_numpy(global_T_ego),
            global_T_bev=torch.from_numpy(frame.global_T_bev),
            timestamp=int(rec.timestamp),
            sequence_start=bool(key.sequence_start),
            sample_token=rec.token,
            scene_token=rec.scene_token,
            camera_channels=self.camera_channels,
        )

    def _read_image(self, path: Path, cam) -> np.ndarray:
        img = read_image_rgb(path)  # H, W, 3 uint8
        h, w = img.shape[:2]
        if cam.width and cam.height and (w, h) != (cam.width, cam.height):
            raise UserError(f"{path}: image is {w}x{h}, the tables say {cam.width}x{cam.height}")
        return img

    def _depth_maps(self, rec: SampleRecord, posts: list[np.ndarray], augs: list) -> list[np.ndarray]:
        """The LiDAR depth target of each camera (Hf, Wf), the sweep read once and only when one is missing."""
        cfg = self.cfg
        out_size = tuple(cfg.data.image_size)
        points = None

        def make(cam, post):
            nonlocal points
            if points is None:
                points = read_lidar_points(self.dataroot / rec.lidar.path)
            return depth_map(lidar_to_camera(points, rec.lidar, cam), cam.intrinsics, post, image_size=out_size,
                             stride=cfg.data.depth_stride, depth_range=depth_target_range(cfg))

        if self.cache is None:
            return [make(cam, post) for cam, post in zip(rec.cameras, posts)]
        return [self.cache.get_or_make(("depth", rec.lidar.path, cam.channel, aug), lambda: make(cam, post))
                for cam, post, aug in zip(rec.cameras, posts, augs)]


def _cameras_error(rec: SampleRecord, rig: Sequence[str]) -> UserError:
    got = tuple(c.channel for c in rec.cameras)
    return UserError(f"sample {rec.token}: cameras {', '.join(got) or 'none'}; the detector needs all of "
                     f"{', '.join(rig)} in that order (the dataset's rig)")


def dataset_rig(samples: Sequence[SampleRecord]) -> tuple[str, ...]:
    """The cameras every sample must have, in slot order: an info file's rig (`InfoSet.camera_channels`, checked
    column-wise on `cam_present`), else the cameras of the first record (every record must have the same). A
    sample that lacks one, or a rig without cameras, is a one-line `UserError`."""
    rig = getattr(samples, "camera_channels", None)
    present = getattr(samples, "arrays", {}).get("cam_present")
    if rig is not None and present is not None:  # an info file: its slots are the rig by construction
        rig = tuple(rig)
        missing = np.flatnonzero(~np.asarray(present).all(axis=1))
        if len(missing):
            raise _cameras_error(samples[int(missing[0])], rig)
    else:
        rig = tuple(c.channel for c in samples[0].cameras) if len(samples) else ()
        for rec in samples:
            if tuple(c.channel for c in rec.cameras) != rig:
                raise _cameras_error(rec, rig)
    if len(samples) and not rig:
        raise UserError(f"sample {samples[0].token}: no camera; the detector needs images (prepare-data without "
                        "--tables-only, on a dataroot with cameras)")
    return rig


def normalize_images(images_u8: np.ndarray, mean: Sequence[float], std: Sequence[float]) -> torch.Tensor:
    """(N, H, W, 3) uint8 RGB -> (N, 3, H, W) float32 (x − mean) / std, contiguous.

    One float32 subtraction and one float32 division per value, as `(x.astype(float32) − mean) / std` in
    numpy (both correctly rounded, so the values are the same bit for bit), done in place in torch: a data
    worker spends a few ms per sample here instead of ~20 (numpy's temporaries and a transposing copy)."""
    c = images_u8.shape[-1]
    out = torch.from_numpy(images_u8).permute(0, 3, 1, 2).contiguous().float()  # N, 3, H, W (bytes transposed)
    out.sub_(torch.tensor(mean, dtype=torch.float32).view(1, c, 1, 1))
    return out.div_(torch.tensor(std, dtype=torch.float32).view(1, c, 1, 1))


def _stack(tensors: Sequence[torch.Tensor]) -> torch.Tensor:
    """torch.stack; inside a DataLoader worker straight into shared memory (what torch's default_collate does),
    so the batch is not copied a second time when it is sent to the main process."""
    if torch.utils.data.get_worker_info() is None:
        return torch.stack(tensors)
    first = tensors[0]
    storage = first._typed_storage()._new_shared(len(tensors) * first.numel(), device=first.device)
    out = first.new(storage).resize_(len(tensors), *first.shape)
    return torch.stack(tensors, out=out)


def collate(items: Sequence[DetectionItem]) -> Batch:
    """Stack items into a `Batch` (GT stays a per-sample list; depth targets only if every item has them)."""
    if not items:
        raise ValueError("collate needs at least one item")
    depth = None
    if all(it.depth_target is not None for it in items):
        depth = _stack([it.depth_target for it in items])  # B, N, Hf, Wf
    return Batch(
        images=_stack([it.images for it in items]),  # B, N, 3, H, W
        geometry=CameraGeometry(
            pix_T_cam=torch.stack([it.pix_T_cam for it in items]),  # B, N, 3, 3
            post_T_img=torch.stack([it.post_T_img for it in items]),  # B, N, 3, 3
            bev_T_cam=torch.stack([it.bev_T_cam for it in items]),  # B, N, 4, 4
        ),
        gt_boxes=[it.gt_boxes for it in items],
        gt_labels=[it.gt_labels for it in items],
        depth_target=depth,
        ego_T_bev=torch.stack([it.ego_T_bev for it in items]),  # B, 4, 4
        global_T_ego=torch.stack([it.global_T_ego for it in items]),  # B, 4, 4
        global_T_bev=torch.stack([it.global_T_bev for it in items]),  # B, 4, 4
        timestamps=torch.tensor([it.timestamp for it in items], dtype=torch.int64),  # B
        sequence_start=torch.tensor([it.sequence_start for it in items], dtype=torch.bool),  # B
        sample_tokens=[it.sample_token for it in items],
        scene_tokens=[it.scene_token for it in items],
        camera_channels=items[0].camera_channels,
    )

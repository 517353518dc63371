"""The tensors a model step consumes: camera geometry, images, targets, and the metadata to go back.

Produced by the dataset/collate code, consumed by the model. Everything is explicit: no positional
bundles, no hidden caches. Shapes use B batch, N cameras, H × W image or feature size, M boxes.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import torch


@dataclass
class CameraGeometry:
    """Everything the view transformer needs to place frustum points in the BEV frame."""

    pix_T_cam: torch.Tensor  # B, N, 3, 3  intrinsics of the original (un-augmented) image
    post_T_img: torch.Tensor  # B, N, 3, 3  image augmentation (resize/crop/flip/rotate) as a pixel affine
    bev_T_cam: torch.Tensor  # B, N, 4, 4  camera -> BEV frame (key ego, origin shift and BDA included)

    @property
    def batch_size(self) -> int:
        return int(self.pix_T_cam.shape[0])

    @property
    def num_cameras(self) -> int:
        return int(self.pix_T_cam.shape[1])

    def to(self, device: torch.device | str) -> "CameraGeometry":
        return CameraGeometry(*(getattr(self, f.name).to(device) for f in fields(self)))


@dataclass
class Batch:
    images: torch.Tensor  # B, N, 3, H, W  normalised RGB of the augmented images
    geometry: CameraGeometry
    gt_boxes: list[torch.Tensor] = field(default_factory=list)  # B × (M, 9): x, y, z, l, w, h, yaw, vx, vy in BEV
    gt_labels: list[torch.Tensor] = field(default_factory=list)  # B × (M,) int64 class indices
    depth_target: torch.Tensor | None = None  # B, N, Hf, Wf  LiDAR depth (m) per feature cell, 0 = none
    ego_T_bev: torch.Tensor | None = None  # B, 4, 4  BEV frame -> key ego (undoes origin shift and BDA)
    global_T_ego: torch.Tensor | None = None  # B, 4, 4  key frame ego pose (float64)
    global_T_bev: torch.Tensor | None = None  # B, 4, 4  BEV frame -> global (float64; BDA makes it non-rigid)
    timestamps: torch.Tensor | None = None  # B int64  key frame timestamps (µs)
    sequence_start: torch.Tensor | None = None  # B bool  first frame of a temporal sequence (memory reset)
    sample_tokens: list[str] = field(default_factory=list)  # B
    scene_tokens: list[str] = field(default_factory=list)  # B
    camera_channels: tuple[str, ...] = ()  # N  the rig: the channel of each camera slot (() = not known)

    def to(self, device: torch.device | str) -> "Batch":
        move = lambda t: None if t is None else t.to(device)  # noqa: E731
        return replace(
            self,
            images=self.images.to(device),
            geometry=self.geometry.to(device),
            gt_boxes=[b.to(device) for b in self.gt_boxes],
            gt_labels=[l.to(device) for l in self.gt_labels],
            depth_target=move(self.depth_target),
            ego_T_bev=move(self.ego_T_bev),
            global_T_ego=move(self.global_T_ego),
            global_T_bev=move(self.global_T_bev),
            timestamps=move(self.timestamps),
            sequence_start=move(self.sequence_start),
        )

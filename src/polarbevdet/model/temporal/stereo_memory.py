"""`StereoMemory`: what the temporal-stereo depth branch keeps of the previous frame, explicit and detached.

Carried inside `TemporalMemory.stereo` (None for models without the stereo branch), so the detector's
`forward(batch, memory=...) -> DetectorOutput.memory` contract, `select`, `to`, `detached` and the tensors-only
`state_dict()` / `from_state_dict()` (checkpoint + bitwise resume) cover it without any new plumbing.

Per batch slot b and camera n of the frame it was taken from (docs/stereo.md):
    features[b, n]     (C, H/s, W/s)  the L2-normalised stereo features (s = 4), detached
    pix_T_cam[b, n]    (3, 3) float64 intrinsics of that frame's camera
    post_T_img[b, n]   (3, 3) float64 that frame's image augmentation
    bev_T_cam[b, n]    (4, 4) float64 camera -> that frame's BEV frame (origin shift + BDA: not rigid)
    global_T_bev[b]    (4, 4) float64 that frame's BEV frame -> global (BDA included)

`global_T_bev @ bev_T_cam` is the (rigid) camera pose of that frame: BDA cancels, every image augmentation stays
in `post_T_img`. Whether the stored frame precedes the current one is decided by `Batch.sequence_start` of the
current step (a slot that starts a sequence ignores it), so the memory has no validity flag of its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from polarbevdet.data.loading.batch import CameraGeometry

STEREO_KEYS = ("features", "pix_T_cam", "post_T_img", "bev_T_cam", "global_T_bev")


@dataclass(frozen=True)
class StereoMemory:
    features: torch.Tensor  # B, N, C, H/s, W/s
    pix_T_cam: torch.Tensor  # B, N, 3, 3 float64
    post_T_img: torch.Tensor  # B, N, 3, 3 float64
    bev_T_cam: torch.Tensor  # B, N, 4, 4 float64
    global_T_bev: torch.Tensor  # B, 4, 4 float64

    def __post_init__(self) -> None:
        if self.features.dim() != 5:
            raise ValueError(f"StereoMemory.features: expected (B, N, C, H, W), got {tuple(self.features.shape)}")
        b, n = self.features.shape[:2]
        checks = ((self.pix_T_cam, (b, n, 3, 3)), (self.post_T_img, (b, n, 3, 3)), (self.bev_T_cam, (b, n, 4, 4)),
                  (self.global_T_bev, (b, 4, 4)))
        for name, (tensor, shape) in zip(STEREO_KEYS[1:], checks):
            if tuple(tensor.shape) != shape or tensor.dtype != torch.float64:
                raise ValueError(f"StereoMemory.{name}: expected {shape} float64, "
                                 f"got {tuple(tensor.shape)} {tensor.dtype}")

    @staticmethod
    def of_frame(features: torch.Tensor, geometry: CameraGeometry, global_T_bev: torch.Tensor) -> "StereoMemory":
        """The memory of the current frame: features (B, N, C, H/s, W/s) detached, its geometry in float64."""
        dev = features.device
        f64 = lambda t: t.detach().to(device=dev, dtype=torch.float64)  # noqa: E731
        return StereoMemory(features=features.detach(), pix_T_cam=f64(geometry.pix_T_cam),
                            post_T_img=f64(geometry.post_T_img), bev_T_cam=f64(geometry.bev_T_cam),
                            global_T_bev=f64(global_T_bev))

    @property
    def batch_size(self) -> int:
        return int(self.features.shape[0])

    @property
    def geometry(self) -> CameraGeometry:
        return CameraGeometry(pix_T_cam=self.pix_T_cam, post_T_img=self.post_T_img, bev_T_cam=self.bev_T_cam)

    def select(self, slots: torch.Tensor | slice | list[int]) -> "StereoMemory":
        return StereoMemory(**{k: getattr(self, k)[slots] for k in STEREO_KEYS})

    def to(self, device: torch.device | str) -> "StereoMemory":
        return StereoMemory(**{k: getattr(self, k).to(device) for k in STEREO_KEYS})

    def detached(self) -> "StereoMemory":
        return StereoMemory(**{k: getattr(self, k).detach() for k in STEREO_KEYS})

    def where(self, take_other: torch.Tensor, other: "StereoMemory") -> "StereoMemory":
        """Slot-wise choice: `other`'s entries where `take_other` (B,) is true, this memory's elsewhere."""
        m = take_other.to(device=self.features.device, dtype=torch.bool)  # B
        pick = lambda a, b: torch.where(m.view(-1, *([1] * (a.dim() - 1))), b.to(a.device, a.dtype), a)  # noqa: E731
        return StereoMemory(**{k: pick(getattr(self, k), getattr(other, k)) for k in STEREO_KEYS})

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in STEREO_KEYS}

    @staticmethod
    def from_state_dict(state: dict[str, torch.Tensor]) -> "StereoMemory":
        missing = [k for k in STEREO_KEYS if k not in state]
        extra = sorted(set(state) - set(STEREO_KEYS))
        if missing or extra:
            raise ValueError(f"stereo memory state: missing {missing or 'nothing'}, unexpected {extra or 'nothing'}")
        return StereoMemory(**{k: state[k] for k in STEREO_KEYS})

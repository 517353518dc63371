"""What the model does to its inputs before the first layer: the authors' two input conventions, as switches.

Both are off by default (the data layer's exact inputs are used as they are); `official_switches` turns them on,
so that the authors' released weights see what they were trained on (docs/model.md, "Where we differ").

- `channel_order="bgr"` (`image_encoder.channel_order`). The authors' `mmlabNormalize` runs mmcv's
  `imnormalize(img, mean, std, to_rgb=True)` on the array of a PIL image, which is already RGB; `to_rgb` swaps
  channels 0 and 2 before the mean and std of the RGB order are applied (the BEVDet quirk, their issue
  HuangJunJie2017/BEVDet#274). Their networks therefore see
      x'_c = (p_{2−c} − mean_c) / std_c,   c = 0, 1, 2   (p_0 = R, p_1 = G, p_2 = B),
  i.e. (B − 123.675)/58.395, (G − 116.28)/57.12, (R − 103.53)/57.375. Our batch holds x_c = (p_c − mean_c)/std_c;
  `to_channel_order` recovers p = x·std + mean and applies the authors' formula (an affine map per channel).
- `image_aug_matrix="official"` (`data.image_aug_matrix`). Our `post_T_img` is exact in the pixel-centre
  convention of the intrinsics (integer = pixel centre: a resize by s is u ↦ s(u + ½) − ½, a flip u ↦ W − 1 − u).
  BEVDet builds post_rot / post_tran for pixel corners (u ↦ s·u − crop, flip u ↦ W − u, rotation about (W/2, H/2))
  and applies it to the intrinsics' centre-convention pixels. Their matrix is ours conjugated by the half-pixel
  shift,  M = T(½) · post_T_img · T(−½)  (exact for resize, crop, flip and rotation), which `official_post_matrix`
  computes; with it the model's frustum, depth-net camera parameters and stereo projection are the authors'.
  (At the test resize 704/1600 it moves every ray by ½ − s/2 = 0.28 augmented pixels.)

`ModelInputs` holds the switches and the data's mean/std; `BEVDetector` and the ONNX export (`deploy.graph`) call
`images(...)` and `geometry(...)` on what they are given.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from polarbevdet.data.loading.batch import CameraGeometry

ChannelOrder = Literal["rgb", "bgr"]
CHANNEL_ORDERS: tuple[str, ...] = ("rgb", "bgr")
AugMatrix = Literal["exact", "official"]
AUG_MATRICES: tuple[str, ...] = ("exact", "official")


def to_channel_order(images: torch.Tensor, mean: tuple[float, float, float],
                     std: tuple[float, float, float]) -> torch.Tensor:
    """images (..., 3, H, W) normalised RGB (x_c = (p_c − mean_c)/std_c) -> the authors' (p_{2−c} − mean_c)/std_c."""
    m = torch.tensor(mean, dtype=images.dtype, device=images.device).view(3, 1, 1)  # 3, 1, 1
    s = torch.tensor(std, dtype=images.dtype, device=images.device).view(3, 1, 1)
    pixels = images * s + m  # ..., 3, H, W  raw RGB (0-255)
    return (pixels.flip(-3) - m) / s  # ..., 3, H, W  channels B, G, R with the RGB order's mean/std


def official_post_matrix(post_T_img: torch.Tensor) -> torch.Tensor:
    """post_T_img (..., 3, 3) affine, pixel-centre convention -> the authors' corner-convention matrix
    T(½) · post_T_img · T(−½) (..., 3, 3), same dtype: u ↦ A(u − ½) + t + ½, i.e. the linear part A is kept and the
    translation becomes t + (I − A)·(½, ½)."""
    a = post_T_img[..., :2, :2]  # ..., 2, 2
    half = torch.full(post_T_img.shape[:-2] + (2, 1), 0.5, dtype=post_T_img.dtype, device=post_T_img.device)
    t = post_T_img[..., :2, 2:] + half - a @ half  # ..., 2, 1
    out = post_T_img.clone()
    out[..., :2, 2:] = t
    return out


@dataclass(frozen=True)
class ModelInputs:
    """The input switches of a detector (module docstring) and the normalisation of the batch's images."""

    channel_order: ChannelOrder = "rgb"
    image_aug_matrix: AugMatrix = "exact"
    mean: tuple[float, float, float] = (123.675, 116.28, 103.53)
    std: tuple[float, float, float] = (58.395, 57.12, 57.375)

    def __post_init__(self) -> None:
        if self.channel_order not in CHANNEL_ORDERS:
            raise ValueError(f"channel_order '{self.channel_order}': expected one of {', '.join(CHANNEL_ORDERS)}")
        if self.image_aug_matrix not in AUG_MATRICES:
            raise ValueError(f"image_aug_matrix '{self.image_aug_matrix}': expected one of {', '.join(AUG_MATRICES)}")

    def images(self, images: torch.Tensor) -> torch.Tensor:
        """(B, N, 3, H, W) as the batch holds them -> what the image encoder sees."""
        if self.channel_order == "rgb":
            return images
        return to_channel_order(images, self.mean, self.std)

    def geometry(self, geometry: CameraGeometry) -> CameraGeometry:
        """The batch's camera geometry -> the one every geometric stage of the model uses."""
        if self.image_aug_matrix == "exact":
            return geometry
        return CameraGeometry(pix_T_cam=geometry.pix_T_cam, post_T_img=official_post_matrix(geometry.post_T_img),
                              bev_T_cam=geometry.bev_T_cam)

"""Camera-aware LSS depth net (categorical depth + context features) and its LiDAR depth loss.

Layout as the authors' `DepthNetSOLOFusion` without the temporal-stereo branch, which is `model.stereo` (its term is
added to these logits by the detector; docs/stereo.md) (official_implementation_facts §2, "Depth net"):
- context: 1x1 conv in -> C (the BEV feature channels);
- depth: 1x1 conv in -> mid, multiplied channel-wise by sigmoid(Linear(BN1d(33 camera parameters)))
  (SE gating, BEVDepth-style), then `num_res_blocks` BasicBlocks at mid channels (`first_block_conv_shortcut`:
  the first block's shortcut is a 3x3 conv with bias, as the authors' `ResNetForBEVDet`, whose first block
  always gets one; otherwise the identity), then a 3x3 refinement + BN — the authors' modulated deformable
  conv DCNv2 (`dcn=True`, `polarbevdet.model.deform_conv.ModulatedDeformConv2d`, pure PyTorch) or a plain
  3x3 conv (`dcn=False`) — then a 1x1 conv -> D depth logits.
  Parameter names: `refine.0` is the conv (DCN: `refine.0.weight`, `refine.0.conv_offset.*`, the authors'
  `dcn.0.*`), `refine.1` its BatchNorm; `polarbevdet.model.official_keys` maps all of them.
- The 33 camera parameters (`camera_parameters`): intrinsics pix_T_cam (9), the image-augmentation linear
  part (post_rot, 9, as a 3x3 with [2,2] = 1) and translation (post_tran, 3, z = 0), and bev_T_cam's 3x3
  linear part (9, BDA included) and translation (3).

Depth loss (`depth_loss`): target = LiDAR min depth per feature cell (`Batch.depth_target`, metres, 0 = no
point), one-hot over the D bins by `DepthBins.bin_index` ("nearest": bin k = [d_k - step/2, d_k + step/2)
centred on its frustum depth d_k, the default; "floor": bin k = [d_k, d_k + step), the official
assignment, which biases the lifted depth by -step/2); binary cross-entropy
of the softmax probabilities against the one-hot, summed over bins and foreground cells, divided by the
number of foreground cells (at least 1), as BEVDet/BEVDepth; computed in float32 outside autocast. Cells
whose depth is outside the bins are background (no loss).
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn as nn
import torch.nn.functional as F

from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.model.deform_conv import ModulatedDeformConv2d
from polarbevdet.model.frustum import DepthBins
from polarbevdet.model.image_encoder import BasicBlock

NUM_CAMERA_PARAMETERS = 33


def camera_parameters(geometry: CameraGeometry) -> torch.Tensor:
    """(B, N, 33) camera-parameter vector of every view (see the module docstring for the order)."""
    k = geometry.pix_T_cam  # B, N, 3, 3
    post = geometry.post_T_img  # B, N, 3, 3
    post_rot = post.clone()
    post_rot[..., :2, 2] = 0.0
    post_rot[..., 2, :] = post.new_tensor([0.0, 0.0, 1.0])
    post_tran = torch.cat([post[..., :2, 2], torch.zeros_like(post[..., :1, 2])], dim=-1)  # B, N, 3
    bev = geometry.bev_T_cam  # B, N, 4, 4
    b, n = k.shape[:2]
    return torch.cat([k.reshape(b, n, 9), post_rot.reshape(b, n, 9), post_tran,
                      bev[..., :3, :3].reshape(b, n, 9), bev[..., :3, 3]], dim=-1)  # B, N, 33


class DepthNet(nn.Module):
    """forward(features (B, N, C_in, Hf, Wf), geometry) -> (depth_logits (B, N, D, Hf, Wf), context (B, N, C, Hf, Wf))."""

    def __init__(
        self,
        *,
        in_channels: int,
        mid_channels: int = 256,
        context_channels: int = 80,
        num_bins: int = 102,
        num_res_blocks: int = 3,
        camera_aware: bool = True,
        dcn: bool = False,
        first_block_conv_shortcut: bool = False,
    ) -> None:
        super().__init__()
        self.num_bins = num_bins
        self.context_channels = context_channels
        self.camera_aware = camera_aware
        self.context_conv = nn.Conv2d(in_channels, context_channels, 1)
        self.reduce_conv = nn.Conv2d(in_channels, mid_channels, 1)
        if camera_aware:
            self.camera_bn = nn.BatchNorm1d(NUM_CAMERA_PARAMETERS)
            self.camera_fc = nn.Linear(NUM_CAMERA_PARAMETERS, mid_channels)
        blocks = [BasicBlock(in_channels=mid_channels, channels=mid_channels) for _ in range(num_res_blocks)]
        if first_block_conv_shortcut and blocks:  # the authors' ResNetForBEVDet: Conv2d(mid, mid, 3, 1, 1), bias
            blocks[0].downsample = nn.Conv2d(mid_channels, mid_channels, 3, padding=1)
        self.res_blocks = nn.Sequential(*blocks)
        self.dcn = bool(dcn)
        refine: nn.Module = (ModulatedDeformConv2d(mid_channels, mid_channels, 3, padding=1, bias=False) if dcn
                             else nn.Conv2d(mid_channels, mid_channels, 3, padding=1, bias=False))
        self.refine = nn.Sequential(refine, nn.BatchNorm2d(mid_channels))
        self.depth_conv = nn.Conv2d(mid_channels, num_bins, 1)

    def forward(self, features: torch.Tensor, geometry: CameraGeometry) -> tuple[torch.Tensor, torch.Tensor]:
        b, n, c, h, w = features.shape
        x = features.reshape(b * n, c, h, w)  # BN, C_in, Hf, Wf
        context = self.context_conv(x)  # BN, C, Hf, Wf
        y = self.reduce_conv(x)  # BN, mid, Hf, Wf
        if self.camera_aware:
            params = camera_parameters(geometry).reshape(b * n, NUM_CAMERA_PARAMETERS).to(y.dtype)  # BN, 33
            gate = torch.sigmoid(self.camera_fc(self.camera_bn(params)))  # BN, mid
            y = y * gate[:, :, None, None]
        y = self.refine(self.res_blocks(y))  # BN, mid, Hf, Wf
        logits = self.depth_conv(y)  # BN, D, Hf, Wf
        return (logits.reshape(b, n, self.num_bins, h, w),  # B, N, D, Hf, Wf
                context.reshape(b, n, self.context_channels, h, w))  # B, N, C, Hf, Wf


def depth_loss(
    depth_probs: torch.Tensor,
    depth_target: torch.Tensor,
    *,
    bins: DepthBins,
    rounding: Literal["nearest", "floor"] = "nearest",
) -> torch.Tensor:
    """BCE(softmax depth, one-hot LiDAR depth) per foreground cell.

    depth_probs (B, N, D, Hf, Wf) probabilities; depth_target (B, N, Hf, Wf) metres (0 = no point).
    Returns a scalar: sum over bins and foreground cells / max(1, #foreground). Unweighted.
    """
    num_bins = depth_probs.shape[2]
    if num_bins != bins.num_bins:
        raise ValueError(f"depth_probs has {num_bins} bins, the depth bins {bins.num_bins}")
    idx = bins.bin_index(depth_target, rounding=rounding)  # B, N, Hf, Wf  (-1 = background)
    fg = idx >= 0
    with torch.autocast(device_type=depth_probs.device.type, enabled=False):
        probs = depth_probs.float().permute(0, 1, 3, 4, 2)[fg]  # F, D
        onehot = F.one_hot(idx[fg], num_bins).float()  # F, D
        loss = F.binary_cross_entropy(probs.clamp(0.0, 1.0), onehot, reduction="sum")
        return loss / fg.sum().clamp_min(1).float()


def build_depth_net(cfg, *, in_channels: int) -> DepthNet:
    """From a `DepthConfig`."""
    return DepthNet(in_channels=in_channels, mid_channels=cfg.mid_channels, context_channels=cfg.context_channels,
                    num_bins=cfg.num_bins, num_res_blocks=cfg.num_res_blocks, camera_aware=cfg.camera_aware,
                    dcn=cfg.dcn, first_block_conv_shortcut=cfg.first_block_conv_shortcut)

"""SECOND-FPN-style image neck: every encoder level resampled to stride 16 and concatenated.

As the authors' plugin `SECONDFPN` (official_implementation_facts §2): a level at stride s is brought to
the output stride 16 with factor f = s / 16; f < 1 uses a strided convolution (kernel = stride = 1/f),
f >= 1 a transposed convolution (kernel = stride = f); each branch has BatchNorm (eps 1e-3, momentum
0.01) and ReLU and outputs `channels_per_level` channels. For ResNet-50 at 256x704 the four levels
(256/512/1024/2048 ch at strides 4/8/16/32) give 4 x 128 = 512 channels at 16 x 44.

`forward(levels: list[(B, C_i, H/s_i, W/s_i)]) -> (B, L * channels_per_level, H/16, W/16)`.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn

OUT_STRIDE = 16


class SecondFPNNeck(nn.Module):
    def __init__(
        self,
        *,
        in_channels: Sequence[int],
        in_strides: Sequence[int],
        channels_per_level: int = 128,
        out_stride: int = OUT_STRIDE,
    ) -> None:
        super().__init__()
        if len(in_channels) != len(in_strides):
            raise ValueError("in_channels and in_strides differ in length")
        self.out_stride = out_stride
        self.out_channels = channels_per_level * len(in_channels)
        branches = []
        for c, s in zip(in_channels, in_strides):
            if s < out_stride:  # factor < 1: strided conv
                k = out_stride // s
                if k * s != out_stride:
                    raise ValueError(f"level stride {s} does not divide the output stride {out_stride}")
                conv: nn.Module = nn.Conv2d(c, channels_per_level, kernel_size=k, stride=k, bias=False)
            else:  # factor >= 1: transposed conv (factor 1 = a 1x1 conv)
                k = s // out_stride
                if k * out_stride != s:
                    raise ValueError(f"output stride {out_stride} does not divide the level stride {s}")
                conv = nn.ConvTranspose2d(c, channels_per_level, kernel_size=k, stride=k, bias=False)
            branches.append(nn.Sequential(conv, nn.BatchNorm2d(channels_per_level, eps=1e-3, momentum=0.01),
                                          nn.ReLU(inplace=True)))
        self.branches = nn.ModuleList(branches)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, levels: Sequence[torch.Tensor]) -> torch.Tensor:
        outs = [branch(x) for branch, x in zip(self.branches, levels)]  # L x (B, c, H/16, W/16)
        sizes = {tuple(int(s) for s in o.shape[-2:]) for o in outs}  # ints: a traced shape holds tensors
        if len(sizes) != 1:
            raise ValueError(f"image neck levels disagree in size {sorted(sizes)}: input sides must be multiples of 32")
        return torch.cat(outs, dim=1)  # B, L*c, H/16, W/16


def build_image_neck(cfg, *, in_channels: Sequence[int], in_strides: Sequence[int]) -> SecondFPNNeck:
    """From an `ImageNeckConfig` and the encoder's `out_channels` / `out_strides`."""
    return SecondFPNNeck(in_channels=in_channels, in_strides=in_strides,
                         channels_per_level=cfg.channels_per_level)

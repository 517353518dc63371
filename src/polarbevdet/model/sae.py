"""Spatial Attention Enhancement (paper §"Spatial Attention Enhancement", Tab. "insertion position of SAE").

F' = (1 + M) · F,  M = sigmoid(Φ(F)) ∈ (0, 1) of shape (B, 1, rows, cols),
Φ = 3x3 conv (no bias) + BN + ReLU + 1x1 conv -> 1 channel.
The skip connection ("1 +") keeps F where M -> 0 and at most doubles it where M -> 1. The 3x3 conv is a
`BEVConv2d`, so on the polar grid it wraps around the ±π azimuth seam. As the authors' `SegHead`
(official_implementation_facts §2) the attention is unsupervised; their sigmoid is clamped to
[1e-4, 1 - 1e-4] (`clamp_eps=1e-4` reproduces it; the default 0 keeps the exact formula of the paper).

Insertion positions (`SAE_POSITIONS`, the paper's configurations A-D):
  "none" (A), "before_temporal" (B: after the BEV pre-processing, before temporal fusion),
  "before_bev_encoder" (C, the paper's best and our default: after temporal fusion), "after_bev_encoder" (D).
Without temporal fusion B and C are the same place.
"""

from __future__ import annotations

import torch
from torch import nn

from polarbevdet.model.circular import BEVConv2d

SAE_POSITIONS: tuple[str, ...] = ("none", "before_temporal", "before_bev_encoder", "after_bev_encoder")


class SpatialAttention(nn.Module):
    """forward(F (B, C, rows, cols)) -> (1 + M) · F, same shape."""

    def __init__(self, *, channels: int, mid_channels: int = 128, circular_azimuth: bool = True,
                 clamp_eps: float = 0.0) -> None:
        super().__init__()
        self.conv = BEVConv2d(channels, mid_channels, 3, bias=False, circular_azimuth=circular_azimuth)
        self.bn = nn.BatchNorm2d(mid_channels)
        self.relu = nn.ReLU(inplace=True)
        self.out = BEVConv2d(mid_channels, 1, 1, circular_azimuth=circular_azimuth)
        self.clamp_eps = float(clamp_eps)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """Φ(F): (B, 1, rows, cols)."""
        return self.out(self.relu(self.bn(self.conv(x))))

    def attention(self, x: torch.Tensor) -> torch.Tensor:
        """M = sigmoid(Φ(F)): (B, 1, rows, cols)."""
        m = torch.sigmoid(self.logits(x))
        return m.clamp(self.clamp_eps, 1.0 - self.clamp_eps) if self.clamp_eps > 0 else m

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * (1.0 + self.attention(x))  # B, C, rows, cols

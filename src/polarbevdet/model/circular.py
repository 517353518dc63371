"""Azimuth-periodic padding for BEV convolutions (the ±π seam of the polar map).

A full-turn polar BEV map (B, C, N_r, N_θ) is periodic along its columns: column N_θ - 1 (θ just below π) and
column 0 (θ = -π) are neighbours directly behind the ego. Zero padding there, as every convolution of the official code
does (facts §4: "no circular padding anywhere"), cuts the map open at the seam: objects straddling it are seen
as two truncated halves, and the network is not rotation-equivariant at that azimuth. `pad_bev` pads columns
circularly (wrap-around) and rows with zeros (radius is not periodic). With `circular_azimuth=False` it is
plain zero padding — the Cartesian grid, a polar grid over a partial azimuth range (`PolarGrid.periodic` false:
its two ends are edges, `ModelConfig.grid.circular` is then false whatever `circular_azimuth` says), or to
reproduce the official code.

With circular padding, a stride-1 `BEVConv2d` commutes with `torch.roll` along the columns exactly; a stride-s
conv maps a roll by s·k columns to a roll by k (when s divides N_θ). `upsample_bev` does the same for bilinear
upsampling (`align_corners=False`; `align_corners=True`, which the official FPN uses, cannot be periodic).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from polarbevdet.geometry.grids import BEVGrid


def _pair(p: int | tuple[int, int]) -> tuple[int, int]:
    return (int(p), int(p)) if isinstance(p, int) else (int(p[0]), int(p[1]))


def circular_default(grid: BEVGrid) -> bool:
    """The default `circular_azimuth` for a grid: on for polar grids over a full turn, off for Cartesian ones and
    for a partial azimuth range (it has two ends, not a seam)."""
    return getattr(grid, "kind", "") == "polar" and bool(getattr(grid, "periodic", False))


def pad_bev(
    x: torch.Tensor,
    pad_rows: int | tuple[int, int],
    pad_cols: int | tuple[int, int],
    circular_azimuth: bool,
) -> torch.Tensor:
    """Pad a BEV map x (B, C, rows, cols): rows with zeros, columns circularly (or with zeros).

    pad_rows / pad_cols: one int for both sides or (before, after).
    """
    (top, bottom), (left, right) = _pair(pad_rows), _pair(pad_cols)
    if min(top, bottom, left, right) < 0:
        raise ValueError(f"padding must be non-negative, got rows {pad_rows}, cols {pad_cols}")
    if not circular_azimuth:
        return F.pad(x, (left, right, top, bottom))
    width = x.shape[-1]
    if max(left, right) > width:
        raise ValueError(f"circular padding of {max(left, right)} columns needs as many columns, the map has {width}")
    parts = [x[..., width - left:]] if left else []
    parts.append(x)
    if right:
        parts.append(x[..., :right])
    x = torch.cat(parts, dim=-1) if len(parts) > 1 else x  # B, C, rows, left + cols + right
    return F.pad(x, (0, 0, top, bottom)) if top or bottom else x


class BEVConv2d(nn.Conv2d):
    """nn.Conv2d for BEV maps with explicit padding: circular along columns (azimuth) when `circular_azimuth`.

    `padding=None` gives "same"-style padding dilation·(k - 1)/2 on each side (odd kernels); an int or
    (rows, cols) tuple is used as given. The underlying convolution runs with padding=0.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | tuple[int, int],
        stride: int | tuple[int, int] = 1,
        padding: int | tuple[int, int] | None = None,
        dilation: int | tuple[int, int] = 1,
        groups: int = 1,
        bias: bool = True,
        *,
        circular_azimuth: bool = True,
        device=None,
        dtype=None,
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=0, dilation=dilation,
                         groups=groups, bias=bias, device=device, dtype=dtype)
        if padding is None:
            k, d = _pair(kernel_size), _pair(dilation)
            if k[0] % 2 == 0 or k[1] % 2 == 0:
                raise ValueError(f"padding=None needs an odd kernel, got {kernel_size}; give padding explicitly")
            padding = (d[0] * (k[0] - 1) // 2, d[1] * (k[1] - 1) // 2)
        self.bev_padding = _pair(padding)
        self.circular_azimuth = bool(circular_azimuth)

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, bev_padding={self.bev_padding}, circular_azimuth={self.circular_azimuth}"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pr, pc = self.bev_padding
        return super().forward(pad_bev(x, pr, pc, self.circular_azimuth))


def upsample_bev(
    x: torch.Tensor, scale_factor: int, *, circular_azimuth: bool, mode: str = "bilinear", align_corners: bool = False
) -> torch.Tensor:
    """Upsample a BEV map (B, C, rows, cols) by an integer factor; periodic along columns when `circular_azimuth`.

    Circular: pad one column each side circularly, interpolate (align_corners=False), crop `scale_factor` columns
    each side — exactly the periodic interpolation. Otherwise plain `F.interpolate` (`align_corners` as given).
    """
    s = int(scale_factor)
    if s < 1 or s != scale_factor:
        raise ValueError(f"scale_factor must be a positive integer, got {scale_factor}")
    kwargs = {} if mode in ("nearest", "area", "nearest-exact") else {"align_corners": align_corners}
    if not circular_azimuth or mode in ("nearest", "nearest-exact"):
        return F.interpolate(x, scale_factor=s, mode=mode, **kwargs)
    if align_corners:
        raise ValueError("circular upsampling needs align_corners=False (align_corners=True is not periodic)")
    rows, cols = x.shape[-2:]
    padded = pad_bev(x, 0, 1, circular_azimuth=True)  # B, C, rows, cols + 2
    up = F.interpolate(padded, size=(rows * s, (cols + 2) * s), mode=mode, **kwargs)
    return up[..., s:s + cols * s]  # B, C, rows·s, cols·s

"""Short-term temporal stereo in the depth net (SOLOFusion-style, as the authors; docs/stereo.md).

    encoder levels (detached) -> stereo neck (SECOND-FPN to stride s = 4, 3x3 conv + BN + ReLU, 1x1)
                              -> L2-normalised stereo features  F_t (B, N, C, H/4, W/4)      (stored in the memory)
    mono depth logits (B, N, D, H/16, W/16) -> K hypotheses per cell (iterative argmax, Gaussian suppression σ)
    every hypothesis of every stride-4 cell -> the previous frame's images (stereo_cost.stereo_projection)
    -> group-wise correlation with F_{t-1} (B, N, G, K, H/4, W/4) -> 1x1x1 Conv3d 8 -> 16 -> 8 -> 1
    -> 4 x 4 average pool -> (B, N, K, H/16, W/16) -> piecewise linear over the sorted hypothesis bins, zero
       outside them -> stereo logits (B, N, D, H/16, W/16), added to the mono logits before the softmax.

`TemporalStereo.features(levels)` is the neck; `TemporalStereo(mono_logits, features, geometry, global_T_bev,
previous=, sequence_start=)` returns (stereo logits, the `StereoMemory` of this frame). Gradients: the term is
differentiable w.r.t. the stereo neck and the similarity net; the hypotheses are an argmax (no gradient to the mono
net through them, which gets its gradient through the logit sum); the neck's input is detached, so the stereo
branch sends nothing into the image encoder; the previous frame's features are detached (the memory).

Slots without a previous frame (`sequence_start`, or no memory): `start_mode="skip"` (default) adds no stereo term
there; `"self"` is the authors' code, which matches the frame against a copy of itself (identity motion). In both
modes every slot's cost volume runs through the similarity net when no slot has a previous frame (the term is
then multiplied by zero), so every parameter takes part in every step (DistributedDataParallel needs it).
"""

from __future__ import annotations

from typing import Literal, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.model.image_neck import SecondFPNNeck
from polarbevdet.model.stereo_cost import cost_volume, cost_volume_reference, stereo_projection
from polarbevdet.model.temporal.stereo_memory import StereoMemory

StartMode = Literal["skip", "self"]
START_MODES: tuple[str, ...] = ("skip", "self")
PixelGrid = Literal["centre", "official"]
PIXEL_GRIDS: tuple[str, ...] = ("centre", "official")
L2_EPS = 1e-5  # the authors' F.normalize eps
SUPPRESS_EPS = 1e-5  # log(1 - g + eps), the authors' stereo_eps
CHOSEN = -1000.0  # added to a chosen bin's log-probability: never chosen twice (the authors' value)


# ------------------------------------------------------------------------------------------- hypotheses
def suppression_table(num_bins: int, sigma: float, *, device=None) -> torch.Tensor:
    """(D, D) float32: row i is added to the log-probabilities after choosing bin i: log(1 − g(j − i) + eps), g the
    Gaussian exp(−Δ²/2σ²) cut at |Δ| > round(4σ) (scipy's gaussian_filter1d kernel / its peak), CHOSEN on i."""
    k = torch.arange(num_bins, dtype=torch.float64, device=device)
    delta = k[:, None] - k[None, :]  # D, D
    g = torch.exp(-delta**2 / (2.0 * sigma**2)) * (delta.abs() <= int(4.0 * sigma + 0.5))
    table = torch.log(1.0 - g + SUPPRESS_EPS)
    table.fill_diagonal_(CHOSEN)
    return table.to(torch.float32)


@torch.no_grad()
def select_hypotheses(mono_logits: torch.Tensor, num: int, table: torch.Tensor) -> torch.Tensor:
    """mono_logits (B, N, D, H, W) -> (B, N, K, H, W) int64 bin indices, ascending: K times the argmax of the
    log-probabilities, each choice suppressing its neighbours by `table` (`suppression_table`)."""
    b, n, d, h, w = mono_logits.shape
    if num > d:
        raise ValueError(f"{num} stereo hypotheses for {d} depth bins")
    score = mono_logits.detach().float().log_softmax(dim=2)  # B, N, D, H, W
    picks = []
    for _ in range(num):
        best = score.argmax(dim=2)  # B, N, H, W
        score = score + table.to(score.device)[best].permute(0, 1, 4, 2, 3)  # B, N, D, H, W
        picks.append(best)
    return torch.stack(picks, dim=2).sort(dim=2).values  # B, N, K, H, W


def interpolate_hypotheses(bins: torch.Tensor, scores: torch.Tensor, num_bins: int) -> torch.Tensor:
    """Piecewise-linear interpolation of the hypothesis scores onto every bin, zero outside the hypotheses.

    bins (..., K, H, W) int64 ascending and distinct, scores (..., K, H, W) -> (..., D, H, W): at bin x between
    hypotheses k and k+1 the line through (bins_k, s_k) and (bins_{k+1}, s_{k+1}); exactly s_K at the last one;
    0 below the first and above the last (the authors' `interp_zeroends`, = numpy.interp(left=0, right=0)).
    """
    k = bins.shape[-3]
    shape = (*bins.shape[:-3], num_bins, *bins.shape[-2:])
    x = torch.arange(num_bins, device=bins.device).view(num_bins, 1, 1)  # D, 1, 1
    below = (bins.unsqueeze(-4) <= x.unsqueeze(-3)).sum(dim=-3)  # ..., D, H, W  hypotheses at or below bin x
    lo = (below - 1).clamp(0, k - 1)  # ..., D, H, W
    hi = below.clamp(0, k - 1)
    b_lo, b_hi = bins.gather(-3, lo), bins.gather(-3, hi)  # ..., D, H, W
    s_lo, s_hi = scores.gather(-3, lo), scores.gather(-3, hi)
    xf = x.expand(shape).to(scores.dtype)
    span = (b_hi - b_lo).to(scores.dtype)
    frac = torch.where(span > 0, (xf - b_lo.to(scores.dtype)) / span.clamp_min(1), torch.zeros_like(xf))
    line = s_lo + (s_hi - s_lo) * frac  # ..., D, H, W
    at_last = x.expand(shape) == bins[..., -1:, :, :]  # bin x is the last hypothesis
    inside = (below > 0) & ((below < k) | at_last)
    return torch.where(inside, line, torch.zeros_like(line))


# ------------------------------------------------------------------------------------------------ module
class StereoNeck(nn.Module):
    """SECOND-FPN of the encoder levels to stride `stride` (`channels_per_level` each), 3x3 conv + BN + ReLU to
    `mid_channels`, 1x1 conv to `channels` (the authors' stereo neck with `final_conv`)."""

    def __init__(self, *, in_channels: Sequence[int], in_strides: Sequence[int], stride: int = 4,
                 channels_per_level: int = 64, mid_channels: int = 128, channels: int = 64) -> None:
        super().__init__()
        self.fpn = SecondFPNNeck(in_channels=in_channels, in_strides=in_strides, channels_per_level=channels_per_level,
                                 out_stride=stride)
        self.final_conv = nn.Sequential(
            nn.Conv2d(self.fpn.out_channels, mid_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(mid_channels, eps=1e-3, momentum=0.01), nn.ReLU(inplace=True),
            nn.Conv2d(mid_channels, channels, 1, bias=False))
        self.out_channels = int(channels)
        self.stride = int(stride)

    def forward(self, levels: Sequence[torch.Tensor]) -> torch.Tensor:
        x = self.final_conv(self.fpn([lv.detach() for lv in levels]))  # B·N, C, H/s, W/s
        return F.normalize(x, dim=1, eps=L2_EPS)


class PointwiseConv3d(nn.Conv3d):
    """A 1x1x1 Conv3d (nn.Conv3d's parameters and state-dict keys) computed as a 1x1 Conv2d over (D·H, W): the
    same sums, without torch's slow CPU Conv3d path."""

    def __init__(self, in_channels: int, out_channels: int, *, bias: bool) -> None:
        super().__init__(in_channels, out_channels, 1, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, d, h, w = x.shape
        y = F.conv2d(x.reshape(n, c, d * h, w), self.weight[..., 0], self.bias)  # n, out, D·H, W
        return y.reshape(n, -1, d, h, w)


def _conv3d_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(PointwiseConv3d(cin, cout, bias=False), nn.BatchNorm3d(cout), nn.ReLU(inplace=True))


class TemporalStereo(nn.Module):
    def __init__(
        self,
        *,
        in_channels: Sequence[int],
        in_strides: Sequence[int],
        bin_centres: Sequence[float],
        image_size: tuple[int, int],
        feature_stride: int = 16,
        stride: int = 4,
        neck_channels_per_level: int = 64,
        neck_mid_channels: int = 128,
        channels: int = 64,
        hypotheses: int = 7,
        groups: int = 8,
        sigma: float = 2.0,
        start_mode: StartMode = "skip",
        reference: bool = False,
        pixel_grid: PixelGrid = "centre",
    ) -> None:
        """`bin_centres` (D,): the metric depth of each bin's hypothesis (the bin's centre under the depth target's
        rounding); `image_size` (H, W) of the network input; `reference`: the dense cost volume (tests);
        `pixel_grid`: "centre" (ours) or "official" (the authors' stride grid, half a pixel on: `stereo_cost`)."""
        super().__init__()
        if start_mode not in START_MODES:
            raise ValueError(f"start_mode '{start_mode}': expected one of {', '.join(START_MODES)}")
        if pixel_grid not in PIXEL_GRIDS:
            raise ValueError(f"pixel_grid '{pixel_grid}': expected one of {', '.join(PIXEL_GRIDS)}")
        self.pixel_grid = pixel_grid
        self.pixel_offset = 0.5 if pixel_grid == "official" else 0.0  # stereo_cost's δ
        if feature_stride % stride or channels % groups or not 1 <= hypotheses <= len(bin_centres) or sigma <= 0:
            raise ValueError(f"stereo: stride {stride} must divide {feature_stride}, {groups} groups must divide "
                             f"{channels} channels, 1 <= {hypotheses} hypotheses <= {len(bin_centres)} bins, "
                             f"sigma {sigma} > 0")
        self.neck = StereoNeck(in_channels=in_channels, in_strides=in_strides, stride=stride,
                               channels_per_level=neck_channels_per_level, mid_channels=neck_mid_channels,
                               channels=channels)
        self.similarity_net = nn.Sequential(_conv3d_bn_relu(groups, 16), _conv3d_bn_relu(16, 8),
                                            PointwiseConv3d(8, 1, bias=True))  # (B·N, G, K, Hs, Ws) -> 1 channel
        self.bin_centres = tuple(float(c) for c in bin_centres)  # D  constants of the config, not state
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.pool = feature_stride // stride
        self.hypotheses, self.groups, self.sigma = int(hypotheses), int(groups), float(sigma)
        self.start_mode = start_mode
        self.reference = bool(reference)

    def extra_repr(self) -> str:
        return (f"hypotheses={self.hypotheses}, groups={self.groups}, sigma={self.sigma}, "
                f"stride={self.neck.stride}, channels={self.neck.out_channels}, start_mode={self.start_mode}, "
                f"pixel_grid={self.pixel_grid}")

    def features(self, levels: Sequence[torch.Tensor], batch_size: int) -> torch.Tensor:
        """Encoder levels (B·N, c_i, H/s_i, W/s_i), detached here -> stereo features (B, N, C, H/s, W/s)."""
        x = self.neck(levels)  # B·N, C, H/s, W/s
        return x.reshape(batch_size, -1, *x.shape[1:])

    def forward(
        self,
        mono_logits: torch.Tensor,
        features: torch.Tensor,
        geometry: CameraGeometry,
        global_T_bev: torch.Tensor,
        *,
        previous: StereoMemory | None,
        sequence_start: torch.Tensor | None,
    ) -> tuple[torch.Tensor, StereoMemory]:
        """mono_logits (B, N, D, Hf, Wf), features (B, N, C, Hs, Ws) of this frame, its geometry and global_T_bev
        (B, 4, 4) -> (stereo logits (B, N, D, Hf, Wf) to add to the mono logits, this frame's `StereoMemory`)."""
        b, n, d, hf, wf = mono_logits.shape
        current = StereoMemory.of_frame(features, geometry, global_T_bev)
        has_prev = torch.zeros(b, dtype=torch.bool, device=features.device)  # B
        if previous is not None:
            if previous.batch_size != b or tuple(previous.features.shape[1:]) != tuple(features.shape[1:]):
                raise ValueError(f"stereo memory {tuple(previous.features.shape)} does not fit the frame's features "
                                 f"{tuple(features.shape)} (a smaller batch: memory.select(...))")
            has_prev = torch.ones_like(has_prev) if sequence_start is None else ~sequence_start.to(has_prev.device)
        # a slot without a previous frame matches a copy of itself: the authors' "self", masked out for "skip"
        prev = current if previous is None else previous.to(features.device).where(~has_prev, current)
        keep = torch.ones_like(has_prev) if self.start_mode == "self" else has_prev  # B  slots whose term counts
        run = keep if bool(keep.any()) else torch.ones_like(keep)  # B  slots sent through the similarity net
        slots = run.nonzero().squeeze(1)  # R
        bins = select_hypotheses(mono_logits.index_select(0, slots), self.hypotheses,
                                 suppression_table(d, self.sigma, device=features.device))  # R, N, K, Hf, Wf
        centres = torch.tensor(self.bin_centres, dtype=torch.float64, device=features.device)  # D
        depth = centres[bins].repeat_interleave(self.pool, dim=3).repeat_interleave(self.pool, dim=4)  # R, N, K, Hs, Ws
        pick = lambda t: t.index_select(0, slots)  # noqa: E731
        lin, tau = stereo_projection(
            CameraGeometry(pix_T_cam=pick(current.pix_T_cam), post_T_img=pick(current.post_T_img),
                           bev_T_cam=pick(current.bev_T_cam)), pick(current.global_T_bev),
            CameraGeometry(pix_T_cam=pick(prev.pix_T_cam), post_T_img=pick(prev.post_T_img),
                           bev_T_cam=pick(prev.bev_T_cam)), pick(prev.global_T_bev))  # R, M, N, 3, 3 / R, M, N, 3
        volume_fn = cost_volume_reference if self.reference else cost_volume
        volume = volume_fn(pick(features), pick(prev.features), lin, tau, depth, groups=self.groups,
                           image_size=self.image_size, pixel_offset=self.pixel_offset)  # R, N, G, K, Hs, Ws
        r, _, g, k, hs, ws = volume.shape
        score = self.similarity_net(volume.reshape(r * n, g, k, hs, ws)).reshape(r * n, k, hs, ws)  # R·N, K, Hs, Ws
        score = F.avg_pool2d(score, self.pool).reshape(r, n, k, hf, wf)  # R, N, K, Hf, Wf
        term = interpolate_hypotheses(bins, score, d)  # R, N, D, Hf, Wf
        term = term * keep.index_select(0, slots).to(term.dtype).view(r, 1, 1, 1, 1)
        out = term.new_zeros(b, n, d, hf, wf).index_copy(0, slots, term)  # B, N, D, Hf, Wf
        return out, current


def stereo_bin_centres(bins, rounding: str) -> tuple[float, ...]:
    """The D hypothesis depths (m): the centre of bin k under the depth target's rounding (`DepthBins`):
    "nearest" d_k = start + k·step (bin k = [d_k − step/2, d_k + step/2)), "floor" d_k + step/2 (the authors'
    bin_centers)."""
    shift = 0.5 * bins.step if rounding == "floor" else 0.0
    return tuple(bins.start + k * bins.step + shift for k in range(bins.num_bins))


def build_stereo(cfg, *, in_channels: Sequence[int], in_strides: Sequence[int]) -> TemporalStereo | None:
    """From a `ModelConfig` (its `stereo`, `depth` and `data` sections); None when `stereo.enabled` is off."""
    s = cfg.stereo
    if not s.enabled:
        return None
    return TemporalStereo(in_channels=in_channels, in_strides=in_strides,
                          bin_centres=stereo_bin_centres(cfg.depth.bins(), cfg.depth.target_rounding),
                          image_size=tuple(cfg.data.image_size), stride=s.stride,
                          neck_channels_per_level=s.neck_channels_per_level, neck_mid_channels=s.neck_mid_channels,
                          channels=s.channels, hypotheses=s.hypotheses, groups=s.groups, sigma=s.sigma,
                          start_mode=s.start_mode, pixel_grid=s.pixel_grid)


__all__ = ["START_MODES", "StereoNeck", "TemporalStereo", "build_stereo", "interpolate_hypotheses",
           "select_hypotheses", "stereo_bin_centres", "suppression_table"]

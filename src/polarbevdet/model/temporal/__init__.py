"""Temporal fusion: the history memory, ego-motion alignment (polar and Cartesian) and the fusion module.

See docs/temporal.md. `build_temporal_fusion(cfg, ...)` returns None for a single-frame config.
"""

from __future__ import annotations

from polarbevdet.geometry.grids import BEVGrid
from polarbevdet.model.temporal.align import (
    align_bev,
    align_cartesian,
    align_polar,
    relative_motion,
    transform_xy,
)
from polarbevdet.model.temporal.fusion import ALIGN_MODES, TemporalFusion
from polarbevdet.model.temporal.memory import TemporalMemory
from polarbevdet.model.temporal.stereo_memory import StereoMemory

__all__ = ["ALIGN_MODES", "StereoMemory", "TemporalFusion", "TemporalMemory", "align_bev", "align_cartesian",
           "align_polar", "build_temporal_fusion", "relative_motion", "transform_xy"]


def build_temporal_fusion(cfg, *, grid: BEVGrid, in_channels: int, circular_azimuth: bool) -> TemporalFusion | None:
    """From a `TemporalConfig`; None when `history_frames` is 0 (a single-frame model)."""
    if cfg.history_frames <= 0:
        return None
    return TemporalFusion(grid=grid, in_channels=in_channels, history_frames=cfg.history_frames,
                          frame_channels=cfg.frame_channels, fused_channels=cfg.fused_channels,
                          circular_azimuth=circular_azimuth, time_scale=cfg.time_scale, align_mode=cfg.align_mode,
                          sample_positions=cfg.sample_positions, outer_padding=cfg.outer_padding,
                          time_channel=cfg.time_channel)

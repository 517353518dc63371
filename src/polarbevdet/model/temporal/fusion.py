"""Temporal fusion of the current BEV map with N_t aligned history maps (facts §2 "Temporal fusion", §4).

    history (memory) --align to the current frame--> N_t maps (B, T, C, rows, cols)
    [current, aligned_1 .. aligned_T]  each + a time-difference channel τ·Δt (s)   (B, T + 1, C + 1, rows, cols)
    -> 1x1 conv + BN + ReLU per frame (shared weights, C + 1 -> C_f)                (B, T + 1, C_f, rows, cols)
    -> concatenation of the T + 1 frames, 1x1 conv + BN + ReLU -> C'               (B, C', rows, cols)

Paper preset: T = 16, C = 80, C_f = 80, C' = 160 (the authors' 81 -> 80 per frame, 1360 -> 160). Δt is the
real key-frame time difference in seconds (`time_channel="timestamps"`), or the authors' count of frames × 0.5 s
(`"frames"`, their `history_sweep_time × history_cam_sweep_freq`: history entry k is k + 1 frames old when it is a
genuine frame; the warm-up copies of a sequence's first frame are as old as that frame, i.e. as many frames as the
memory holds genuine entries, 0 right after a reset), times `time_scale`. The alignment's sample positions and
outer padding (`positions`, `padding`) are `align.align_bev`'s: ours or the authors' gen_grid + zero padding.

Memory (`TemporalMemory`) and sequences: slots whose `sequence_start` is true (or all slots when no memory is
given, or with `use_history=False`, the authors' single-frame warm-up phase) are refilled with copies of the
current frame (identity motion, Δt = 0) before fusing. The returned memory holds the current frame in front.
`align_mode="direct"` (default) keeps every history map in its own BEV frame and aligns it to the current
frame in one resampling; `"recursive"` stores the maps already aligned to the current frame and re-warps them
at every step, as the authors (SOLOFusion) do, so the interpolation blur and the zeros beyond r_max of the
intermediate frames compound (docs/temporal.md measures the difference).

Precision: the whole fusion (alignment, time channel, both 1x1 convs) runs in float32 with autocast off, as the
authors' `@force_fp32` `fuse_history`; its output is float32 and the memory holds float32 maps.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from polarbevdet.geometry.grids import BEVGrid
from polarbevdet.model.precision import float32_region, to_float32
from polarbevdet.model.temporal.align import PADDINGS, POSITIONS, Padding, Positions, align_bev, relative_motion
from polarbevdet.model.temporal.memory import TemporalMemory

AlignMode = Literal["direct", "recursive"]
ALIGN_MODES: tuple[str, ...] = ("direct", "recursive")
TimeChannel = Literal["timestamps", "frames"]
TIME_CHANNELS: tuple[str, ...] = ("timestamps", "frames")
FRAME_SECONDS = 0.5  # the authors' history_cam_sweep_freq: seconds per key frame of the time channel


def _conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class TemporalFusion(nn.Module):
    def __init__(
        self,
        *,
        grid: BEVGrid,
        in_channels: int,
        history_frames: int,
        frame_channels: int,
        fused_channels: int,
        circular_azimuth: bool,
        time_scale: float = 1.0,
        align_mode: AlignMode = "direct",
        reference_align: bool = False,
        sample_positions: Positions = "centre",
        outer_padding: Padding = "inside",
        time_channel: TimeChannel = "timestamps",
    ) -> None:
        super().__init__()
        if history_frames < 1:
            raise ValueError(f"history_frames={history_frames}: temporal fusion needs at least one history frame")
        for name, value, allowed in (("align_mode", align_mode, ALIGN_MODES),
                                     ("sample_positions", sample_positions, POSITIONS),
                                     ("outer_padding", outer_padding, PADDINGS),
                                     ("time_channel", time_channel, TIME_CHANNELS)):
            if value not in allowed:
                raise ValueError(f"{name} '{value}': expected one of {', '.join(allowed)}")
        self.grid = grid
        self.in_channels = int(in_channels)
        self.history_frames = int(history_frames)
        self.frame_channels = int(frame_channels)
        self.out_channels = int(fused_channels)
        self.circular_azimuth = bool(circular_azimuth)
        self.time_scale = float(time_scale)
        self.align_mode = align_mode
        self.reference_align = bool(reference_align)
        self.sample_positions = sample_positions
        self.outer_padding = outer_padding
        self.time_channel = time_channel
        self.frame_conv = _conv_bn_relu(self.in_channels + 1, self.frame_channels)
        self.fuse_conv = _conv_bn_relu((self.history_frames + 1) * self.frame_channels, self.out_channels)

    def extra_repr(self) -> str:
        return (f"history_frames={self.history_frames}, in={self.in_channels}, frame={self.frame_channels}, "
                f"out={self.out_channels}, align_mode={self.align_mode}, circular_azimuth={self.circular_azimuth}, "
                f"sample_positions={self.sample_positions}, outer_padding={self.outer_padding}, "
                f"time_channel={self.time_channel}")

    def align_history(self, memory: TemporalMemory, global_T_bev: torch.Tensor) -> torch.Tensor:
        """Every history map of `memory` warped into the current BEV frame: (B, T, C, rows, cols)."""
        b, t = memory.batch_size, memory.history_frames
        cur = global_T_bev.to(device=memory.device, dtype=torch.float64).unsqueeze(1).expand(b, t, 4, 4)  # B, T, 4, 4
        prev_T_cur = relative_motion(memory.global_T_bev, cur).reshape(b * t, 4, 4)  # B·T, 4, 4
        flat = memory.maps.flatten(0, 1)  # B·T, C, rows, cols
        aligned = align_bev(flat, prev_T_cur, self.grid, circular_azimuth=self.circular_azimuth,
                            reference=self.reference_align, positions=self.sample_positions,
                            padding=self.outer_padding)  # B·T, C, rows, cols
        return aligned.reshape(memory.maps.shape)  # B, T, C, rows, cols

    def start(self, bev: torch.Tensor, *, global_T_bev: torch.Tensor, timestamps: torch.Tensor,
              sequence_start: torch.Tensor | None, memory: TemporalMemory | None,
              use_history: bool) -> TemporalMemory:
        """The memory this step fuses: `memory` with the starting slots refilled from the current frame."""
        b = bev.shape[0]
        if memory is None or not use_history:
            return TemporalMemory.filled(bev, global_T_bev, timestamps, self.history_frames)
        if memory.batch_size != b or memory.history_frames != self.history_frames:
            raise ValueError(f"memory of {memory.batch_size} slots x {memory.history_frames} frames for a batch of "
                             f"{b} and {self.history_frames} history frames (a smaller batch: memory.select(...))")
        starts = torch.ones(b, dtype=torch.bool) if sequence_start is None else sequence_start
        return memory.to(bev.device).reset(starts, bev, global_T_bev, timestamps)

    def forward(
        self,
        bev: torch.Tensor,
        *,
        global_T_bev: torch.Tensor,
        timestamps: torch.Tensor,
        sequence_start: torch.Tensor | None,
        memory: TemporalMemory | None = None,
        use_history: bool = True,
    ) -> tuple[torch.Tensor, TemporalMemory]:
        """bev (B, C, rows, cols), global_T_bev (B, 4, 4) float64, timestamps (B,) µs, sequence_start (B,) bool
        -> (fused (B, C', rows, cols), the memory for the next step)."""
        with float32_region(bev.device):  # as the authors' @force_fp32 fuse_history (model.precision.POLICY)
            return self._fuse(to_float32(bev), global_T_bev=global_T_bev, timestamps=timestamps,
                              sequence_start=sequence_start, memory=memory, use_history=use_history)

    def history_seconds(self, timestamps: torch.Tensor, history_timestamps: torch.Tensor,
                        history_valid: torch.Tensor | None) -> torch.Tensor:
        """The time channel's Δt (B, T) float64 of each history entry: from the timestamps (B,) and (B, T) µs, or
        (`time_channel="frames"`) from the entries' validity (B, T) bool as frames × 0.5 s (the module docstring)."""
        if self.time_channel == "frames":
            if history_valid is None:
                raise ValueError("time_channel 'frames' needs the history's validity flags")
            valid = history_valid.to(device=history_timestamps.device, dtype=torch.bool)  # B, T
            age = torch.arange(1, valid.shape[1] + 1, dtype=torch.float64, device=valid.device)  # T  k + 1
            genuine = valid.to(torch.float64).sum(dim=1, keepdim=True)  # B, 1  the copies' age
            return torch.where(valid, age.view(1, -1), genuine) * FRAME_SECONDS  # B, T
        b = timestamps.shape[0]
        now = timestamps.to(device=history_timestamps.device, dtype=torch.int64).view(b, 1)  # B, 1
        return (now - history_timestamps).to(torch.float64) * 1e-6  # B, T  seconds

    def fuse_frames(self, bev: torch.Tensor, aligned: torch.Tensor, timestamps: torch.Tensor,
                    history_timestamps: torch.Tensor, history_valid: torch.Tensor | None = None) -> torch.Tensor:
        """The current map (B, C, rows, cols) and the aligned history (B, T, C, rows, cols), with the current
        timestamps (B,), the history's (B, T) µs and its validity (B, T) -> the fused map (B, C', rows, cols): time
        channel, per-frame 1x1 conv, concatenation, fusing 1x1 conv (the module docstring)."""
        b, _, rows, cols = bev.shape
        dt = self.history_seconds(timestamps, history_timestamps, history_valid)  # B, T  seconds
        times = torch.cat([torch.zeros_like(dt[:, :1]), dt], dim=1) * self.time_scale  # B, T + 1
        frames = torch.cat([bev.unsqueeze(1), aligned], dim=1)  # B, T + 1, C, rows, cols
        time_channel = times.to(bev.dtype).view(b, -1, 1, 1, 1).expand(-1, -1, 1, rows, cols)  # B, T + 1, 1, rows, cols
        x = torch.cat([frames, time_channel], dim=2).flatten(0, 1)  # B·(T + 1), C + 1, rows, cols
        x = self.frame_conv(x)  # B·(T + 1), C_f, rows, cols
        return self.fuse_conv(x.reshape(b, -1, rows, cols))  # B, C', rows, cols

    def _fuse(self, bev: torch.Tensor, *, global_T_bev: torch.Tensor, timestamps: torch.Tensor,
              sequence_start: torch.Tensor | None, memory: TemporalMemory | None,
              use_history: bool) -> tuple[torch.Tensor, TemporalMemory]:
        b, c, rows, cols = bev.shape
        if c != self.in_channels:
            raise ValueError(f"temporal fusion built for {self.in_channels} channels, got a map of {c}")
        memory = self.start(bev, global_T_bev=global_T_bev, timestamps=timestamps, sequence_start=sequence_start,
                            memory=memory, use_history=use_history)
        aligned = self.align_history(memory, global_T_bev).to(bev.dtype)  # B, T, C, rows, cols
        fused = self.fuse_frames(bev, aligned, timestamps, memory.timestamps, memory.valid)  # B, C', rows, cols
        recursive = aligned if self.align_mode == "recursive" else None
        next_memory = memory.push(bev, global_T_bev, timestamps, aligned_history=recursive)
        return fused, next_memory

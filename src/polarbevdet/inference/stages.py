"""Inference latency by stage, measured on the model's own forward (no second copy of it).

`StageTimer(model)` registers forward pre-/post-hooks on the detector's submodules and sums, per stage, the time
between them: CUDA events on a GPU (read after one synchronize), `time.perf_counter` on the CPU (kernels are
synchronous there). The stages of BEVDet's latency tables (their "network" and "post-processing" apart):

    image encoder + neck       image_encoder, image_neck
    depth net (+ stereo)       depth_net, stereo (its neck and cost volume)
    view transform (pooling)   view_transformer
    temporal fusion            temporal
    BEV encoder                bev_preprocess, sae, bev_encoder
    head                       head (its forward)
    decoding + NMS             head.decode, timed around the call

`stage_latency(model, batch, ...)` runs warm-up passes, then `repeats` timed passes (a temporal model streams its
memory through them as a sequence would), and returns the median of each stage, the network total (one forward),
the post-processing and the end-to-end time in ms, and the frames per second.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

STAGES: dict[str, tuple[str, ...]] = {
    "image encoder + neck": ("image_encoder", "image_neck"),
    "depth net (+ stereo)": ("depth_net", "stereo"),
    "view transform (pooling)": ("view_transformer",),
    "temporal fusion": ("temporal",),
    "BEV encoder": ("bev_preprocess", "sae", "bev_encoder"),
    "head": ("head",),
}
DECODE = "decoding + NMS"


@dataclass
class _Clock:
    device: torch.device

    def now(self):
        if self.device.type == "cuda":
            event = torch.cuda.Event(enable_timing=True)
            event.record()
            return event
        return time.perf_counter()

    def elapsed_ms(self, start, end) -> float:
        if self.device.type == "cuda":
            return float(start.elapsed_time(end))
        return (end - start) * 1000.0


@dataclass
class StageTimer:
    """Context manager: while active, every forward of a staged submodule is timed; `pop()` returns the pass's ms."""

    model: nn.Module
    device: torch.device
    _handles: list = field(default_factory=list)
    _open: dict = field(default_factory=dict)
    _spans: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.clock = _Clock(self.device)

    def __enter__(self) -> "StageTimer":
        for stage, names in STAGES.items():
            for name in names:
                module = getattr(self.model, name, None)
                if isinstance(module, nn.Module) and not isinstance(module, nn.Identity):
                    self._handles.append(module.register_forward_pre_hook(self._pre(stage, name)))
                    self._handles.append(module.register_forward_hook(self._post(stage, name)))
                    if name == "stereo":  # its neck runs through `features`, outside the stereo forward
                        neck = getattr(module, "neck", None)
                        if isinstance(neck, nn.Module):
                            self._handles.append(neck.register_forward_pre_hook(self._pre(stage, "stereo.neck")))
                            self._handles.append(neck.register_forward_hook(self._post(stage, "stereo.neck")))
        return self

    def __exit__(self, *exc) -> None:
        for h in self._handles:
            h.remove()
        self._handles.clear()

    def _pre(self, stage: str, name: str):
        def hook(module, args):
            self._open[name] = self.clock.now()
        return hook

    def _post(self, stage: str, name: str):
        def hook(module, args, output):
            self._spans.append((stage, self._open.pop(name), self.clock.now()))
        return hook

    def mark(self):
        return self.clock.now()

    def pop(self) -> dict[str, float]:
        """The stages' ms of everything timed since the last pop (synchronizes a GPU first)."""
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        out = {stage: 0.0 for stage in STAGES}
        for stage, start, end in self._spans:
            out[stage] += self.clock.elapsed_ms(start, end)
        self._spans.clear()
        return out


@torch.no_grad()
def stage_latency(model: nn.Module, batch, *, device: torch.device, warmup: int = 3, repeats: int = 10) -> dict[str, Any]:
    """Median ms per stage, network, post-processing and end to end, and FPS, at the batch of `batch`."""
    model.eval()
    batch = batch.to(device)
    timer = StageTimer(model, device)
    rows: list[dict[str, float]] = []
    memory = None
    temporal = bool(getattr(model, "is_temporal", False))
    with timer:
        for i in range(warmup + repeats):
            t0 = timer.mark()
            out = model(batch, memory=memory) if temporal else model(batch)
            t1 = timer.mark()
            model.head.decode(out.head_out)
            t2 = timer.mark()
            memory = out.memory if temporal else None
            stages = timer.pop()
            if i >= warmup:
                stages["network"] = timer.clock.elapsed_ms(t0, t1)
                stages[DECODE] = timer.clock.elapsed_ms(t1, t2)
                stages["end to end"] = timer.clock.elapsed_ms(t0, t2)
                rows.append(stages)
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    batch_size = int(batch.images.shape[0])
    med["fps"] = 1000.0 * batch_size / med["end to end"] if med["end to end"] > 0 else float("inf")
    med["other (in the network, outside the stages)"] = max(0.0, med["network"] - sum(med[s] for s in STAGES))
    return med

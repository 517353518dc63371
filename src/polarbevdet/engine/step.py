"""One optimiser step: micro-batches → forward/loss (autocast) → backward (DDP sync on the last) → clip →
AdamW → EMA. Everything a step needs is an explicit argument; the temporal memory goes in and comes out.

Normalisation across micro-batches and processes: the heatmap focal loss of every micro-batch is divided
by the mean number of heatmap peaks over all micro-batches of the step on all ranks (the authors'
`reduce_mean(num_pos)`), and each micro-batch's objective is divided by the number of micro-batches.
DistributedDataParallel averages gradients over ranks. Hence R ranks × A micro-batches of size b give
the same update as 1 rank × (R·A) micro-batches of size b (BatchNorm sees b samples either way).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import torch
from torch import nn

from polarbevdet.data.loading.batch import Batch
from polarbevdet.engine.distributed import DistContext
from polarbevdet.engine.ema import ModelEMA


class TrainingDiverged(RuntimeError):
    """A loss term or the gradient norm became NaN/inf; the message names it and the step."""

    exit_code = 3


class TrainingInterrupted(KeyboardInterrupt):
    """A run stopped by SIGINT / SIGTERM after checkpointing the step it was in (a KeyboardInterrupt, so every
    caller that cleans up after Ctrl-C cleans up after this too)."""

    def __init__(self, *, signal_name: str, step: int, checkpoint: Any) -> None:
        super().__init__(signal_name)
        self.signal_name = signal_name
        self.step = step
        self.checkpoint = checkpoint

    @property
    def exit_code(self) -> int:
        from polarbevdet.utils.signals import EXIT_CODES

        return EXIT_CODES.get(self.signal_name, 130)


@dataclass
class StepResult:
    losses: dict[str, float]  # mean over micro-batches of each weighted term
    total: float
    grad_norm: float
    samples: int  # on this rank
    skipped: bool = False  # fp16 loss scaler skipped the update (inf/NaN gradients)
    memory: Any = None


@dataclass
class StepOptions:
    amp_dtype: torch.dtype | None = None  # autocast dtype, None = full precision
    grad_clip: float = 0.0
    use_history: bool = True
    velocity_weight: float | None = None  # this step's velocity-loss weight (the phase's; None: the head's own)
    # a static fp16 loss scale: the scale of the next step (engine.schedule.Fp16ScaleSchedule); None = the
    # scaler's own dynamic update
    next_loss_scale: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def unwrap(model: nn.Module) -> nn.Module:
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def _autocast(device: torch.device, dtype: torch.dtype | None):
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


def heatmap_normalizer(core, micro: Sequence[Batch], ctx: DistContext) -> torch.Tensor | None:
    """Mean number of heatmap peaks per micro-batch over the step's micro-batches on all ranks (`core`: a
    `model.detector.BEVDetector`; None without a head)."""
    peaks = [core.heatmap_peaks(b) for b in micro]
    if any(p is None for p in peaks):
        return None
    counts = torch.stack(peaks).sum()
    reduce_device = ctx.device if ctx.device.type == "cuda" else torch.device("cpu")
    total = ctx.all_reduce_sum(counts.to(reduce_device).reshape(1))
    return (total / (len(micro) * ctx.world_size)).reshape(())


def optimizer_step(
    *,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler | None,
    ema: ModelEMA | None,
    micro_batches: Sequence[Batch],
    step: int,
    ctx: DistContext,
    options: StepOptions,
    memory: Any = None,
) -> StepResult:
    core = unwrap(model)  # a model.detector.BEVDetector (its memory is None for single-frame models)
    norm = heatmap_normalizer(core, micro_batches, ctx)
    optimizer.zero_grad(set_to_none=True)
    sums: dict[str, float] = {}
    n_micro = len(micro_batches)
    samples = 0
    for i, batch in enumerate(micro_batches):
        last = i == n_micro - 1
        sync = model.no_sync() if (ctx.distributed and not last and hasattr(model, "no_sync")) \
            else contextlib.nullcontext()
        with sync:
            with _autocast(ctx.device, options.amp_dtype):
                out = model(batch, memory=memory, use_history=options.use_history)
                losses = core.loss(batch, out, heatmap_normalizer=norm, velocity_weight=options.velocity_weight)
            memory = getattr(out, "memory", None)
            values = torch.stack([v.detach().float() for v in losses.values()])  # terms
            bad = not bool(torch.isfinite(values).all())
            if ctx.any(bad):
                name, value = _first_bad(losses)
                raise TrainingDiverged(f"step {step}: loss term '{name}' is {value} (non-finite); training stopped")
            objective = sum(losses.values()) / n_micro
            if scaler is not None:
                scaler.scale(objective).backward()
            else:
                objective.backward()
        for name, v in zip(losses, values.tolist()):
            sums[name] = sums.get(name, 0.0) + v / n_micro
        samples += len(batch.sample_tokens)
    if scaler is not None:
        scaler.unscale_(optimizer)
    params = [p for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
    max_norm = options.grad_clip if options.grad_clip > 0 else math.inf
    grad_norm = float(torch.nn.utils.clip_grad_norm_(params, max_norm))
    skipped = False
    if scaler is not None:
        skipped = ctx.any(not math.isfinite(grad_norm))  # GradScaler.step skips such a step (inf/NaN gradients)
        scaler.step(optimizer)
        if options.next_loss_scale is not None:
            scaler.update(float(options.next_loss_scale))  # static: the authors' scale, never lowered on a skip
        else:
            scaler.update()
    else:
        if ctx.any(not math.isfinite(grad_norm)):
            raise TrainingDiverged(f"step {step}: the gradient norm is {grad_norm} (non-finite); training stopped")
        optimizer.step()
    if ema is not None and not skipped:
        ema.update(core, step)
    total = float(sum(sums.values()))
    return StepResult(losses=sums, total=total, grad_norm=grad_norm, samples=samples, skipped=skipped,
                      memory=_detach_memory(memory))


def _first_bad(losses: dict[str, torch.Tensor]) -> tuple[str, float]:
    for name, v in losses.items():
        value = float(v.detach().float())
        if not math.isfinite(value):
            return name, value
    return "total", float("nan")


def _detach_memory(memory: Any) -> Any:
    if memory is None:
        return None
    return memory.detached() if hasattr(memory, "detached") else memory

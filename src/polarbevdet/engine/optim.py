"""Optimiser and learning-rate schedule of the training engine.

AdamW over every trainable parameter with one weight decay for all of them (as mmcv's default optimiser
constructor in the authors' configs). The schedule is a pure function of the step, `lr_at(step, ...)`, set
on the parameter groups before every optimiser step, so a resumed run needs no scheduler state:
- `constant`: the peak lr throughout (authors);
- `cosine`: half-cosine from the peak to `min_lr_ratio · peak` over the whole run;
- `linear_tail`: the peak, then a linear decay to `min_lr_ratio · peak` over the last `decay_fraction`;
all after an optional linear warm-up over `warmup_steps` (from peak / warmup_steps to the peak), capped at
`warmup_max_fraction` of the run's steps (`effective_warmup`), so that a short run still reaches its peak and
its tail.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from polarbevdet.engine.config import OptimConfig


def build_optimizer(model: nn.Module, cfg: OptimConfig, *, lr: float) -> torch.optim.AdamW:
    """AdamW; the fused kernel (one kernel per parameter instead of about ten) where torch has it for every
    parameter (float32 on the CPU or CUDA): the same update up to float rounding, and a tiny model's optimiser step
    drops from 10 to 2.5 ms on 2 CPU cores (docs/results.md §1.9). A resumed run keeps the kind it was saved
    with (the flag is part of the optimiser state)."""
    params = [p for p in model.parameters() if p.requires_grad]
    fused = bool(params) and all(p.device.type in ("cpu", "cuda") and p.dtype == torch.float32 for p in params)
    return torch.optim.AdamW(params, lr=lr, betas=tuple(cfg.betas), eps=cfg.eps, weight_decay=cfg.weight_decay,
                             fused=True if fused else None)


def effective_warmup(cfg: OptimConfig, total_steps: int) -> int:
    """Warm-up steps of a run of `total_steps`: `warmup_steps`, at most `warmup_max_fraction` of the run."""
    return min(int(cfg.warmup_steps), int(cfg.warmup_max_fraction * max(1, int(total_steps))))


def lr_at(step: int, *, total_steps: int, peak: float, cfg: OptimConfig) -> float:
    """Learning rate of optimiser step `step` (0-based) of a run of `total_steps` steps."""
    total = max(1, int(total_steps))
    warmup = effective_warmup(cfg, total)
    if warmup and step < warmup:
        return peak * (step + 1) / warmup
    floor = cfg.min_lr_ratio * peak
    if cfg.schedule == "constant":
        return peak
    if cfg.schedule == "cosine":
        start = min(warmup, total - 1)
        t = (step - start) / max(1, total - 1 - start)
        return floor + 0.5 * (peak - floor) * (1.0 + math.cos(math.pi * min(1.0, max(0.0, t))))
    # linear_tail
    tail = int(round(cfg.decay_fraction * total))
    begin = total - tail
    if tail <= 0 or step < begin:
        return peak
    t = (step - begin + 1) / tail
    return peak + (floor - peak) * min(1.0, t)


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr

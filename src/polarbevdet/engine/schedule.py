"""The paper's schedule on any number of processes, and the resolved run `train --dry-run` prints.

- Batch (`resolve_batch`): a recipe with `total_batch` (paper-24e / paper-60e: the authors' 4 GPUs x 8 = 32)
  trains with total_batch / (P x accumulate) samples per process on P processes; where that does not divide it
  is a one-line error naming the `--batch-size` / `train.accumulate` to pass. An explicit `--batch-size` clears
  `total_batch`: the total batch is then batch x accumulate x P and the lr follows the linear rule
  (`engine.config.learning_rate`).
- Samples, not steps: the EMA warm-up of the paper recipes is 2000 iterations *of 32 samples*
  (`EMAConfig.warmup_batch`), so at another total batch it spans as many samples (`ema_warmup_steps`); the
  single-frame phase is counted in epochs, i.e. in samples, already. Their share of the run does not change
  with P.
- fp16 loss scale (`Fp16ScaleSchedule`): "dynamic" is torch's GradScaler; "authors" is their
  WarmupFp16OptimizerHook (Yzichen/PolarBEVDet, a8ad934): a static scale of 1.0 for the first
  879 // 4 = 219 iterations of 32 samples (a quarter epoch; a scale of 512 overflowed early in training), then a
  static 512; a step with inf/NaN gradients is skipped and the scale is not lowered. (Their hook uses 512 for
  iteration 0, before its first update; here the warm-up scale starts at step 0.)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from polarbevdet.engine.config import TrainConfig
from polarbevdet.errors import UserError

AUTHORS_TOTAL_BATCH = 32  # 4 GPUs x 8 samples
AUTHORS_ITERS_PER_EPOCH = 879  # 28130 nuScenes train samples // 32
FP16_WARMUP_SAMPLES = AUTHORS_ITERS_PER_EPOCH // 4 * AUTHORS_TOTAL_BATCH  # 219 iterations of 32
FP16_WARMUP_SCALE, FP16_SCALE = 1.0, 512.0


def _divisors(n: int) -> list[int]:
    return [d for d in range(1, n + 1) if n % d == 0]


def resolve_batch(cfg: TrainConfig, world_size: int) -> TrainConfig:
    """`cfg` with `batch_size` per process resolved from `total_batch` for `world_size` processes (see above)."""
    if cfg.total_batch is None:
        return cfg
    per = cfg.total_batch / (world_size * cfg.accumulate)
    if per != int(per) or per < 1:
        fits = ", ".join(str(d) for d in _divisors(cfg.total_batch // cfg.accumulate)
                         if cfg.total_batch % cfg.accumulate == 0) or "none"
        raise UserError(f"the {cfg.recipe} recipe's total batch of {cfg.total_batch} does not split over {world_size} "
                        f"process(es) x train.accumulate={cfg.accumulate}: run on {fits} process(es), or pass "
                        f"--batch-size B to train with a total batch of {world_size} x {cfg.accumulate} x B (the lr "
                        "scales linearly with it)")
    return dataclasses.replace(cfg, batch_size=int(per))


def ema_warmup_steps(cfg: TrainConfig, world_size: int) -> int:
    """The EMA warm-up in optimiser steps of this run: `ema.warmup_steps`, or as many samples as
    warmup_steps x warmup_batch when `ema.warmup_batch` is set."""
    e = cfg.ema
    if e.warmup_batch is None:
        return int(e.warmup_steps)
    total = cfg.batch_size * cfg.accumulate * world_size
    return max(1, round(e.warmup_steps * e.warmup_batch / total))


@dataclass(frozen=True)
class Fp16ScaleSchedule:
    """The authors' static fp16 loss scale: `warmup_scale` for the first `warmup_steps` steps, then `scale`."""

    warmup_steps: int
    warmup_scale: float = FP16_WARMUP_SCALE
    scale: float = FP16_SCALE

    def scale_at(self, step: int) -> float:
        return self.warmup_scale if step < self.warmup_steps else self.scale

    @staticmethod
    def authors(total_batch: int) -> "Fp16ScaleSchedule":
        """219 iterations of 32 samples at the authors' batch, as many samples at another one."""
        return Fp16ScaleSchedule(warmup_steps=max(1, round(FP16_WARMUP_SAMPLES / total_batch)))


def resolved_run(*, preset: str, model_cfg, train_cfg: TrainConfig, world_size: int, samples: int,
                 batches_per_epoch: int, device: str) -> dict[str, Any]:
    """What a run of `world_size` processes will do (`train --dry-run`): batch, lr, lengths, EMA, phases, AMP,
    the fp16 loss scale and the precision policy."""
    from polarbevdet.engine.config import learning_rate, total_batch, total_steps
    from polarbevdet.engine.optim import effective_warmup
    from polarbevdet.model.precision import policy_rows

    cfg = train_cfg
    steps = total_steps(cfg, batches_per_epoch)
    iters_per_epoch = batches_per_epoch // cfg.accumulate
    total = total_batch(cfg, world_size)
    ema_steps = ema_warmup_steps(cfg, world_size)
    temporal = int(getattr(model_cfg.temporal, "history_frames", 0)) > 0
    single_steps = cfg.single_frame_epochs * iters_per_epoch if temporal else steps
    amp = {"off": "off (float32)", "bf16": "bf16", "fp16": "fp16 with a loss scaler",
           "auto": "bf16 on a CUDA device that supports it, else fp16 with a loss scaler; off on the CPU"}[cfg.amp]
    doc: dict[str, Any] = {
        "preset": preset, "recipe": cfg.recipe, "world_size": world_size, "device": device,
        "samples": samples, "batch_per_process": cfg.batch_size, "accumulate": cfg.accumulate, "total_batch": total,
        "peak_lr": learning_rate(cfg, world_size),
        "lr_rule": ("train.optim.lr (fixed)" if cfg.optim.lr is not None else
                    f"{cfg.optim.base_lr:g} x total batch / {cfg.optim.base_batch} (linear)"),
        "schedule": cfg.optim.schedule, "lr_warmup_steps": effective_warmup(cfg.optim, steps),
        "iterations_per_epoch": iters_per_epoch, "epochs": cfg.epochs if cfg.max_steps is None else
        steps / max(1, iters_per_epoch), "total_iterations": steps,
        "ema": None if not cfg.ema.enabled else {
            "momentum": cfg.ema.momentum, "warmup_steps": ema_steps, "warmup_samples": ema_steps * total,
            "warmup_share_of_run": ema_steps / max(1, steps)},
        "single_frame_phase": {
            "epochs": cfg.single_frame_epochs if temporal else "the whole run (no history)",
            "iterations": single_steps, "ends_at_iteration": single_steps if temporal else None,
            "velocity_weight_factor": cfg.single_frame_velocity_weight},
        "amp": cfg.amp, "amp_means": amp, "sync_bn": cfg.sync_bn,
        "fp16_scale": cfg.fp16_scale,
        "precision_policy": policy_rows(),
    }
    if cfg.fp16_scale == "authors":
        sched = Fp16ScaleSchedule.authors(total)
        doc["fp16_scale_schedule"] = {"static": True, "until_iteration": sched.warmup_steps,
                                      "warmup_scale": sched.warmup_scale, "scale": sched.scale}
    if iters_per_epoch == 0:
        doc["warning"] = (f"{samples} samples are fewer than one total batch of {total}: no iteration per epoch")
    if not math.isfinite(doc["peak_lr"]):  # pragma: no cover - validated configs
        raise UserError("the resolved learning rate is not finite")
    return doc

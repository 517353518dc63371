"""Training configuration: typed dataclasses, named recipes, `train.key=value` overrides.

A run is (model config, train config). The model config comes from `polarbevdet.model.presets`;
the train config from a recipe here. `split_overrides` routes `--set` items: keys starting with `train.`
go to the `TrainConfig`, all others to the model config.

Recipes (facts §2 "Optimization", the authors' `r50_704x256_24e.py` / `_60e.py`):
- `paper-24e`: AdamW, lr 1e-4 at a total batch of 32 scaled linearly with the real total batch
  (batch × accumulation × processes; by default the recipe keeps the authors' total of 32 on any number of
  processes that divides it, `total_batch`), weight decay 1e-7, constant lr (no warm-up, no decay), gradient-norm
  clipping 5, EMA (momentum 0.001, warm-up 2000 steps: m(x) = 0.999·e^{−(1+x)/2000} + 0.001), the first 4
  epochs single-frame (velocity weight 0.2; temporal history filled from the current frame), 24 epochs,
  mixed precision on CUDA. The EMA warm-up is counted in samples (2000 iterations of 32), so its share of the
  run does not change with the total batch; so is the single-frame phase (epochs).
- `paper-60e`: the same for 60 epochs with weight decay 1e-2.
- `tiny-cpu`: what makes the tiny presets learn fast on 2 CPU cores (scripts/learn_synthetic.py): a much
  higher lr with warm-up and a linear tail, batch 4, and for temporal models 4 interleaved stream groups
  (`stream_groups`: at batch 4 one group shows every step of a ten-step window the same 4 scenes, and the
  temporal model learned detection and velocity far more slowly, docs/results.md §1.3-1.4); everything else as the
  authors.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Callable, Literal, Sequence

from polarbevdet.errors import UserError
from polarbevdet.utils import typed_config

Schedule = Literal["constant", "cosine", "linear_tail"]
AmpMode = Literal["auto", "off", "bf16", "fp16"]
Fp16Scale = Literal["dynamic", "authors"]


@dataclass
class OptimConfig:
    lr: float | None = None  # absolute learning rate; None -> base_lr · total_batch / base_batch
    base_lr: float = 1e-4  # the authors' 2e-4 / 64 · 32
    base_batch: int = 32  # total batch the base_lr belongs to (4 GPUs x 8)
    weight_decay: float = 1e-7  # 24-epoch ablations 1e-7, 60 epochs 1e-2
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    grad_clip: float = 5.0  # max global gradient norm; 0 = no clipping
    schedule: Schedule = "constant"  # authors: constant (lr_config=None)
    warmup_steps: int = 0  # linear warm-up from 0
    # a short run's warm-up is capped at this fraction of its steps (a 30-step run of a 100-step warm-up recipe
    # would otherwise never reach its peak nor decay); runs of warmup_steps / fraction steps or more are unchanged
    warmup_max_fraction: float = 0.25
    decay_fraction: float = 0.2  # linear_tail: linear decay to min_lr_ratio over the last fraction of steps
    min_lr_ratio: float = 0.0


@dataclass
class EMAConfig:
    enabled: bool = True
    momentum: float = 0.001  # final update weight (decay 0.999)
    warmup_steps: int = 2000  # m(x) = (1 - momentum)·exp(-(1 + x) / warmup_steps) + momentum
    # the total batch `warmup_steps` is counted at (paper recipes: the authors' 32): at another total batch the
    # warm-up spans the same number of samples (engine.schedule.ema_warmup_steps); None = in steps, any batch
    warmup_batch: int | None = None


@dataclass
class TrainConfig:
    recipe: str = "custom"
    epochs: int = 24
    # the run's length in optimiser steps; None = epochs x batches per epoch / accumulate. Set by --max-steps and
    # stored with the run, so that --resume keeps it unless it is changed on purpose
    max_steps: int | None = None
    batch_size: int = 8  # samples per process and micro-step (resolved from total_batch when that is set)
    # the total batch the recipe is sized for (paper recipes: the authors' 4 GPUs x 8 = 32): samples per process =
    # total_batch / (processes x accumulate), a one-line error when that does not divide; an explicit
    # --batch-size clears it (engine.schedule.resolve_batch). None = batch_size per process, any process count
    total_batch: int | None = None
    accumulate: int = 1  # micro-steps per optimiser step (gradient accumulation)
    seed: int = 0  # model init, data order and augmentation
    amp: AmpMode = "auto"  # auto: bf16 on CUDA when supported, else fp16 with a loss scaler; off on the CPU
    # fp16 loss scale: "dynamic" (torch GradScaler) or "authors" (their WarmupFp16OptimizerHook: a static 1.0 for
    # the first quarter epoch of the authors' run, 879 // 4 iterations of 32 samples, then a static 512)
    fp16_scale: Fp16Scale = "dynamic"
    # authors' SequentialControlHook: the first epochs run without history and with the velocity loss x 0.2;
    # a single-frame model (no history) stays in that phase for the whole run
    single_frame_epochs: int = 4
    single_frame_velocity_weight: float = 0.2
    log_every: int = 10  # steps between metrics.jsonl lines
    checkpoint_every: int = 500  # steps between checkpoints (and one at the end)
    keep_checkpoints: int = 3  # newest checkpoints kept in run_dir/checkpoints
    workers: int = -1  # DataLoader workers per process; -1 = auto (engine.resources)
    threads: int = -1  # intra-op threads per process; -1 = auto
    prefetch_factor: int = 2
    # MiB per data process of warped images and depth maps kept when their augmentation repeats
    # (polarbevdet.data.loading.decoded_cache; identical values); 0 = off
    data_cache_mib: int = 0
    seq_split_num: int = 2  # temporal models: each scene streamed as this many sequences per epoch (authors: 2)
    # temporal models: sequence streams interleaved per batch slot, each with its own memory, so that consecutive
    # steps hold different sequences (data.sequence_sampler.InterleavedStreams); 1 = the authors' (64 slots)
    stream_groups: int = 1
    sync_bn: bool = False  # SyncBatchNorm across processes (CUDA only)
    tensorboard: bool = True  # event files in RUN_DIR/tensorboard when the tensorboard package is installed
    optim: OptimConfig = field(default_factory=OptimConfig)
    ema: EMAConfig = field(default_factory=EMAConfig)


# ------------------------------------------------------------------------------------------------ recipes
def paper_24e() -> TrainConfig:
    cfg = TrainConfig(recipe="paper-24e", total_batch=32)
    cfg.ema.warmup_batch = 32
    return cfg


def paper_60e() -> TrainConfig:
    cfg = paper_24e()
    cfg.recipe, cfg.epochs = "paper-60e", 60
    cfg.optim.weight_decay = 1e-2
    return cfg


def tiny_cpu() -> TrainConfig:
    cfg = TrainConfig(recipe="tiny-cpu", epochs=6, batch_size=4, single_frame_epochs=1, stream_groups=4,
                      log_every=10, checkpoint_every=200, data_cache_mib=2048)
    cfg.optim = OptimConfig(lr=2e-3, weight_decay=1e-2, grad_clip=10.0, schedule="linear_tail",
                            warmup_steps=100, decay_fraction=0.2)
    cfg.ema = EMAConfig(enabled=True, momentum=0.002, warmup_steps=300)
    return cfg


RECIPES: dict[str, Callable[[], TrainConfig]] = {
    "paper-24e": paper_24e,
    "paper-60e": paper_60e,
    "tiny-cpu": tiny_cpu,
}


def default_recipe(model_preset: str) -> str:
    """The recipe a model preset trains with unless `--recipe` says otherwise."""
    return "tiny-cpu" if model_preset.startswith("tiny") else "paper-24e"


def get_recipe(name: str) -> TrainConfig:
    if name not in RECIPES:
        raise UserError(f"unknown training recipe '{name}'; expected one of: {', '.join(RECIPES)}")
    return validate_train_config(RECIPES[name]())


# ------------------------------------------------------------------------------------------ validation
def validate_train_config(cfg: TrainConfig) -> TrainConfig:
    def positive(name: str, value: float, *, zero_ok: bool = False) -> None:
        if value < 0 or (value == 0 and not zero_ok):
            raise UserError(f"train.{name}={value}: expected a {'non-negative' if zero_ok else 'positive'} value")

    positive("epochs", cfg.epochs)
    if cfg.max_steps is not None:
        positive("max_steps", cfg.max_steps)
    positive("batch_size", cfg.batch_size)
    if cfg.total_batch is not None:
        positive("total_batch", cfg.total_batch)
    positive("accumulate", cfg.accumulate)
    positive("log_every", cfg.log_every)
    positive("checkpoint_every", cfg.checkpoint_every)
    positive("data_cache_mib", cfg.data_cache_mib, zero_ok=True)
    positive("keep_checkpoints", cfg.keep_checkpoints)
    positive("prefetch_factor", cfg.prefetch_factor)
    positive("seq_split_num", cfg.seq_split_num)
    positive("stream_groups", cfg.stream_groups)  # with accumulate > 1 a temporal run refuses it (engine.setup)
    positive("single_frame_epochs", cfg.single_frame_epochs, zero_ok=True)
    positive("single_frame_velocity_weight", cfg.single_frame_velocity_weight, zero_ok=True)
    if not 0 <= cfg.seed < 2**63:
        raise UserError(f"train.seed={cfg.seed}: expected an integer in [0, 2^63)")
    for name in ("workers", "threads"):
        if getattr(cfg, name) < -1:
            raise UserError(f"train.{name}={getattr(cfg, name)}: expected -1 (auto) or a count >= 0")
    if cfg.threads == 0:
        raise UserError("train.threads=0: expected -1 (auto) or at least 1 thread")
    o = cfg.optim
    if o.lr is not None:
        positive("optim.lr", o.lr)
    positive("optim.base_lr", o.base_lr)
    positive("optim.base_batch", o.base_batch)
    positive("optim.weight_decay", o.weight_decay, zero_ok=True)
    positive("optim.grad_clip", o.grad_clip, zero_ok=True)
    positive("optim.warmup_steps", o.warmup_steps, zero_ok=True)
    if not 0.0 < o.warmup_max_fraction <= 1.0:
        raise UserError(f"train.optim.warmup_max_fraction={o.warmup_max_fraction}: expected a number in (0, 1]")
    positive("optim.eps", o.eps)
    if not all(0.0 <= b < 1.0 for b in o.betas):
        raise UserError(f"train.optim.betas={o.betas}: expected two numbers in [0, 1)")
    if not 0.0 <= o.decay_fraction <= 1.0 or not 0.0 <= o.min_lr_ratio <= 1.0:
        raise UserError("train.optim.decay_fraction and min_lr_ratio: expected numbers in [0, 1]")
    e = cfg.ema
    if not 0.0 < e.momentum <= 1.0:
        raise UserError(f"train.ema.momentum={e.momentum}: expected a number in (0, 1]")
    positive("ema.warmup_steps", e.warmup_steps)
    if e.warmup_batch is not None:
        positive("ema.warmup_batch", e.warmup_batch)
    return cfg


# ------------------------------------------------------------------------------------ overrides, JSON
def split_overrides(items: Sequence[str]) -> tuple[list[str], list[str]]:
    """`--set` items -> (model overrides, train overrides without the `train.` prefix)."""
    model, train = [], []
    for item in items:
        key = item.split("=", 1)[0].strip()
        if key == "train" or key.startswith("train."):
            train.append(item.strip()[len("train."):] if key != "train" else item)
        else:
            model.append(item)
    return model, train


def apply_train_overrides(cfg: TrainConfig, overrides: Sequence[str]) -> TrainConfig:
    return validate_train_config(typed_config.apply_overrides(cfg, overrides, what="the train config"))


def train_config_to_dict(cfg: TrainConfig) -> dict[str, Any]:
    return typed_config.to_dict(cfg)


def train_config_from_dict(data: Any) -> TrainConfig:
    return validate_train_config(typed_config.from_dict(TrainConfig, data, what="train config"))


def train_config_to_json(cfg: TrainConfig) -> str:
    return json.dumps(train_config_to_dict(cfg), indent=2)


def total_batch(cfg: TrainConfig, world_size: int) -> int:
    """Samples per optimiser step over all processes."""
    return cfg.batch_size * cfg.accumulate * world_size


def total_steps(cfg: TrainConfig, batches_per_epoch: int) -> int:
    """The run's length in optimiser steps: `max_steps` when set (N means N, whatever the epochs), else the
    epochs' micro-batches over the accumulation."""
    if cfg.max_steps is not None:
        return int(cfg.max_steps)
    return cfg.epochs * int(batches_per_epoch) // cfg.accumulate


def sampler_epochs(cfg: TrainConfig, batches_per_epoch: int) -> int:
    """Epochs the batch sampler must span so that `total_steps` never runs out of batches (each epoch's order
    depends only on the seed and the epoch, so spanning more epochs changes no earlier batch)."""
    micro = total_steps(cfg, batches_per_epoch) * cfg.accumulate
    return max(cfg.epochs if cfg.max_steps is None else 1, -(-micro // max(1, int(batches_per_epoch))))


def run_length_text(cfg: TrainConfig, steps: int) -> str:
    """How the run's length was given, for messages: '30 steps (--max-steps)' or '24 epochs = 528 steps'."""
    if cfg.max_steps is not None:
        return f"{steps} steps (--max-steps)"
    return f"{cfg.epochs} epoch(s) = {steps} steps"


def learning_rate(cfg: TrainConfig, world_size: int) -> float:
    """The peak learning rate: `optim.lr`, or the authors' linear scaling of `base_lr` with the total batch."""
    o = cfg.optim
    if o.lr is not None:
        return float(o.lr)
    return o.base_lr * total_batch(cfg, world_size) / o.base_batch

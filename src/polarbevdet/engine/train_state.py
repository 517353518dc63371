"""A training run's state in a checkpoint: what `write_checkpoint` stores and `restore_checkpoint` puts back.

The payload (`TrainState`, in the file format of `polarbevdet.checkpoint`, loadable with `torch.load(weights_only=True)`):
    preset, model_config (JSON text), train_config (JSON text), step (optimiser steps done), epoch,
    micro_batches (the data position), elapsed_s (training time of every session), world_size,
    model (state dict), ema (state dict or None), optimizer, scaler (or None), memory (temporal models: every
    rank's memories, one state dict per stream group, or None), rng {torch, cuda, numpy, python}.
Everything a step depends on is either here or a pure function of (seed, step), which is what makes `--resume`
bitwise exact (engine.loop).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from polarbevdet.checkpoint import (Checkpoint, capture_rng, checkpoint_name, prune_checkpoints, restore_rng,
                                           save_checkpoint)
from polarbevdet.engine.config import TrainConfig, train_config_to_dict
from polarbevdet.engine.distributed import DistContext
from polarbevdet.engine.rundir import RunDir
from polarbevdet.engine.setup import config_difference
from polarbevdet.engine.step import unwrap
from polarbevdet.errors import UserError


@dataclass
class TrainState:
    """Everything of a training run a checkpoint holds, and the one definition of its payload's keys.

    `to_payload()` is what `checkpoint.save_checkpoint` writes (plain containers and tensors, loadable with
    `torch.load(weights_only=True)`); `from_payload` reads it back with one-line errors for what is missing."""

    preset: str
    model_config: str  # JSON text (model.config.config_to_json)
    train_config: str  # JSON text (engine.config.train_config_to_dict)
    step: int  # optimiser steps done
    epoch: int
    micro_batches: int  # the data position: micro-batches consumed
    elapsed_s: float  # training time of every session so far
    world_size: int
    model: dict[str, Any]  # state dict
    optimizer: dict[str, Any]
    rng: dict[str, Any]  # engine's checkpoint.capture_rng
    ema: dict[str, Any] | None = None
    scaler: dict[str, Any] | None = None
    memory: list | None = None  # temporal models: per rank, one state dict per stream group (gather_memories)

    KEYS: ClassVar[tuple[str, ...]] = ("preset", "model_config", "train_config", "step", "epoch", "micro_batches", "elapsed_s", "world_size",
                                        "model", "optimizer", "rng", "ema", "scaler", "memory")
    REQUIRED: ClassVar[tuple[str, ...]] = ("preset", "model_config", "step", "model", "optimizer", "rng")

    def to_payload(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.KEYS}

    @classmethod
    def from_payload(cls, payload: dict[str, Any], *, source: str) -> "TrainState":
        missing = [k for k in cls.REQUIRED if payload.get(k) is None]
        if missing:
            raise UserError(f"{source}: not a training checkpoint that --resume can continue (no "
                            f"{', '.join(missing)}; a converted or exported file starts a run with --init-from)")
        return cls(preset=str(payload["preset"]), model_config=payload["model_config"],
                   train_config=payload.get("train_config") or "{}", step=int(payload["step"]),
                   epoch=int(payload.get("epoch", 0)), micro_batches=int(payload.get("micro_batches", 0)),
                   elapsed_s=float(payload.get("elapsed_s", 0.0)), world_size=int(payload.get("world_size", 1)),
                   model=payload["model"], optimizer=payload["optimizer"], rng=payload["rng"],
                   ema=payload.get("ema"), scaler=payload.get("scaler"), memory=payload.get("memory"))


def write_checkpoint(run: RunDir, ctx: DistContext, *, step: int, epoch: int, accumulate: int, model, optimizer,
                     ema, scaler, memories: list, preset: str, model_cfg, train_cfg: TrainConfig, elapsed: float,
                     keep: int) -> Path:
    """Rank 0 writes the run's state after `step` (every rank's temporal memories gathered first)."""
    from polarbevdet.model.config import config_to_json

    path = run.checkpoints / checkpoint_name(step)
    gathered = gather_memories(memories, ctx)  # every rank's temporal memories (None for single-frame models)
    if ctx.is_main:
        state = TrainState(preset=preset, model_config=config_to_json(model_cfg),
                           train_config=json.dumps(train_config_to_dict(train_cfg)), step=step, epoch=epoch,
                           micro_batches=step * accumulate, elapsed_s=elapsed, world_size=ctx.world_size,
                           model=unwrap(model).state_dict(), optimizer=optimizer.state_dict(), rng=capture_rng(),
                           ema=ema.state_dict() if ema is not None else None,
                           scaler=scaler.state_dict() if scaler is not None else None, memory=gathered)
        save_checkpoint(path, state.to_payload())
        prune_checkpoints(run.checkpoints, keep=keep)
        run.write_curves()
    ctx.barrier()
    return path


def restore_checkpoint(ckpt: Checkpoint, *, model, optimizer, ema, scaler, preset: str, model_cfg,
                       ctx: DistContext, groups: int) -> tuple[int, float, list]:
    """Put a checkpoint's state back; (step, training seconds so far, the stream groups' memories)."""
    p = TrainState.from_payload(ckpt.payload, source=str(ckpt.path))
    if p.preset != preset:
        raise UserError(f"{ckpt.path}: a checkpoint of preset '{p.preset}', this run is '{preset}'")
    diff = config_difference(ckpt.model_config(), model_cfg)
    if diff:
        raise UserError(f"{ckpt.path}: its model config differs from the run's at {diff}")
    if p.world_size != ctx.world_size:
        raise UserError(f"{ckpt.path}: written by {p.world_size} process(es); resume with the same number "
                        f"(got {ctx.world_size}) so that the data order continues exactly")
    from polarbevdet.model.weights import load_weights

    load_weights(model, p.model, source=str(ckpt.path))
    try:
        optimizer.load_state_dict(p.optimizer)
        if ema is not None and p.ema is not None:
            ema.load_state_dict(p.ema)
    except (KeyError, RuntimeError, ValueError) as exc:
        raise UserError(f"{ckpt.path}: its optimiser or EMA state does not fit this model "
                        f"({str(exc).strip().splitlines()[0]})") from None
    if scaler is not None and p.scaler is not None:
        scaler.load_state_dict(p.scaler)
    restore_rng(p.rng)
    memories: list = [None] * groups
    if p.memory is not None:
        from polarbevdet.model.temporal.memory import TemporalMemory

        mine = p.memory[ctx.rank]
        states = mine if isinstance(mine, list) else [mine]  # one memory per stream group; a dict: one group
        if len(states) != groups:
            raise UserError(f"{ckpt.path}: holds the memories of {len(states)} stream group(s); this run has "
                            f"train.stream_groups={groups}")
        memories = [None if s is None else TemporalMemory.from_state_dict(s).to(ctx.device) for s in states]
    return p.step, p.elapsed_s, memories


def gather_memories(memories: list, ctx: DistContext) -> list | None:
    """[rank 0's memories, rank 1's, ...] on rank 0 (temporal models), else None; a rank's entry is the state dict
    of its one memory, or with several stream groups the list of their state dicts (None: not started yet)."""
    cpu = lambda m: None if m is None else {k: v.detach().cpu() for k, v in m.state_dict().items()}  # noqa: E731
    states = [cpu(m) for m in memories]
    state = None if all(s is None for s in states) else (states[0] if len(states) == 1 else states)
    if not ctx.distributed:
        return None if state is None else [state]
    import torch.distributed as dist

    gathered: list = [None] * ctx.world_size if ctx.is_main else None
    dist.gather_object(state, gathered, dst=0)
    return None if not ctx.is_main or gathered[0] is None else gathered

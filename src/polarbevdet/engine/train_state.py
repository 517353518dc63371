"""A training run's state in a checkpoint: what `write_checkpoint` stores and `restore_checkpoint` puts back.

The payload (engine.checkpoint's file format, loadable with `torch.load(weights_only=True)`):
    preset, model_config (JSON text), train_config (JSON text), step (optimiser steps done), epoch,
    micro_batches (the data position), elapsed_s (training time of every session), world_size,
    model (state dict), ema (state dict or None), optimizer, scaler (or None), memory (temporal models: every
    rank's memories, one state dict per stream group, or None), rng {torch, cuda, numpy, python}.
Everything a step depends on is either here or a pure function of (seed, step), which is what makes `--resume`
bitwise exact (engine.loop).
"""

from __future__ import annotations

import json
from pathlib import Path

from polarbevdet.checkpoint import (Checkpoint, capture_rng, checkpoint_name, prune_checkpoints, restore_rng,
                                           save_checkpoint)
from polarbevdet.engine.config import TrainConfig, train_config_to_dict
from polarbevdet.engine.distributed import DistContext
from polarbevdet.engine.rundir import RunDir
from polarbevdet.engine.setup import config_difference
from polarbevdet.engine.step import unwrap
from polarbevdet.errors import UserError


def write_checkpoint(run: RunDir, ctx: DistContext, *, step: int, epoch: int, accumulate: int, model, optimizer,
                     ema, scaler, memories: list, preset: str, model_cfg, train_cfg: TrainConfig, elapsed: float,
                     keep: int) -> Path:
    """Rank 0 writes the run's state after `step` (every rank's temporal memories gathered first)."""
    from polarbevdet.model.config import config_to_json

    path = run.checkpoints / checkpoint_name(step)
    gathered = gather_memories(memories, ctx)  # every rank's temporal memories (None for single-frame models)
    if ctx.is_main:
        save_checkpoint(path, {
            "preset": preset, "model_config": config_to_json(model_cfg),
            "train_config": json.dumps(train_config_to_dict(train_cfg)), "step": step, "epoch": epoch,
            "micro_batches": step * accumulate, "elapsed_s": elapsed, "world_size": ctx.world_size,
            "model": unwrap(model).state_dict(), "ema": ema.state_dict() if ema is not None else None,
            "optimizer": optimizer.state_dict(), "scaler": scaler.state_dict() if scaler is not None else None,
            "memory": gathered,
            "rng": capture_rng(),
        })
        prune_checkpoints(run.checkpoints, keep=keep)
        run.write_curves()
    ctx.barrier()
    return path


def restore_checkpoint(ckpt: Checkpoint, *, model, optimizer, ema, scaler, preset: str, model_cfg,
                       ctx: DistContext, groups: int) -> tuple[int, float, list]:
    """Put a checkpoint's state back; (step, training seconds so far, the stream groups' memories)."""
    p = ckpt.payload
    if p["preset"] != preset:
        raise UserError(f"{ckpt.path}: a checkpoint of preset '{p['preset']}', this run is '{preset}'")
    diff = config_difference(ckpt.model_config(), model_cfg)
    if diff:
        raise UserError(f"{ckpt.path}: its model config differs from the run's at {diff}")
    if int(p.get("world_size", 1)) != ctx.world_size:
        raise UserError(f"{ckpt.path}: written by {p.get('world_size')} process(es); resume with the same number "
                        f"(got {ctx.world_size}) so that the data order continues exactly")
    from polarbevdet.model.weights import load_weights

    load_weights(model, p.get("model"), source=str(ckpt.path))
    try:
        optimizer.load_state_dict(p["optimizer"])
        if ema is not None and p.get("ema") is not None:
            ema.load_state_dict(p["ema"])
    except (KeyError, RuntimeError, ValueError) as exc:
        raise UserError(f"{ckpt.path}: its optimiser or EMA state does not fit this model "
                        f"({str(exc).strip().splitlines()[0]})") from None
    if scaler is not None and p.get("scaler") is not None:
        scaler.load_state_dict(p["scaler"])
    restore_rng(p["rng"])
    memories: list = [None] * groups
    if p.get("memory") is not None:
        from polarbevdet.model.temporal.memory import TemporalMemory

        mine = p["memory"][ctx.rank]
        states = mine if isinstance(mine, list) else [mine]  # one memory per stream group; a dict: one group
        if len(states) != groups:
            raise UserError(f"{ckpt.path}: holds the memories of {len(states)} stream group(s); this run has "
                            f"train.stream_groups={groups}")
        memories = [None if s is None else TemporalMemory.from_state_dict(s).to(ctx.device) for s in states]
    return int(p["step"]), float(p.get("elapsed_s", 0.0)), memories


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

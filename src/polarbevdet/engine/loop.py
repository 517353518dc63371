"""`run_training`: the whole of `polarbev train` — set-up, resume, the step loop, logging, checkpoints.

    request ─► run dir (new, or --resume) ─► infos ─► DetectionDataset ─► batch sampler ─► DataLoader
            ─► model (seeded) ─► AdamW / EMA / loss scaler ─► [resume: newest valid checkpoint] ─► DDP
            ─► loop: A micro-batches ─► engine.step.optimizer_step ─► metrics.jsonl ─► checkpoint

Bitwise-exact resume: everything a step depends on is restored from the checkpoint (weights, AdamW
state, EMA, loss scaler, RNG states, temporal memory) or is a pure function of (seed, step): the data
order and augmentation (keys carry the epoch), the learning rate, the phase. A run killed at any moment
and resumed therefore ends with the same weights, bit for bit, as one that never stopped (CPU; tested).
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from polarbevdet.engine.checkpoint import (Checkpoint, capture_rng, checkpoint_name, newest_valid_checkpoint,
                                           prune_checkpoints, restore_rng, save_checkpoint)
from polarbevdet.engine.config import (TrainConfig, learning_rate, total_batch, train_config_from_dict,
                                       train_config_to_dict)
from polarbevdet.engine.distributed import DistContext, init_distributed, shutdown_distributed
from polarbevdet.engine.ema import ModelEMA
from polarbevdet.engine.logging import MetricsWindow, TrainReporter
from polarbevdet.engine.optim import build_optimizer, lr_at, set_lr
from polarbevdet.engine.resources import resolve_workers_threads
from polarbevdet.engine.rundir import RunDir
from polarbevdet.engine.setup import TrainData, amp_setup, build_train_data, build_train_model, config_difference
from polarbevdet.engine.step import StepOptions, optimizer_step, unwrap
from polarbevdet.errors import UserError


@dataclass
class TrainRequest:
    preset: str | None  # None on --resume: the run's own
    model_cfg: Any | None  # ModelConfig (None on --resume without --preset)
    train_cfg: TrainConfig | None
    infos: Path  # an info file (infos_<split>.npz)
    dataroot: Path
    run_dir: Path
    max_steps: int | None = None
    max_minutes: float | None = None
    device: str | None = None
    resume: bool = False
    command: list[str] = field(default_factory=list)
    report: bool = True  # progress bar / log lines on rank 0


@dataclass
class TrainSummary:
    run_dir: Path
    step: int
    total_steps: int
    stopped: str  # completed | max_steps | max_minutes
    checkpoint: Path | None
    elapsed_s: float  # training time of the whole run (all sessions)
    samples_per_s: float  # this session, all ranks
    data_wait: float  # this session, fraction of step wall time spent waiting for data
    workers: int
    threads: int
    replica_max_abs_diff: float | None = None  # torchrun: largest weight difference of any rank from rank 0
    peak_rss_mib: float | None = None  # this process's peak resident memory
    peak_worker_rss_mib: float | None = None  # the largest data-loader worker's (finished workers)


def peak_memory_mib() -> tuple[float | None, float | None]:
    """(this process, its largest finished child) peak RSS in MiB (Linux ru_maxrss is in KiB)."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not POSIX
        return None, None
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    return own, (kids or None)


def replica_divergence(model: torch.nn.Module, ctx: DistContext) -> float | None:
    """Largest |w_rank − w_0| over all weights and ranks (a DDP sanity check, run once at the end)."""
    if not ctx.distributed:
        return None
    import torch.distributed as dist

    flat = torch.cat([p.detach().reshape(-1).double() for p in unwrap(model).parameters()])
    gathered = [torch.empty_like(flat) for _ in range(ctx.world_size)]
    dist.all_gather(gathered, flat)
    return float(max((g - gathered[0]).abs().max() for g in gathered))


def run_training(req: TrainRequest) -> TrainSummary:
    ctx = init_distributed(req.device)
    try:
        return _run(req, ctx)
    finally:
        shutdown_distributed()


def _resolve_configs(req: TrainRequest, run: RunDir) -> tuple[str, Any, TrainConfig]:
    from polarbevdet.model.config import config_from_dict

    if not req.resume:
        if req.preset is None or req.model_cfg is None or req.train_cfg is None:
            raise UserError("--preset: name the model preset to train (e.g. tiny-polar)")
        run.check_new()
        return req.preset, req.model_cfg, req.train_cfg
    run.check_resumable()
    doc = run.read_config()
    stored_model = config_from_dict(doc["model"])
    stored_train = train_config_from_dict(doc["train"])
    if req.preset is not None and req.preset != doc.get("preset"):
        raise UserError(f"--resume: {run.config_path} is a run of preset '{doc.get('preset')}', not '{req.preset}'")
    if req.model_cfg is not None:
        diff = config_difference(stored_model, req.model_cfg)
        if diff:
            raise UserError(f"--resume: the model config differs from the run's at {diff}; resume without "
                            "--set, or start a new run")
    train_cfg = stored_train
    if req.train_cfg is not None:  # run-length and machine options may change on resume, nothing else
        diff = config_difference(stored_train, req.train_cfg, ignore=("workers", "threads", "epochs",
                                                                     "log_every", "checkpoint_every",
                                                                     "keep_checkpoints", "prefetch_factor"))
        if diff:
            raise UserError(f"--resume: the train config differs from the run's at train.{diff}; only epochs, "
                            "workers, threads and logging/checkpoint intervals may change on resume")
        train_cfg = req.train_cfg
    return str(doc["preset"]), stored_model, train_cfg


def _run(req: TrainRequest, ctx: DistContext) -> TrainSummary:
    run = RunDir(req.run_dir)
    preset, model_cfg, train_cfg = _resolve_configs(req, run)
    light_data = train_cfg.data_cache_mib > 0 and not model_cfg.augment.image_aug
    workers, threads = resolve_workers_threads(workers=train_cfg.workers, threads=train_cfg.threads,
                                               device_type=ctx.device.type,
                                               local_world_size=ctx.local_world_size, light_data=light_data)
    torch.set_num_threads(threads)
    data: TrainData = build_train_data(model_cfg=model_cfg, train_cfg=train_cfg, infos=req.infos,
                                       dataroot=req.dataroot, ctx=ctx)
    if ctx.is_main and not req.resume:
        run.create()
        run.write_config({
            "preset": preset,
            "model": _model_dict(model_cfg),
            "train": train_config_to_dict(train_cfg),
            "data": {"infos": str(req.infos), "dataroot": str(req.dataroot), "samples": len(data.dataset)},
            "world_size": ctx.world_size, "total_batch": total_batch(train_cfg, ctx.world_size),
            "peak_lr": learning_rate(train_cfg, ctx.world_size), "command": req.command,
            "versions": _versions(),
        })
    ctx.barrier()

    model = build_train_model(model_cfg, preset=preset, train_cfg=train_cfg, ctx=ctx, resume=req.resume)
    peak = learning_rate(train_cfg, ctx.world_size)
    optimizer = build_optimizer(model, train_cfg.optim, lr=peak)
    ema = ModelEMA(model, momentum=train_cfg.ema.momentum, warmup_steps=train_cfg.ema.warmup_steps) \
        if train_cfg.ema.enabled else None
    amp_dtype, scaler = amp_setup(train_cfg.amp, ctx.device)

    micro_per_epoch = data.batches_per_epoch
    total_steps = train_cfg.epochs * micro_per_epoch // train_cfg.accumulate
    if req.max_steps is not None:
        total_steps = min(total_steps, int(req.max_steps))
    if total_steps <= 0:
        raise UserError(f"{req.infos}: {len(data.dataset)} samples give no optimiser step at batch "
                        f"{train_cfg.batch_size} x accumulate {train_cfg.accumulate} x {ctx.world_size} "
                        f"process(es) in {train_cfg.epochs} epoch(s)")

    # one temporal memory per interleaved stream group (`train.stream_groups`); step k is group k mod groups
    step, elapsed_before, memories = 0, 0.0, [None] * data.stream_groups
    ckpt: Checkpoint | None = None
    if req.resume:
        ckpt = newest_valid_checkpoint(run.checkpoints, map_location=ctx.device)
    if ckpt is not None:
        step, elapsed_before, memories = _restore(ckpt, model=model, optimizer=optimizer, ema=ema, scaler=scaler,
                                                  preset=preset, model_cfg=model_cfg, ctx=ctx,
                                                  groups=data.stream_groups)
        if ctx.is_main:
            run.truncate_metrics(after_step=step)
    if step >= total_steps:
        raise UserError(f"--resume: the run is already at step {step} of {total_steps}; raise --epochs or "
                        "--max-steps to train further")

    if ctx.distributed:
        ddp_kwargs = {"device_ids": [ctx.device.index]} if ctx.device.type == "cuda" else {}
        train_model = torch.nn.parallel.DistributedDataParallel(model, **ddp_kwargs)
    else:
        train_model = model
    train_model.train()
    loader = data.loader(start_micro=step * train_cfg.accumulate, workers=workers,
                         prefetch_factor=train_cfg.prefetch_factor, seed=train_cfg.seed)

    reporter = TrainReporter(total_steps=total_steps, start_step=step, enabled=req.report and ctx.is_main)
    reporter.message(f"train {preset}: {len(data.dataset)} samples, {micro_per_epoch} batches/epoch, "
                     f"total batch {total_batch(train_cfg, ctx.world_size)}, peak lr {peak:.3g}, steps "
                     f"{step}->{total_steps}, {ctx.world_size} process(es) on {ctx.device}, "
                     f"{workers} worker(s) + {threads} thread(s) each")
    window = MetricsWindow()
    session_samples, session_time, session_data = 0, 0.0, 0.0
    t_session = time.perf_counter()
    stopped = "completed" if req.max_steps is None or total_steps < req.max_steps else "max_steps"
    last_ckpt = ckpt.path if ckpt is not None else None
    it = iter(loader)
    try:
        while step < total_steps:
            t0 = time.perf_counter()
            micro = [next(it).to(ctx.device) for _ in range(train_cfg.accumulate)]
            t1 = time.perf_counter()
            epoch = step * train_cfg.accumulate // micro_per_epoch
            single = not data.temporal or epoch < train_cfg.single_frame_epochs  # a model without history
            # is in the authors' single-frame phase for the whole run (velocity weight 0.2 throughout)
            lr = lr_at(step, total_steps=total_steps, peak=peak, cfg=train_cfg.optim)
            set_lr(optimizer, lr)
            vel_w = model_cfg.head.velocity_weight * (train_cfg.single_frame_velocity_weight if single else 1.0)
            options = StepOptions(amp_dtype=amp_dtype, grad_clip=train_cfg.optim.grad_clip,
                                  use_history=not single, velocity_weight=vel_w)
            group = step % len(memories)
            result = optimizer_step(model=train_model, optimizer=optimizer, scaler=scaler, ema=ema,
                                    micro_batches=micro, step=step, ctx=ctx, options=options, memory=memories[group])
            memories[group] = result.memory
            step += 1
            t2 = time.perf_counter()
            window.add(losses=result.losses, total=result.total, grad_norm=result.grad_norm,
                       samples=result.samples, step_time=t2 - t0, data_time=t1 - t0, skipped=result.skipped)
            session_samples += result.samples
            session_time += t2 - t0
            session_data += t1 - t0
            elapsed = elapsed_before + (time.perf_counter() - t_session)
            time_up = req.max_minutes is not None and ctx.any(ctx.is_main and elapsed >= 60.0 * req.max_minutes)
            final = step >= total_steps or time_up
            if step % train_cfg.log_every == 0 or final:
                rec = window.record(step=step, epoch=epoch, lr=lr, elapsed_s=elapsed, world_size=ctx.world_size,
                                    phase="single-frame" if single else "full")
                if ctx.is_main:
                    run.append_metrics([rec])
                reporter.log(rec)
                window = MetricsWindow()
            reporter.step(step, loss=result.total, rate=None if session_time == 0 else
                          session_samples * ctx.world_size / session_time)
            if step % train_cfg.checkpoint_every == 0 or final:
                last_ckpt = _checkpoint(run, ctx, step=step, epoch=epoch, accumulate=train_cfg.accumulate,
                                        model=model, optimizer=optimizer, ema=ema, scaler=scaler, memories=memories,
                                        preset=preset, model_cfg=model_cfg, train_cfg=train_cfg, elapsed=elapsed,
                                        keep=train_cfg.keep_checkpoints)
            if time_up:
                stopped = "max_minutes"
                break
    finally:
        reporter.close()
    elapsed = elapsed_before + (time.perf_counter() - t_session)
    summary = TrainSummary(run_dir=run.path, step=step, total_steps=total_steps, stopped=stopped,
                           checkpoint=last_ckpt, elapsed_s=elapsed,
                           samples_per_s=session_samples * ctx.world_size / max(1e-9, session_time),
                           data_wait=session_data / max(1e-9, session_time), workers=workers, threads=threads,
                           replica_max_abs_diff=replica_divergence(model, ctx))
    del it, loader  # let the workers finish, so that their peak memory is counted
    summary.peak_rss_mib, summary.peak_worker_rss_mib = peak_memory_mib()
    if ctx.is_main:
        run.write_summary({k: (str(v) if isinstance(v, Path) else v) for k, v in summary.__dict__.items()})
    return summary


def _model_dict(cfg) -> dict[str, Any]:
    from polarbevdet.model.config import config_to_dict

    return config_to_dict(cfg)


def _versions() -> dict[str, str]:
    import numpy

    from polarbevdet import __version__

    return {"polarbevdet": __version__, "torch": torch.__version__, "numpy": numpy.__version__,
            "python": sys.version.split()[0]}


def _checkpoint(run: RunDir, ctx: DistContext, *, step: int, epoch: int, accumulate: int, model, optimizer, ema,
                scaler, memories: list, preset: str, model_cfg, train_cfg: TrainConfig, elapsed: float,
                keep: int) -> Path:
    from polarbevdet.model.config import config_to_json

    path = run.checkpoints / checkpoint_name(step)
    gathered = _gather_memories(memories, ctx)  # every rank's temporal memories (None for single-frame models)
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


def _restore(ckpt: Checkpoint, *, model, optimizer, ema, scaler, preset: str, model_cfg, ctx: DistContext,
             groups: int) -> tuple[int, float, list]:
    p = ckpt.payload
    if p["preset"] != preset:
        raise UserError(f"{ckpt.path}: a checkpoint of preset '{p['preset']}', this run is '{preset}'")
    diff = config_difference(ckpt.model_config(), model_cfg)
    if diff:
        raise UserError(f"{ckpt.path}: its model config differs from the run's at {diff}")
    if int(p.get("world_size", 1)) != ctx.world_size:
        raise UserError(f"{ckpt.path}: written by {p.get('world_size')} process(es); resume with the same number "
                        f"(got {ctx.world_size}) so that the data order continues exactly")
    try:
        model.load_state_dict(p["model"], strict=True)
        optimizer.load_state_dict(p["optimizer"])
        if ema is not None and p.get("ema") is not None:
            ema.load_state_dict(p["ema"])
    except (KeyError, RuntimeError, ValueError) as exc:
        raise UserError(f"{ckpt.path}: does not fit this model ({str(exc).splitlines()[0][:200]})") from None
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


def _gather_memories(memories: list, ctx: DistContext) -> list | None:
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

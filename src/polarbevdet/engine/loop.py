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

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from polarbevdet.checkpoint import Checkpoint, newest_valid_checkpoint
from polarbevdet.engine.config import (TrainConfig, learning_rate, run_length_text, total_batch, total_steps,
                                       train_config_to_dict)
from polarbevdet.engine.distributed import DistContext, init_distributed, shutdown_distributed
from polarbevdet.engine.ema import ModelEMA
from polarbevdet.engine.logging import MetricsWindow, TrainReporter
from polarbevdet.engine.optim import build_optimizer, lr_at, set_lr
from polarbevdet.engine.resources import resolve_workers_threads
from polarbevdet.engine.rundir import RunDir
from polarbevdet.engine.run_plan import RunPlan, check_resumed_data, data_identity, length_change_note, resolve_plan
from polarbevdet.engine.schedule import Fp16ScaleSchedule, ema_warmup_steps, resolve_batch
from polarbevdet.engine.setup import TrainData, amp_setup, build_train_data, build_train_model
from polarbevdet.engine.step import StepOptions, TrainingInterrupted, optimizer_step, unwrap
from polarbevdet.engine.train_state import restore_checkpoint, write_checkpoint
from polarbevdet.errors import UserError


@dataclass
class TrainRequest:
    preset: str | None  # None on --resume: the run's own
    model_cfg: Any | None  # ModelConfig (None on --resume without --preset)
    train_cfg: TrainConfig | None  # its max_steps is the run's length (--max-steps)
    infos: Path  # an info file (infos_<split>.npz)
    dataroot: Path
    run_dir: Path
    max_minutes: float | None = None  # a guard on the training time of the whole run (every session)
    device: str | None = None
    resume: bool = False
    command: list[str] = field(default_factory=list)
    report: bool = True  # progress bar / log lines on rank 0
    init_from: Path | None = None  # a new run starting from this checkpoint's weights (engine.init_from)
    eval_spec: Any = None  # engine.periodic_eval.EvalSpec: score checkpoints during training (None: off)


@dataclass
class TrainSummary:
    run_dir: Path
    step: int
    total_steps: int
    stopped: str  # completed | max_minutes | interrupted (SIGINT / SIGTERM)
    checkpoint: Path | None
    elapsed_s: float  # training time of the whole run (all sessions; what --max-minutes counts)
    samples_per_s: float  # this session, all ranks
    data_wait: float  # this session, fraction of step wall time spent waiting for data
    workers: int
    threads: int
    length: str = ""  # how the run's length was given ("30 steps (--max-steps)", "24 epoch(s) = 528 steps")
    start_step: int = 0  # where this session started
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


@dataclass
class _Session:
    """Everything one session of a run trains with, built before anything is written."""

    plan: RunPlan
    data: TrainData
    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    ema: ModelEMA | None
    amp_dtype: torch.dtype | None
    scaler: Any
    peak: float
    total_steps: int
    workers: int
    threads: int
    identity: dict[str, Any]
    ckpt: Checkpoint | None = None
    step: int = 0
    elapsed_before: float = 0.0
    memories: list = field(default_factory=list)
    init_record: dict[str, Any] | None = None
    eval_spec: Any = None  # engine.periodic_eval.EvalSpec of the run (None: no evaluation during training)
    scale_schedule: Fp16ScaleSchedule | None = None  # train.fp16_scale=authors with fp16


def _build(req: TrainRequest, run: RunDir, ctx: DistContext) -> _Session:
    """Configs, data, model, optimiser and the checkpoint to resume from: every check, no write."""
    plan = resolve_plan(run=run, resume=req.resume, preset=req.preset, model_cfg=req.model_cfg,
                        train_cfg=req.train_cfg)
    plan.train_cfg = resolve_batch(plan.train_cfg, ctx.world_size)  # the recipe's total batch over these processes
    model_cfg, train_cfg = plan.model_cfg, plan.train_cfg
    light_data = train_cfg.data_cache_mib > 0 and not model_cfg.augment.image_aug
    workers, threads = resolve_workers_threads(workers=train_cfg.workers, threads=train_cfg.threads,
                                               device_type=ctx.device.type,
                                               local_world_size=ctx.local_world_size, light_data=light_data)
    torch.set_num_threads(threads)
    data = build_train_data(model_cfg=model_cfg, train_cfg=train_cfg, infos=req.infos, dataroot=req.dataroot, ctx=ctx)
    identity = data_identity(req.infos, data.records, req.dataroot)
    check_resumed_data(plan, identity)
    steps = total_steps(train_cfg, data.batches_per_epoch)
    if steps <= 0:
        raise UserError(f"{req.infos}: {len(data.dataset)} samples give no optimiser step at batch "
                        f"{train_cfg.batch_size} x accumulate {train_cfg.accumulate} x {ctx.world_size} "
                        f"process(es) in {train_cfg.epochs} epoch(s)")
    ckpt = newest_valid_checkpoint(run.checkpoints, map_location=ctx.device) if req.resume else None
    if ckpt is not None and ckpt.skipped_note():
        plan.notes.append(f"--resume: {ckpt.skipped_note()}")
    init_from = req.init_from if not req.resume else (plan.stored or {}).get("init_from", {}).get("path")
    model = build_train_model(model_cfg, preset=plan.preset, train_cfg=train_cfg, ctx=ctx,
                              weights_given=ckpt is not None or init_from is not None)
    init_record = None
    if init_from is not None and ckpt is None:  # a new run from other weights (or its restart before step 1)
        from polarbevdet.engine.init_from import init_weights_from

        init_record = init_weights_from(model, init_from)
    peak = learning_rate(train_cfg, ctx.world_size)
    optimizer = build_optimizer(model, train_cfg.optim, lr=peak)
    ema = ModelEMA(model, momentum=train_cfg.ema.momentum, warmup_steps=ema_warmup_steps(train_cfg, ctx.world_size)) \
        if train_cfg.ema.enabled else None
    scale_schedule = Fp16ScaleSchedule.authors(total_batch(train_cfg, ctx.world_size)) \
        if train_cfg.fp16_scale == "authors" else None
    amp_dtype, scaler = amp_setup(train_cfg.amp, ctx.device, fp16_scale=train_cfg.fp16_scale,
                                  scale_schedule=scale_schedule)
    s = _Session(plan=plan, data=data, model=model, optimizer=optimizer, ema=ema, amp_dtype=amp_dtype, scaler=scaler,
                 peak=peak, total_steps=steps, workers=workers, threads=threads, identity=identity, ckpt=ckpt,
                 memories=[None] * data.stream_groups, init_record=init_record, scale_schedule=scale_schedule)
    if ckpt is not None:
        s.step, s.elapsed_before, s.memories = restore_checkpoint(
            ckpt, model=model, optimizer=optimizer, ema=ema, scaler=scaler, preset=plan.preset, model_cfg=model_cfg,
            ctx=ctx, groups=data.stream_groups)
    elif req.resume:
        plan.notes.append(f"--resume: no checkpoint in {run.checkpoints} yet, so the run restarts from step 0")
    s.eval_spec = req.eval_spec
    if s.eval_spec is None and (plan.stored or {}).get("eval"):  # --resume keeps the run's evaluation
        from polarbevdet.engine.periodic_eval import EvalSpec

        s.eval_spec = EvalSpec.from_dict(plan.stored["eval"])
    _check_length(s, req)
    return s


def _check_length(s: _Session, req: TrainRequest) -> None:
    """The run's length against where it stands, and what a resume's new length does to the lr schedule."""
    cfg = s.plan.train_cfg
    if s.plan.stored_train is not None:
        old = total_steps(s.plan.stored_train, s.data.batches_per_epoch)
        if old != s.total_steps:
            before = lr_at(s.step, total_steps=old, peak=s.peak, cfg=cfg.optim)
            after = lr_at(s.step, total_steps=s.total_steps, peak=s.peak, cfg=cfg.optim)
            s.plan.notes.append(length_change_note(step=s.step, old_steps=old, new_steps=s.total_steps,
                                                   lr_before=before, lr_after=after))
    if s.step >= s.total_steps:
        raise UserError(f"--resume: the run is at step {s.step} and its length is "
                        f"{run_length_text(cfg, s.total_steps)}; pass --max-steps N with N > {s.step} (or more "
                        "--epochs) to train further")
    if req.max_minutes is not None and s.elapsed_before >= 60.0 * req.max_minutes:
        raise UserError(f"--max-minutes {req.max_minutes:g}: the run has already trained "
                        f"{s.elapsed_before / 60:.2f} min (the budget counts every session of the run); pass a "
                        "larger budget to train further")


def _run(req: TrainRequest, ctx: DistContext) -> TrainSummary:
    run = RunDir(req.run_dir)
    existed_before = run.path.exists()
    s = _build(req, run, ctx)
    new_run = s.plan.stored is None
    start_step = s.step
    try:
        if ctx.is_main:
            _start(req, run, ctx, s)
        ctx.barrier()
        return _train(req, run, ctx, s)
    except BaseException:
        if new_run and s.step == start_step == 0 and ctx.is_main:  # a run that never reached step 1 is not a run
            run.remove_unstarted(existed_before=existed_before)
        raise


def _start(req: TrainRequest, run: RunDir, ctx: DistContext, s: _Session) -> None:
    """Write config.json (a new run) or record the session in it (a resume); align metrics.jsonl with the step."""
    cfg = s.plan.train_cfg
    if s.plan.stored is None:
        if run.never_started():  # the leftovers of a start killed before its first step
            run.remove_unstarted(existed_before=True)
        run.create()
        doc = {
            "preset": s.plan.preset, "model": _model_dict(s.plan.model_cfg), "train": train_config_to_dict(cfg),
            "data": s.identity, "world_size": ctx.world_size, "total_batch": total_batch(cfg, ctx.world_size),
            "peak_lr": learning_rate(cfg, ctx.world_size), "total_steps": s.total_steps,
            "length": run_length_text(cfg, s.total_steps), "command": req.command, "versions": _versions(),
        }
        if s.init_record is not None:
            doc["init_from"] = s.init_record
        if s.eval_spec is not None:
            doc["eval"] = s.eval_spec.to_dict()
        run.write_config(doc)
        return
    doc = dict(s.plan.stored, train=train_config_to_dict(cfg), total_steps=s.total_steps,
               length=run_length_text(cfg, s.total_steps))
    if s.eval_spec is not None:
        doc["eval"] = s.eval_spec.to_dict()
    run.record_session(doc, {"resumed_at_step": s.step, "from_checkpoint": None if s.ckpt is None else str(s.ckpt.path),
                             "notes": list(s.plan.notes), "command": req.command,
                             "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    run.truncate_metrics(after_step=s.step)  # lines a killed session logged after its last checkpoint


def _train(req: TrainRequest, run: RunDir, ctx: DistContext, s: _Session) -> TrainSummary:
    from polarbevdet.utils.signals import StopSignals

    cfg, data, model_cfg = s.plan.train_cfg, s.data, s.plan.model_cfg
    if ctx.distributed:
        ddp_kwargs = {"device_ids": [ctx.device.index]} if ctx.device.type == "cuda" else {}
        train_model = torch.nn.parallel.DistributedDataParallel(s.model, **ddp_kwargs)
    else:
        train_model = s.model
    train_model.train()
    micro_per_epoch = data.batches_per_epoch
    reporter = TrainReporter(total_steps=s.total_steps, start_step=s.step, enabled=req.report and ctx.is_main)
    for note in s.plan.notes:
        reporter.message(note)
    reporter.message(f"train {s.plan.preset}: {len(data.dataset)} samples, {micro_per_epoch} batches/epoch, "
                     f"total batch {total_batch(cfg, ctx.world_size)}, peak lr {s.peak:.3g}, steps "
                     f"{s.step}->{s.total_steps} ({run_length_text(cfg, s.total_steps)}), {ctx.world_size} "
                     f"process(es) on {ctx.device}, {s.workers} worker(s) + {s.threads} thread(s) each")
    window = MetricsWindow()
    session_samples, session_time, session_data = 0, 0.0, 0.0
    start_step = s.step
    evaluator, board, missed = None, None, None
    if ctx.is_main:
        from polarbevdet.engine.tensorboard import TensorBoardLog

        board = TensorBoardLog(run.path, enabled=cfg.tensorboard, purge_step=s.step + 1 if s.step else None)
        if s.eval_spec is not None:
            from polarbevdet.engine.periodic_eval import PeriodicEvaluator, best_nds_so_far

            records = run.read_metrics()
            evaluator = PeriodicEvaluator(s.eval_spec, run.path, device=req.device, best=best_nds_so_far(records))
            if s.ckpt is not None and s.step % s.eval_spec.every == 0 and \
                    not any(r.get("step") == s.step and "eval/NDS" in r for r in records):
                missed = (s.ckpt.path, s.step)  # killed between that checkpoint and its evaluation
    t_session = time.perf_counter()
    stopped = "completed"
    last_ckpt = s.ckpt.path if s.ckpt is not None else None
    if s.eval_spec is not None and ctx.any(missed is not None):
        _evaluate(evaluator, run, ctx, board, reporter, *(missed or (None, s.step)))
    with StopSignals() as signals:
        loader = data.loader(start_micro=s.step * cfg.accumulate, workers=s.workers,
                             prefetch_factor=cfg.prefetch_factor, seed=cfg.seed)
        it = None
        try:
            it = iter(loader)
            while s.step < s.total_steps:
                t0 = time.perf_counter()
                micro = [next(it).to(ctx.device) for _ in range(cfg.accumulate)]
                t1 = time.perf_counter()
                epoch = s.step * cfg.accumulate // micro_per_epoch
                single = not data.temporal or epoch < cfg.single_frame_epochs  # a model without history
                # is in the authors' single-frame phase for the whole run (velocity weight 0.2 throughout)
                lr = lr_at(s.step, total_steps=s.total_steps, peak=s.peak, cfg=cfg.optim)
                set_lr(s.optimizer, lr)
                vel_w = model_cfg.head.velocity_weight * (cfg.single_frame_velocity_weight if single else 1.0)
                next_scale = None if s.scale_schedule is None or s.scaler is None else \
                    s.scale_schedule.scale_at(s.step + 1)
                options = StepOptions(amp_dtype=s.amp_dtype, grad_clip=cfg.optim.grad_clip,
                                      use_history=not single, velocity_weight=vel_w, next_loss_scale=next_scale)
                group = s.step % len(s.memories)
                result = optimizer_step(model=train_model, optimizer=s.optimizer, scaler=s.scaler, ema=s.ema,
                                        micro_batches=micro, step=s.step, ctx=ctx, options=options,
                                        memory=s.memories[group])
                s.memories[group] = result.memory
                s.step += 1
                t2 = time.perf_counter()
                window.add(losses=result.losses, total=result.total, grad_norm=result.grad_norm,
                           samples=result.samples, step_time=t2 - t0, data_time=t1 - t0, skipped=result.skipped)
                session_samples += result.samples
                session_time += t2 - t0
                session_data += t1 - t0
                elapsed = s.elapsed_before + (time.perf_counter() - t_session)
                time_up = req.max_minutes is not None and ctx.any(ctx.is_main and elapsed >= 60.0 * req.max_minutes)
                interrupted = ctx.any(signals.requested is not None)
                final = s.step >= s.total_steps or time_up or interrupted
                if s.step % cfg.log_every == 0 or final:
                    rec = window.record(step=s.step, epoch=epoch, lr=lr, elapsed_s=elapsed, world_size=ctx.world_size,
                                        phase="single-frame" if single else "full")
                    if ctx.is_main:
                        run.append_metrics([rec])
                        board.log([rec])
                    reporter.log(rec)
                    window = MetricsWindow()
                reporter.step(s.step, loss=result.total, rate=None if session_time == 0 else
                              session_samples * ctx.world_size / session_time)
                if s.step % cfg.checkpoint_every == 0 or final:
                    last_ckpt = write_checkpoint(run, ctx, step=s.step, epoch=epoch, accumulate=cfg.accumulate,
                                                 model=s.model, optimizer=s.optimizer, ema=s.ema, scaler=s.scaler,
                                                 memories=s.memories, preset=s.plan.preset, model_cfg=model_cfg,
                                                 train_cfg=cfg, elapsed=elapsed, keep=cfg.keep_checkpoints)
                    if s.eval_spec is not None and (s.step % s.eval_spec.every == 0 or (final and not interrupted)):
                        _evaluate(evaluator, run, ctx, board, reporter, last_ckpt, s.step)
                if interrupted:
                    stopped = f"interrupted ({signals.requested or 'another rank'})"
                    break
                if time_up:
                    stopped = "max_minutes"
                    break
        finally:
            reporter.close()
            if board is not None:
                board.close()
            _shut_down(it)  # the workers finish now, even when an exception's traceback still holds the iterator
            # (they ignore SIGTERM, so multiprocessing's exit-time terminate() would not end them), and their
            # peak memory is counted
            del it, loader
    elapsed = s.elapsed_before + (time.perf_counter() - t_session)
    summary = TrainSummary(run_dir=run.path, step=s.step, total_steps=s.total_steps, stopped=stopped,
                           checkpoint=last_ckpt, elapsed_s=elapsed,
                           samples_per_s=session_samples * ctx.world_size / max(1e-9, session_time),
                           data_wait=session_data / max(1e-9, session_time), workers=s.workers, threads=s.threads,
                           length=run_length_text(cfg, s.total_steps), start_step=start_step,
                           replica_max_abs_diff=replica_divergence(s.model, ctx))
    summary.peak_rss_mib, summary.peak_worker_rss_mib = peak_memory_mib()
    if ctx.is_main:
        doc = {k: (str(v) if isinstance(v, Path) else v) for k, v in summary.__dict__.items()}
        doc["max_minutes"] = req.max_minutes
        doc["max_minutes_counts"] = "the training time of every session of the run"
        run.write_summary(doc)
    if stopped.startswith("interrupted"):
        raise TrainingInterrupted(signal_name=signals.requested or "SIGINT", step=s.step, checkpoint=last_ckpt)
    return summary


def _evaluate(evaluator, run: RunDir, ctx: DistContext, board, reporter, checkpoint: Path, step: int) -> None:
    """Rank 0 scores the checkpoint just written (engine.periodic_eval); the other ranks wait."""
    if evaluator is not None:
        rec = evaluator.score(checkpoint, step)
        run.append_metrics([rec])
        board.log([rec])
        run.write_curves()
        reporter.message(f"eval at step {step}: NDS {rec['eval/NDS']:.4f}, mAP {rec['eval/mAP']:.4f} "
                         f"(best NDS {evaluator.best:.4f})")
    ctx.barrier()


def _shut_down(it) -> None:
    """Stop a DataLoader iterator's worker processes (what its `__del__` does when nothing else refers to it)."""
    shutdown = getattr(it, "_shutdown_workers", None)
    if shutdown is not None:
        shutdown()


def _model_dict(cfg) -> dict[str, Any]:
    from polarbevdet.model.config import config_to_dict

    return config_to_dict(cfg)


def _versions() -> dict[str, str]:
    import numpy

    from polarbevdet import __version__

    return {"polarbevdet": __version__, "torch": torch.__version__, "numpy": numpy.__version__,
            "python": sys.version.split()[0]}

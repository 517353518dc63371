"""`polarbev train --max-minutes M` without `--epochs` / `--max-steps`: a run sized to end inside M minutes.

A timing run of `PROBE_STEPS` optimiser steps (the same preset, recipe, data and machine, in a hidden folder beside
the run directory, deleted afterwards) measures the steady step time (the median of its steps after the first
few); the run's length is then set to the steps that fit in 95 % of M (`train.max_steps`, stored with the run),
so the recipe's schedule — warm-up, plateau, linear tail — completes inside the budget. `--max-minutes` stays a
guard against a machine that slows down. With an explicit `--epochs` or `--max-steps` the budget is only that
guard. The probe's minutes are not part of M (they are printed). One process only: under torchrun give the length.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import statistics
import time
from pathlib import Path

from polarbevdet.errors import UserError

PROBE_STEPS = 12
SKIP_STEPS = 4  # the first steps of the probe (start-up, first batches) are not the steady step
BUDGET_FRACTION = 0.95


def probe_step_seconds(req) -> float:
    """Median seconds per optimiser step of a short timing run of `req` (a TrainRequest); the run is deleted."""
    from polarbevdet.engine.loop import TrainRequest, run_training

    run_dir = Path(req.run_dir)
    probe = run_dir.parent / f".{run_dir.name}.probe.tmp"
    shutil.rmtree(probe, ignore_errors=True)
    cfg = dataclasses.replace(req.train_cfg, max_steps=PROBE_STEPS, log_every=1, checkpoint_every=PROBE_STEPS,
                              keep_checkpoints=1)
    try:
        run_training(TrainRequest(preset=req.preset, model_cfg=req.model_cfg, train_cfg=cfg, infos=req.infos,
                                  dataroot=req.dataroot, run_dir=probe, device=req.device, report=False,
                                  init_from=req.init_from, command=[]))
        lines = [json.loads(x) for x in (probe / "metrics.jsonl").read_text().splitlines()]
    finally:
        shutil.rmtree(probe, ignore_errors=True)
    steady = [r["step_time_s"] for r in lines if r["step"] > SKIP_STEPS] or [r["step_time_s"] for r in lines]
    return float(statistics.median(steady))


def size_to_minutes(req, minutes: float, *, message=print):
    """`req` with `train_cfg.max_steps` set so that the run ends inside `minutes` (see the module docstring)."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise UserError("--max-minutes without --epochs or --max-steps sizes the run with a timing run in one "
                        "process; under torchrun give the length (--max-steps N or --epochs N) and --max-minutes as "
                        "a guard")
    t0 = time.perf_counter()
    step_s = probe_step_seconds(req)
    steps = max(PROBE_STEPS, int(minutes * 60.0 * BUDGET_FRACTION / step_s))
    message(f"--max-minutes {minutes:g}: a {PROBE_STEPS}-step timing run ({time.perf_counter() - t0:.0f} s, not "
            f"counted) measured {step_s:.3f} s per step, so the run is {steps} steps long (its lr schedule ends "
            f"inside the budget)")
    return dataclasses.replace(req, train_cfg=dataclasses.replace(req.train_cfg, max_steps=steps))

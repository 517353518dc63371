"""`polarbev train --dry-run [--world-size P]`: the run as P processes would train it, without training.

The same code as a real start resolves the configs (`engine.run_plan`), the batch over P processes
(`engine.schedule.resolve_batch`), builds the dataset and rank 0's batch sampler of P ranks (so iterations per
epoch are the sampler's own count), then `engine.schedule.resolved_run` lists total batch, lr, iterations per
epoch and in total, the EMA warm-up, the single-frame phase, AMP, the fp16 loss scale and the precision policy.
Written to RUN_DIR/dry_run.json (a folder holding only it is still a new run's) and printed; no model is built.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from polarbevdet.engine.distributed import DistContext
from polarbevdet.utils.device import resolve_device
from polarbevdet.engine.rundir import DRY_RUN_NAME, RunDir
from polarbevdet.errors import UserError


def dry_run(req, *, world_size: int) -> tuple[dict[str, Any], Path]:
    """(the resolved run of `req` on `world_size` processes, the file it was written to)."""
    from polarbevdet.engine.run_plan import resolve_plan
    from polarbevdet.engine.schedule import resolve_batch, resolved_run
    from polarbevdet.engine.setup import build_train_data

    if world_size < 1:
        raise UserError(f"--world-size {world_size}: expected a number of processes >= 1")
    run = RunDir(req.run_dir)
    plan = resolve_plan(run=run, resume=req.resume, preset=req.preset, model_cfg=req.model_cfg, train_cfg=req.train_cfg)
    train_cfg = resolve_batch(plan.train_cfg, world_size)
    device = resolve_device(req.device)
    ctx = DistContext(rank=0, world_size=world_size, local_rank=0, local_world_size=world_size,
                      device=torch.device("cpu"))
    data = build_train_data(model_cfg=plan.model_cfg, train_cfg=train_cfg, infos=req.infos, dataroot=req.dataroot,
                            ctx=ctx, check=False)
    try:
        batches = data.batches_per_epoch
    except ValueError:  # fewer samples than one step of P processes: the report says so
        batches = 0
    doc = resolved_run(preset=plan.preset, model_cfg=plan.model_cfg, train_cfg=train_cfg, world_size=world_size,
                       samples=len(data.dataset), batches_per_epoch=batches, device=str(device))
    doc["infos"] = str(req.infos)
    path = run.path / DRY_RUN_NAME
    try:
        run.path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--run-dir {run.path}: cannot create it ({exc.strerror})") from None
    from polarbevdet.utils.atomic import write_text_atomic

    write_text_atomic(path, json.dumps(doc, indent=2) + "\n")
    return doc, path


def print_dry_run(doc: dict[str, Any], path: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"polarbev train --dry-run — {doc['preset']} ({doc['recipe']}) on {doc['world_size']} process(es)")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    ema = doc["ema"]
    single = doc["single_frame_phase"]
    rows = [
        ("samples", str(doc["samples"])),
        ("batch per process x accumulate x processes", f"{doc['batch_per_process']} x {doc['accumulate']} x "
                                                       f"{doc['world_size']} = {doc['total_batch']}"),
        ("peak lr", f"{doc['peak_lr']:.3g} ({doc['lr_rule']})"),
        ("lr schedule", f"{doc['schedule']}, warm-up {doc['lr_warmup_steps']} iterations"),
        ("iterations per epoch", str(doc["iterations_per_epoch"])),
        ("total iterations", f"{doc['total_iterations']} ({doc['epochs']:g} epochs)"),
        ("EMA warm-up", "off" if ema is None else f"{ema['warmup_steps']} iterations = {ema['warmup_samples']} "
                                                  f"samples ({100 * ema['warmup_share_of_run']:.1f} % of the run)"),
        ("single-frame phase", f"{single['epochs']} epoch(s) = {single['iterations']} iterations (velocity loss x "
                               f"{single['velocity_weight_factor']:g})"),
        ("AMP", f"{doc['amp']}: {doc['amp_means']}"),
        ("fp16 loss scale", doc["fp16_scale"] + ("" if "fp16_scale_schedule" not in doc else
                                                 f" (static {doc['fp16_scale_schedule']['warmup_scale']:g} until "
                                                 f"iteration {doc['fp16_scale_schedule']['until_iteration']}, then "
                                                 f"{doc['fp16_scale_schedule']['scale']:g})")),
        ("SyncBatchNorm", "on" if doc["sync_bn"] else "off"),
    ]
    for k, v in rows:
        table.add_row(k, v)
    console = Console()
    console.print(table)
    policy = Table(title="precision policy under autocast (model.precision.POLICY)")
    for col in ("op", "ours", "authors"):
        policy.add_column(col)
    for row in doc["precision_policy"]:
        policy.add_row(row["op"], row["ours"], row["authors"])
    console.print(policy)
    if doc.get("warning"):
        console.print(f"warning: {doc['warning']}")
    console.print(f"wrote {path}")

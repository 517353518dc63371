"""`polarbev train`: train a model preset on prepared info files (library: polarbevdet.engine).

Thin layer: options -> `polarbevdet.engine.cli_request.build_train_request` -> `run_training` -> a summary
table. Also runs under `torchrun` (one process per GPU / CPU group); only rank 0 prints and writes.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("train")
    def train(
        preset: Optional[str] = typer.Option(
            None, "--preset", metavar="NAME", help="model preset (tiny-polar, tiny-cartesian, paper-r50-polar, ...); "
                                                   "required unless --resume."),
        set_: Optional[List[str]] = typer.Option(
            None, "--set", metavar="KEY=VALUE", help="override a model field (grid.n_azimuth=128) or a training "
                                                     "field (train.optim.lr=2e-3); repeatable."),
        recipe: Optional[str] = typer.Option(
            None, "--recipe", metavar="NAME", help="training recipe: paper-24e, paper-60e, tiny-cpu (default: "
                                                   "tiny-cpu for tiny-* presets, else paper-24e)."),
        infos: Optional[Path] = typer.Option(
            None, "--infos", metavar="DIR", help="folder of prepare-data's info files (or one infos_<split>.npz "
                                                 "file); required unless --resume (default: the run's)."),
        dataroot: Optional[Path] = typer.Option(
            None, "--dataroot", metavar="DIR", help="nuScenes dataroot with the images and LiDAR files. "
                                                    "Default: the embedded data_samples/."),
        split: Optional[str] = typer.Option(
            None, "--split", metavar="NAME", help="split to train on (infos_<NAME>.npz; default train, on --resume "
                                                  "the run's); with an info file, the split it must hold."),
        run_dir: Path = typer.Option(..., "--run-dir", metavar="DIR", help="folder for config, metrics, curves "
                                                                         "and checkpoints."),
        epochs: Optional[int] = typer.Option(None, "--epochs", metavar="N", help="epochs (default: the recipe's)."),
        max_steps: Optional[int] = typer.Option(
            None, "--max-steps", metavar="N", help="the run's length: N optimiser steps, whatever the epochs (the lr "
                                                   "schedule spans them; stored, so --resume keeps it)."),
        max_minutes: Optional[float] = typer.Option(
            None, "--max-minutes", metavar="M", help="without --epochs/--max-steps: a short timing run sizes the run "
                                                     "(and its lr schedule) to end inside M minutes; always a guard "
                                                     "that stops (with a checkpoint) when the run has trained M "
                                                     "minutes (every session of a resumed run counts)."),
        batch_size: Optional[int] = typer.Option(None, "--batch-size", metavar="B",
                                                 help="samples per process and step (default: the recipe's)."),
        workers: Optional[int] = typer.Option(None, "--workers", metavar="N",
                                              help="data-loading worker processes (default: by CPU count)."),
        device: Optional[str] = typer.Option(None, "--device", metavar="DEVICE",
                                             help="cpu, cuda or cuda:N (default: cuda when available)."),
        resume: bool = typer.Option(False, "--resume", help="continue the run in --run-dir from its newest valid "
                                                            "checkpoint, with the same data order and RNG state."),
        dry_run: bool = typer.Option(
            False, "--dry-run", help="print and write RUN_DIR/dry_run.json, the resolved run (total batch, lr, "
                                     "iterations, EMA warm-up, phases, AMP, precision policy), without training."),
        world_size: Optional[int] = typer.Option(
            None, "--world-size", metavar="P", help="with --dry-run: resolve the run for P processes (default: this "
                                                    "launch's, 1 without torchrun)."),
        eval_infos: Optional[Path] = typer.Option(
            None, "--eval-infos", metavar="DIR", help="score the EMA weights at checkpoints on this prepare-data "
                                                      "folder's --eval-split: metrics.jsonl, curves.png, best.pt."),
        eval_split: Optional[str] = typer.Option(None, "--eval-split", metavar="NAME",
                                                 help="with --eval-infos: the split to score (val, synth_val, ...)."),
        eval_every: Optional[int] = typer.Option(
            None, "--eval-every", metavar="N", help="with --eval-infos: every N steps (a multiple of "
                                                    "train.checkpoint_every; default: every checkpoint) and at the end."),
        eval_dataroot: Optional[Path] = typer.Option(
            None, "--eval-dataroot", metavar="DIR", help="with --eval-infos: its dataroot (default: --dataroot)."),
        eval_split_file: Optional[Path] = typer.Option(
            None, "--eval-split-file", metavar="FILE", help="with --eval-infos: a custom split file of --eval-split."),
        init_from: Optional[Path] = typer.Option(
            None, "--init-from", metavar="FILE", help="start a new run from this checkpoint's weights (a file or run "
                                                      "directory; its EMA weights when present) with a fresh "
                                                      "optimiser and schedule: fine-tuning."),
    ) -> None:
        """Train a detector: AdamW, EMA, clipping, AMP on CUDA, atomic checkpoints, exact resume, torchrun DDP."""
        from polarbevdet.engine.cli_request import build_train_request
        from polarbevdet.engine.loop import run_training
        from polarbevdet.engine.step import TrainingDiverged, TrainingInterrupted

        request = build_train_request(
            preset=preset, overrides=list(set_ or []), recipe=recipe, infos=infos, dataroot=dataroot, split=split,
            run_dir=run_dir, epochs=epochs, max_steps=max_steps, max_minutes=max_minutes, batch_size=batch_size,
            workers=workers, device=device, resume=resume, command=["polarbev", *sys.argv[1:]], init_from=init_from,
            eval_options=dict(infos=eval_infos, split=eval_split, every=eval_every, dataroot=eval_dataroot,
                              split_file=eval_split_file))
        if world_size is not None and not dry_run:
            from polarbevdet.errors import UserError

            raise UserError("--world-size needs --dry-run (a real run takes its processes from torchrun)")
        if dry_run:
            import os

            from polarbevdet.engine.dry_run import dry_run as resolve_dry_run, print_dry_run

            doc, path = resolve_dry_run(request, world_size=world_size or int(os.environ.get("WORLD_SIZE", "1")))
            print_dry_run(doc, path)
            return
        if max_minutes is not None and epochs is None and max_steps is None and not resume:
            from polarbevdet.engine.budget import size_to_minutes

            request = size_to_minutes(request, max_minutes, message=lambda text: print(text, file=sys.stderr))
        try:
            summary = run_training(request)
        except TrainingDiverged as exc:
            print(f"error: {exc}; the last good checkpoint is kept in {request.run_dir / 'checkpoints'}",
                  file=sys.stderr)
            raise typer.Exit(code=TrainingDiverged.exit_code) from None
        except TrainingInterrupted as exc:
            print(f"interrupted ({exc.signal_name}) at step {exc.step}: checkpoint {exc.checkpoint}; continue with "
                  f"polarbev train --run-dir {request.run_dir} --resume", file=sys.stderr)
            raise typer.Exit(code=exc.exit_code) from None
        if int(__import__("os").environ.get("RANK", "0")) == 0:
            from polarbevdet.engine.report import print_train_summary

            print_train_summary(summary)

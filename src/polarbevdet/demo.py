"""`polarbev demo`: the main job end to end on the embedded `data_samples/` (README, first command).

    data_samples/ ─prepare-data─► OUT/infos ─train (tiny preset, a few minutes)─► OUT/run
                  ─eval --checkpoint (EMA weights, split synth_val)─► OUT/eval ─► OUT/demo_summary.json + table

Training is bounded by time: a 12-step timing run (deleted) sizes the lr schedule to end inside `minutes`.
Everything it writes stays in OUT (default `out/demo` under the current folder), which follows the
output-folder policy of every report command (polarbevdet.utils.outdir): a new or empty folder, or an
earlier polarbev output, replaced as a whole. data_samples/ is tiny (18 key frames), so the scores only
show that the pipeline works; `scripts/learn_synthetic.py` is the learning proof.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

from polarbevdet.errors import UserError


PROBE_STEPS = 12


def run_demo(*, out: str | os.PathLike, preset: str = "tiny-polar", minutes: float = 4.0, device: str | None = None,
             dataroot: str | os.PathLike | None = None, report: bool = True) -> dict[str, Any]:
    from polarbevdet.data.dataroot import default_dataroot, detect_version
    from polarbevdet.data.prepare import prepare_data
    from polarbevdet.engine.config import default_recipe, get_recipe
    from polarbevdet.engine.loop import TrainRequest, run_training
    from polarbevdet.eval.report import write_report
    from polarbevdet.inference.evaluate_checkpoint import evaluate_checkpoint
    from polarbevdet.model.config import get_preset
    from polarbevdet.utils.outdir import OutputFolder

    if not minutes > 0:
        raise UserError(f"--minutes {minutes}: expected a positive number")
    root = Path(dataroot) if dataroot is not None else default_dataroot()
    version = detect_version(root)
    model_cfg = get_preset(preset)
    check_demo_preset(preset, model_cfg)
    train_cfg = get_recipe(default_recipe(preset))
    folder = OutputFolder(out, command="demo")
    t0 = time.perf_counter()
    with folder as stage:
        infos = stage / "infos"
        prepare_data(dataroot=root, version=version, out=infos)
        train_split, eval_split = _demo_splits(root, version)
        # the run is bounded by time, not epochs: a short timing run sizes the schedule (warm-up, constant lr,
        # linear decay) to end inside `minutes`; --max-minutes only guards a machine that slows down
        common = dict(preset=preset, model_cfg=model_cfg, infos=infos / f"infos_{train_split}.npz", dataroot=root,
                      device=device)
        probe_cfg = dataclasses.replace(train_cfg, max_steps=PROBE_STEPS)
        probe = run_training(TrainRequest(**common, train_cfg=probe_cfg, run_dir=stage / "timing", report=False))
        shutil.rmtree(stage / "timing")
        step_s = probe.elapsed_s / max(1, probe.step)
        steps = max(PROBE_STEPS, int(minutes * 60 * 0.95 / step_s))
        run_cfg = dataclasses.replace(train_cfg, max_steps=steps)
        summary = run_training(TrainRequest(**common, train_cfg=run_cfg, run_dir=stage / "run", max_minutes=minutes,
                                            command=["polarbev", "demo"], report=report))
        ev = evaluate_checkpoint(checkpoint=stage / "run", infos=infos, dataroot=root, version=version,
                                 split=eval_split, out_dir=stage / "eval", device=device)
        write_report(ev.result, stage / "eval")
        s = ev.result.summary
        doc = {
            "preset": preset, "dataroot": str(root), "version": version, "train_split": train_split,
            "eval_split": eval_split, "steps": summary.step, "train_minutes": summary.elapsed_s / 60,
            "train_samples_per_s": summary.samples_per_s, "data_wait": summary.data_wait,
            "inference_samples_per_s": ev.prediction.samples_per_s, "NDS": s["nd_score"], "mAP": s["mean_ap"],
            **{k: s["tp_errors"][k] for k in s["tp_errors"]}, "AP": s["mean_dist_aps"],
            "total_minutes": (time.perf_counter() - t0) / 60,
        }
        (stage / "demo_summary.json").write_text(json.dumps(doc, indent=2) + "\n")
    doc["out"] = str(folder.path)
    return doc


def check_demo_preset(preset: str, model_cfg) -> None:
    """The demo trains from scratch for minutes: a ResNet preset (the paper's, ~200 s per step on a CPU, and
    without ImageNet weights) would not get past its timing run; those train with `polarbev train`."""
    if model_cfg.image_encoder.arch != "tiny":
        from polarbevdet.model.config import PRESETS

        tiny = ", ".join(name for name in PRESETS if name.startswith("tiny"))
        raise UserError(f"--preset {preset}: the demo trains a tiny preset from scratch in minutes ({tiny}); "
                        f"{preset} ({model_cfg.image_encoder.arch}) needs ImageNet weights and hours: train it with "
                        "polarbev train --set image_encoder.pretrained=FILE")


def _demo_splits(root: Path, version: str) -> tuple[str, str]:
    """(split the info file is named after for training, split to score): data_samples has train/val, whose
    evaluation name is synth_val (the devkit reserves `val` for the official nuScenes list)."""
    from polarbevdet.data.splits import parse_split_mapping, version_splits_file
    from polarbevdet.data.tables import read_json_file

    f = version_splits_file(root, version)
    mapping = parse_split_mapping(read_json_file(f, "splits file"), str(f)) if f.is_file() else {}
    eval_split = "synth_val" if "synth_val" in mapping else "val"
    return "train", eval_split


def print_demo(doc: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"polarbev demo — {doc['preset']} on {doc['dataroot']}")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for key, fmt in (("steps", "{}"), ("train_minutes", "{:.1f}"), ("train_samples_per_s", "{:.2f}"),
                     ("data_wait", "{:.1%}"), ("inference_samples_per_s", "{:.2f}"), ("NDS", "{:.4f}"),
                     ("mAP", "{:.4f}"), ("trans_err", "{:.3f}"), ("scale_err", "{:.3f}"), ("orient_err", "{:.3f}"),
                     ("vel_err", "{:.3f}"), ("attr_err", "{:.3f}"), ("total_minutes", "{:.1f}")):
        table.add_row(key, fmt.format(doc[key]))
    table.add_row("car AP", f"{doc['AP']['car']:.4f}")
    table.add_row("written to", doc["out"])
    Console().print(table)

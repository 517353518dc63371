"""`polarbev demo`: the main job end to end, learning visibly in minutes on 2 CPU cores (README, first command).

    make-synthetic (a training world of another seed) ─► OUT/world ─prepare-data─► OUT/world_infos
    data_samples/ (never trained on: its scenes are the held-out frames) ─prepare-data─► OUT/infos
    ─train (tiny preset; a timing run sizes the schedule to --minutes; evaluated on the held-out frames at each
     checkpoint)─► OUT/run (curves.png with the held-out NDS / mAP)
    ─eval --checkpoint (EMA weights) on the held-out frames─► OUT/eval
    ─visualize one held-out frame with its detections─► OUT/heldout_frame.png
    ─► OUT/demo_summary.json + a table

The training world is generated on the fly (`DEMO_WORLD`: 24 scenes x 20 key frames at 800 x 450, ~30-50 s at
~10-15 samples/s here) because more varied frames teach more per minute than more passes over data_samples'
18; it is deleted at the end (`--keep-world` keeps it; it is a pure function of its config, the summary gives the
command that regenerates it). `--dataroot` (default data_samples/) is the held-out set. Everything stays in OUT
(default `out/demo`), which follows the output-folder policy of every report command (polarbevdet.utils.outdir).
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

# as data_samples' own rendering (800 x 450, 400 LiDAR firings per beam), another seed: at equal steps this learned
# faster than a 400 x 225 world (held-out car AP 0.20 vs 0.13 at step 700 of 1400)
DEMO_WORLD = dict(seed=7, scenes=24, samples_per_scene=20, resolution=(800, 450), lidar_azimuth_steps=400,
                  jpeg_quality=85)
HELDOUT_SPLIT, TRAIN_SPLIT = "heldout", "all"
EVALUATIONS = 4  # held-out evaluations during training (curves.png)


def check_demo_preset(preset: str, model_cfg) -> None:
    """The demo trains from scratch for minutes: a ResNet preset (the paper's, ~200 s per step on a CPU, and
    without ImageNet weights) would not get past its timing run; those train with `polarbev train`."""
    if model_cfg.image_encoder.arch != "tiny":
        from polarbevdet.model.presets import PRESETS

        tiny = ", ".join(name for name in PRESETS if name.startswith("tiny"))
        raise UserError(f"--preset {preset}: the demo trains a tiny preset from scratch in minutes ({tiny}); "
                        f"{preset} ({model_cfg.image_encoder.arch}) needs ImageNet weights and hours: train it with "
                        "polarbev train --set image_encoder.pretrained=FILE")


def _split_file(root: Path, version: str, name: str, path: Path) -> Path:
    """A split file holding every scene of `root` under `name`."""
    from polarbevdet.data.nuscenes.tables import read_json_file

    scenes = [s["name"] for s in read_json_file(root / version / "scene.json", "scene table")]
    path.write_text(json.dumps({name: scenes}) + "\n")
    return path


def run_demo(*, out: str | os.PathLike, preset: str = "tiny-polar", minutes: float = 6.0, device: str | None = None,
             dataroot: str | os.PathLike | None = None, report: bool = True, keep_world: bool = False,
             world: dict[str, Any] | None = None) -> dict[str, Any]:
    from polarbevdet.data.nuscenes.dataroot import default_dataroot, detect_version
    from polarbevdet.data.infofiles.prepare import prepare_data
    from polarbevdet.engine.budget import size_to_minutes
    from polarbevdet.engine.config import default_recipe, get_recipe
    from polarbevdet.engine.loop import TrainRequest, run_training
    from polarbevdet.engine.periodic_eval import EvalSpec
    from polarbevdet.eval.report import write_report
    from polarbevdet.inference.evaluate_checkpoint import evaluate_checkpoint
    from polarbevdet.model.presets import get_preset
    from polarbevdet.synthetic import SyntheticConfig, make_synthetic
    from polarbevdet.utils.outdir import OutputFolder

    if not minutes > 0:
        raise UserError(f"--minutes {minutes}: expected a positive number")
    heldout_root = Path(dataroot) if dataroot is not None else default_dataroot()
    heldout_version = detect_version(heldout_root)
    model_cfg = get_preset(preset)
    check_demo_preset(preset, model_cfg)
    train_cfg = get_recipe(default_recipe(preset))
    world_cfg = SyntheticConfig(**{**DEMO_WORLD, **(world or {})}).validated()
    folder = OutputFolder(out, command="demo")
    t0 = time.perf_counter()
    say = (lambda text: print(text, flush=True)) if report else (lambda text: None)
    with folder as stage:
        say(f"demo: generating a training world ({world_cfg.scenes} scenes x {world_cfg.samples_per_scene} key frames, "
            f"seed {world_cfg.seed})")
        gen = make_synthetic(stage / "world", world_cfg, progress=report)
        world_split = _split_file(stage / "world", world_cfg.version, TRAIN_SPLIT, stage / "world_split.json")
        prepare_data(dataroot=stage / "world", version=world_cfg.version, out=stage / "world_infos",
                     split_file=world_split)
        held_split = _split_file(heldout_root, heldout_version, HELDOUT_SPLIT, stage / "heldout_split.json")
        prepare_data(dataroot=heldout_root, version=heldout_version, out=stage / "infos", split_file=held_split)
        spec = EvalSpec(infos=str(stage / "infos"), split=HELDOUT_SPLIT, dataroot=str(heldout_root),
                        version=heldout_version, every=1, split_file=str(held_split))
        request = TrainRequest(preset=preset, model_cfg=model_cfg, train_cfg=train_cfg,
                               infos=stage / "world_infos" / f"infos_{TRAIN_SPLIT}.npz", dataroot=stage / "world",
                               run_dir=stage / "run", max_minutes=minutes, device=device, report=report,
                               command=["polarbev", "demo"])
        request = size_to_minutes(request, minutes, message=say)
        every = max(1, -(-request.train_cfg.max_steps // EVALUATIONS))  # ceil: the last evaluation is the end's
        request = dataclasses.replace(request, train_cfg=dataclasses.replace(request.train_cfg, checkpoint_every=every),
                                      eval_spec=dataclasses.replace(spec, every=every))
        summary = run_training(request)
        ev = evaluate_checkpoint(checkpoint=stage / "run", infos=stage / "infos", dataroot=heldout_root,
                                 version=heldout_version, split=HELDOUT_SPLIT, split_file=held_split,
                                 out_dir=stage / "eval", device=device)
        write_report(ev.result, stage / "eval")
        picture = _draw_heldout_frame(stage, heldout_root, heldout_version, ev, device=device)
        if not keep_world:
            shutil.rmtree(stage / "world")
            shutil.rmtree(stage / "world_infos")
        s = ev.result.summary
        doc = {
            "preset": preset, "world": {**dataclasses.asdict(world_cfg), "samples": gen["samples"],
                                        "generation_s": gen["seconds"], "kept": keep_world},
            "heldout": {"dataroot": str(heldout_root), "version": heldout_version, "split": HELDOUT_SPLIT,
                        "samples": ev.prediction.samples},
            "steps": summary.step, "train_minutes": summary.elapsed_s / 60, "train_samples_per_s": summary.samples_per_s,
            "data_wait": summary.data_wait, "inference_samples_per_s": ev.prediction.samples_per_s,
            "NDS": s["nd_score"], "mAP": s["mean_ap"], **{k: s["tp_errors"][k] for k in s["tp_errors"]},
            "AP": s["mean_dist_aps"], "curves": "run/curves.png", "picture": picture,
            "total_minutes": (time.perf_counter() - t0) / 60,
        }
        (stage / "demo_summary.json").write_text(json.dumps(doc, indent=2) + "\n")
    doc["out"] = str(folder.path)
    return doc


def _draw_heldout_frame(stage: Path, root: Path, version: str, ev, *, device: str | None) -> str:
    """A picture of the held-out frame with the most scored GT boxes, with the detections of the scored model."""
    from polarbevdet.analysis.plots import save_png
    from polarbevdet.analysis.scene_view import load_views
    from polarbevdet.analysis.visualize import overlay_grid, render_sample
    from polarbevdet.data.infofiles.infos import load_infos
    from polarbevdet.data.nuscenes.tables import NuScenesTables

    records = list(load_infos(stage / "infos" / f"infos_{HELDOUT_SPLIT}.npz"))
    best = max(records, key=lambda r: int((r.gt.num_points > 0).sum()))
    tables = NuScenesTables(root, version)
    # the drawn frame's boxes from the evaluation's own results file (all held-out frames), nothing re-run
    results = json.loads((stage / "eval" / "results_nusc.json").read_text())
    one = stage / "eval" / ".picture_results.json"
    one.write_text(json.dumps({"meta": results["meta"], "results": {best.token: results["results"][best.token]}}))
    try:
        view = load_views(records=[best], tables=tables, results=one, score_thr=0.3, label="held-out key frame")[0]
    finally:
        one.unlink(missing_ok=True)
    fig = render_sample(view, dataroot=root, grid_overlay=overlay_grid(ev.model_config),
                        title=f"held-out frame {best.scene_name} {best.token}: GT green, detections blue (score >= 0.3)")
    save_png(fig, stage / "heldout_frame.png", dpi=100)
    return "heldout_frame.png"


def print_demo(doc: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"polarbev demo — {doc['preset']}: trained on a generated world, scored on "
                        f"{doc['heldout']['samples']} held-out frames ({doc['heldout']['dataroot']})")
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
    out = Path(doc["out"])
    print(f"training curves (losses, held-out NDS/mAP): {out / doc['curves']}")
    print(f"a held-out frame with its detections: {out / doc['picture']}")

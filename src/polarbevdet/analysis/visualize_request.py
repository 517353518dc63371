"""`polarbev visualize` as a typed request: every option checked before any slow work, then one library call.

    visualize_inputs(options) -> the paths `--out` must not overwrite (the CLI checks --out first)
    build_visualize_request(options) -> VisualizeRequest (validated: one source of predictions, a finite
        threshold, files present, the checkpoint readable, the device usable, the key frames selected)
    run_visualize(request, out_dir) -> rows of samples.csv (PNGs, the GIF of a scene, results_nusc.json of a
        checkpoint's inference, all written under out_dir)

The CLI (`polarbevdet_cli.visualize`) parses, builds the request, runs it inside its `OutputFolder` and prints.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from polarbevdet.errors import UserError


@dataclass
class VisualizeRequest:
    dataroot: Path
    records: list  # the key frames to draw (`scene_view.select_records`)
    tables: Any  # their tables (GT, calibration)
    label: str  # "scene NAME" or "key frame": how messages name what is drawn
    checkpoint: Any = None  # a `checkpoint.Checkpoint` whose inference of `records` gives the predictions
    batch_size: int = 4
    device: str | None = None
    score_thr: float = 0.3
    grid_overlay: bool = False
    gt_labels: bool = False
    gif_name: str | None = None  # "<scene>.gif" for a scene
    views: Any = None  # without a checkpoint: the drawn frames with the --results boxes, read (and checked) here


def visualize_inputs(*, dataroot, results, checkpoint) -> list[Path]:
    """What `--out` must not overwrite (checked by the CLI's `OutputFolder` before anything is read)."""
    from polarbevdet.data.nuscenes.dataroot import default_dataroot

    root = Path(dataroot) if dataroot is not None else default_dataroot()
    return [root] + [Path(p) for p in (results, checkpoint) if p is not None]


def build_visualize_request(*, dataroot: str | os.PathLike | None, version: str | None, sample: str | None,
                            scene: str | None, results: str | os.PathLike | None,
                            checkpoint: str | os.PathLike | None, batch_size: int = 4, device: str | None = None,
                            score_thr: float = 0.3, grid_overlay: bool = False,
                            gt_labels: bool = False) -> VisualizeRequest:
    """The options of `polarbev visualize` -> a validated request (a one-line `UserError` naming the option)."""
    from polarbevdet.analysis.scene_view import load_views, select_records
    from polarbevdet.data.nuscenes.dataroot import default_dataroot, detect_version
    from polarbevdet.utils.checks import existing_file, positive_int

    if (sample is None) == (scene is None):
        raise UserError("give exactly one of --sample TOKEN and --scene NAME")
    if not math.isfinite(score_thr):
        raise UserError(f"--score-thr {score_thr}: expected a finite number")
    positive_int("--batch-size", batch_size)
    if results is not None and checkpoint is not None:
        raise UserError("--results and --checkpoint: give one source of predictions, not both")
    results_path = existing_file(results, option="--results", what="results file") if results is not None else None
    if checkpoint is not None and not Path(checkpoint).exists():
        raise UserError(f"--checkpoint {checkpoint}: checkpoint not found")
    root = Path(dataroot) if dataroot is not None else default_dataroot()
    ckpt = None
    if checkpoint is not None:
        from polarbevdet.checkpoint import resolve_checkpoint
        from polarbevdet.utils.device import resolve_device

        resolve_device(device)
        ckpt = resolve_checkpoint(checkpoint)  # a missing or corrupt checkpoint: one line, nothing written
    ver = version if version is not None else detect_version(root)
    tables, records = select_records(dataroot=root, version=ver, sample=sample, scene=scene)
    label = f"scene {scene}" if scene is not None else "key frame"  # in messages: "of the drawn ..."
    views = None
    if ckpt is None:  # a bad results file is an error before anything is written
        views = load_views(records=records, tables=tables, results=results_path, score_thr=score_thr, label=label)
    return VisualizeRequest(
        dataroot=root, records=records, tables=tables, label=label, views=views, checkpoint=ckpt,
        batch_size=batch_size, device=device, score_thr=score_thr, grid_overlay=grid_overlay, gt_labels=gt_labels,
        gif_name=f"{scene}.gif" if scene is not None else None)


def run_visualize(req: VisualizeRequest, out_dir: str | os.PathLike) -> list[dict]:
    """Draw the request's key frames into `out_dir`; returns the rows of samples.csv (also written there)."""
    import pandas as pd

    from polarbevdet.analysis.report import write_csv
    from polarbevdet.analysis.scene_view import load_views, predict_records
    from polarbevdet.analysis.visualize import overlay_grid, render_views

    out_dir = Path(out_dir)
    views = req.views
    if req.checkpoint is not None:
        results = predict_records(checkpoint=req.checkpoint, records=req.records, dataroot=req.dataroot,
                                  out_path=out_dir / "results_nusc.json", batch_size=req.batch_size, device=req.device)
        views = load_views(records=req.records, tables=req.tables, results=results, score_thr=req.score_thr,
                           label=req.label)
    model_config = req.checkpoint.model_config() if req.checkpoint is not None else None
    grid = overlay_grid(model_config) if req.grid_overlay else None  # the checkpoint model's, else PolarGrid()
    rows = render_views(views, dataroot=req.dataroot, out_dir=out_dir, grid_overlay=grid, label_gt=req.gt_labels,
                        gif_name=req.gif_name)
    write_csv(pd.DataFrame(rows), out_dir / "samples.csv")
    return rows


__all__ = ["VisualizeRequest", "build_visualize_request", "run_visualize", "visualize_inputs"]

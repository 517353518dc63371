"""`polarbev visualize`: pictures of key frames (the rig's cameras with projected wireframes + a BEV panel).

Thin layer: options -> `polarbevdet.analysis.scene_view` (samples, GT, predictions in ego) ->
`polarbevdet.analysis.visualize.render_views` (PNGs, GIF) -> samples.csv and a rich table. The predictions
come from `--results R.json`, or from `--checkpoint C`: inference of exactly the drawn key frames
(`scene_view.predict_records`) into `--out`/results_nusc.json, then the same drawing. `--grid-overlay` draws
the checkpoint model's BEV grid when there is one, the default `PolarGrid()` otherwise.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from polarbevdet_cli.common import batch_size_option


def register(app: typer.Typer) -> None:
    @app.command("visualize")
    def visualize(
        dataroot: Optional[Path] = typer.Option(
            None, "--dataroot", metavar="DIR",
            help="nuScenes dataroot with camera images. Default: the embedded data_samples/."),
        version: Optional[str] = typer.Option(
            None, "--version", metavar="NAME",
            help="version folder, e.g. v1.0-mini. Default: the dataroot's only one."),
        sample: Optional[str] = typer.Option(None, "--sample", metavar="TOKEN",
                                             help="sample token of the key frame to draw."),
        scene: Optional[str] = typer.Option(
            None, "--scene", metavar="NAME",
            help="scene name (e.g. scene-0061): draw all its key frames and an animated GIF."),
        results: Optional[Path] = typer.Option(
            None, "--results", metavar="FILE",
            help="nuScenes results JSON whose boxes to draw (blue, labelled 'class score'); GT is green."),
        checkpoint: Optional[Path] = typer.Option(
            None, "--checkpoint", metavar="FILE",
            help="instead of --results: a polarbev train checkpoint (file or run directory); inference of the "
                 "drawn key frames only, written to results_nusc.json in the output folder."),
        batch_size: int = batch_size_option(4, "with --checkpoint: inference batch size."),
        device: Optional[str] = typer.Option(None, "--device", metavar="DEVICE",
                                             help="with --checkpoint: cpu, cuda or cuda:N."),
        score_thr: float = typer.Option(0.3, "--score-thr", metavar="X",
                                        help="draw predictions with detection_score >= this."),
        grid_overlay: bool = typer.Option(
            False, "--grid-overlay",
            help="draw a BEV grid in the BEV panel: with --checkpoint the model's own grid (polar: every spoke and "
                 "ring; Cartesian: its cell lines), else (--results or GT only) the default polar grid 256 x 64 "
                 "over 0-51.2 m. Lines closer than 0.8 m are thinned to every k-th one."),
        gt_labels: bool = typer.Option(False, "--gt-labels", help="also write the class name at each GT box."),
        out: Path = typer.Option(..., "--out", metavar="DIR",
                                 help="folder for the PNGs, the GIF (--scene) and samples.csv."),
    ) -> None:
        """Draw key frames: the cameras with GT/prediction wireframes and a bird's-eye view."""
        import math

        from polarbevdet.analysis.report import print_visualized, write_csv
        from polarbevdet.analysis.scene_view import load_views, select_records
        from polarbevdet.analysis.visualize import overlay_grid, render_views
        from polarbevdet.data.nuscenes.dataroot import default_dataroot, detect_version
        from polarbevdet.errors import UserError
        from polarbevdet.utils.outdir import OutputFolder

        if (sample is None) == (scene is None):
            raise UserError("give exactly one of --sample TOKEN and --scene NAME")
        if not math.isfinite(score_thr):
            raise UserError(f"--score-thr {score_thr}: expected a finite number")
        from polarbevdet_cli.common import input_file

        if results is not None and checkpoint is not None:
            raise UserError("--results and --checkpoint: give one source of predictions, not both")
        if results is not None:
            results = input_file(results, option="--results", what="results file")
        if checkpoint is not None and not checkpoint.exists():
            raise UserError(f"--checkpoint {checkpoint}: checkpoint not found")
        root = dataroot if dataroot is not None else default_dataroot()
        inputs = [root] + [p for p in (results, checkpoint) if p is not None]
        folder = OutputFolder(out, command="visualize", inputs=inputs)  # validates --out before any work
        ckpt, model_config = None, None
        if checkpoint is not None:
            from polarbevdet.checkpoint import resolve_checkpoint
            from polarbevdet.utils.device import resolve_device

            resolve_device(device)
            ckpt = resolve_checkpoint(checkpoint)  # a missing or corrupt checkpoint: one line, nothing written
            model_config = ckpt.model_config()
        ver = version if version is not None else detect_version(root)
        tables, records = select_records(dataroot=root, version=ver, sample=sample, scene=scene)
        label = f"scene {scene}" if scene is not None else "key frame"  # in messages: "of the drawn ..."
        views = None
        if ckpt is None:
            views = load_views(records=records, tables=tables, results=results, score_thr=score_thr, label=label)
        import pandas as pd

        gif = f"{scene}.gif" if scene is not None else None
        with folder as tmp:
            if ckpt is not None:
                from polarbevdet.analysis.scene_view import predict_records

                made = predict_records(checkpoint=ckpt, records=records, dataroot=root,
                                       out_path=tmp / "results_nusc.json", batch_size=batch_size, device=device)
                views = load_views(records=records, tables=tables, results=made, score_thr=score_thr, label=label)
            grid = overlay_grid(model_config) if grid_overlay else None  # the checkpoint model's, else PolarGrid()
            rows = render_views(views, dataroot=root, out_dir=tmp, grid_overlay=grid, label_gt=gt_labels,
                                gif_name=gif)
            write_csv(pd.DataFrame(rows), tmp / "samples.csv")
        print_visualized(rows)
        extra = f" and {gif}" if gif else ""
        made = ", results_nusc.json" if ckpt is not None else ""
        print(f"wrote {len(rows)} PNG(s){extra}{made} and samples.csv to {out}")

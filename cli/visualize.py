"""`polarbev visualize`: pictures of key frames (the rig's cameras with projected wireframes + a BEV panel).

Thin layer: options -> `polarbevdet.analysis.visualize_request` (a validated request) -> `polarbevdet.analysis.scene_view` (samples, GT, predictions in ego) ->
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
        from polarbevdet.analysis.report import print_visualized
        from polarbevdet.analysis.visualize_request import build_visualize_request, run_visualize, visualize_inputs
        from polarbevdet.utils.outdir import OutputFolder

        folder = OutputFolder(out, command="visualize",  # validates --out before anything is read
                              inputs=visualize_inputs(dataroot=dataroot, results=results, checkpoint=checkpoint))
        req = build_visualize_request(dataroot=dataroot, version=version, sample=sample, scene=scene, results=results,
                                      checkpoint=checkpoint, batch_size=batch_size, device=device,
                                      score_thr=score_thr, grid_overlay=grid_overlay, gt_labels=gt_labels)
        with folder as tmp:
            rows = run_visualize(req, tmp)
        print_visualized(rows)
        extra = f" and {req.gif_name}" if req.gif_name else ""
        made = ", results_nusc.json" if req.checkpoint is not None else ""
        print(f"wrote {len(rows)} PNG(s){extra}{made} and samples.csv to {out}")

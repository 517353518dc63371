"""`polarbev eval`: score a nuScenes detection results file with the devkit-identical metric (polarbevdet.eval).

Thin layer: options -> `polarbevdet.eval.evaluate.evaluate_results` -> report. The library is imported inside
the command so that start-up stays fast and torch is never imported on this path. The source of the
detections is one option group (`--results` today); inference from a checkpoint plugs in beside it.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("eval")
    def evaluate(
        results: Optional[Path] = typer.Option(
            None, "--results", help="nuScenes results JSON ({'meta': ..., 'results': {sample_token: \\[boxes]}})."),
        dataroot: Optional[Path] = typer.Option(
            None, "--dataroot", help="nuScenes dataroot (holds <version>/). Default: the embedded data_samples/."),
        version: Optional[str] = typer.Option(
            None, "--version", help="version folder, e.g. v1.0-trainval. Default: the dataroot's only one."),
        split: str = typer.Option(
            ..., "--split", help="split to score: a predefined nuScenes split (val, mini_val, ...; the devkit's "
                                 "version check applies), a name of <version>/splits.json, or a name of --split-file."),
        split_file: Optional[Path] = typer.Option(
            None, "--split-file", help='JSON {"name": \\[scene names]}: evaluate its split --split (custom split).'),
        out: Path = typer.Option(..., "--out", help="folder for metrics_summary.json, per_class.csv (and "
                                                     "distance_breakdown.csv)."),
        distance_bins: Optional[str] = typer.Option(
            None, "--distance-bins", help="ego-distance bin edges in metres, e.g. 0,10,20,30,40,50: AP per bin "
                                          "-> distance_breakdown.csv."),
        config: Optional[Path] = typer.Option(
            None, "--config", help="devkit-style detection config JSON. Default: detection_cvpr_2019."),
    ) -> None:
        """Evaluate detections on a nuScenes split: NDS, mAP, mATE/mASE/mAOE/mAVE/mAAE, per-class AP."""
        from polarbevdet.errors import UserError
        from polarbevdet.eval.config import DetectionConfig
        from polarbevdet.eval.distance import parse_distance_bins
        from polarbevdet.eval.evaluate import evaluate_results
        from polarbevdet.eval.report import print_report, write_report
        from polarbevdet.eval.results import ResultsValidationError
        from polarbevdet.data.dataroot import default_dataroot, detect_version

        if results is None:
            raise UserError("--results: give the nuScenes results JSON to evaluate")
        cfg = DetectionConfig.load(config) if config is not None else DetectionConfig.default()
        bins = parse_distance_bins(distance_bins) if distance_bins is not None else None
        root = dataroot if dataroot is not None else default_dataroot()
        ver = version if version is not None else detect_version(root)
        try:
            result = evaluate_results(results, root, ver, split, split_file=split_file, cfg=cfg, distance_bins=bins)
        except ResultsValidationError as exc:
            for line in exc.lines():
                print(f"error: {line}", file=sys.stderr)
            raise typer.Exit(code=exc.exit_code) from None
        for w in result.warnings:
            print(f"warning: {w}", file=sys.stderr)
        paths = write_report(result, out)
        print_report(result)
        n = len(result.split.sample_tokens) if result.split is not None else 0
        print(f"evaluated {n} samples of split {split!r} ({ver}); wrote {', '.join(p.name for p in paths)} to {out}")

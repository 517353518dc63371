"""`polarbev eval`: score a nuScenes detection results file with the devkit-identical metric (polarbevdet.eval).

Thin layer: options -> `polarbevdet.eval.evaluate.evaluate_results` -> report. The library is imported inside
the command so that start-up stays fast and torch is never imported on this path. The source of the
detections is one of `--results` (a file), `--checkpoint` (PyTorch inference, `evaluate_checkpoint.py`) and
`--onnx` (an exported graph in ONNX Runtime, `evaluate_onnx.py`).
`--out` is checked before anything is read and written through `OutputFolder` (docs/architecture.md).
"""

from __future__ import annotations

import sys
from typing import Optional

import typer

from polarbevdet_cli.common import batch_size_option

def register(app: typer.Typer) -> None:
    @app.command("eval")
    def evaluate(
        results: Optional[str] = typer.Option(
            None, "--results", metavar="FILE",
            help="nuScenes results JSON ({'meta': ..., 'results': {sample_token: \\[boxes]}}); or use --checkpoint / "
                 "--onnx."),
        dataroot: Optional[str] = typer.Option(
            None, "--dataroot", metavar="DIR",
            help="nuScenes dataroot (holds <version>/). Default: the embedded data_samples/."),
        version: Optional[str] = typer.Option(
            None, "--version", metavar="NAME", help="version folder, e.g. v1.0-trainval. Default: the dataroot's "
                                                    "only one."),
        split: str = typer.Option(
            ..., "--split", metavar="NAME",
            help="split to score: a predefined nuScenes split (val, mini_val, ...; the devkit's version check "
                 "applies), a name of <version>/splits.json, or a name of --split-file."),
        split_file: Optional[str] = typer.Option(
            None, "--split-file", metavar="FILE",
            help='JSON {"name": \\[scene names]}: evaluate its split --split (custom split).'),
        out: str = typer.Option(
            ..., "--out", metavar="DIR",
            help="folder for metrics_summary.json, per_class.csv (and distance_breakdown.csv); new, empty, or "
                 "an earlier polarbev output, which is replaced as a whole."),
        distance_bins: Optional[str] = typer.Option(
            None, "--distance-bins", metavar="LIST",
            help="ego-distance bin edges in metres, e.g. 0,10,20,30,40,50: AP per bin -> distance_breakdown.csv."),
        config: Optional[str] = typer.Option(
            None, "--config", metavar="FILE", help="devkit-style detection config JSON. Default: detection_cvpr_2019."),
        checkpoint: Optional[str] = typer.Option(
            None, "--checkpoint", metavar="FILE",
            help="instead of --results: a polarbev train checkpoint, or a run directory (its newest checkpoint); "
                 "inference writes DIR/results_nusc.json, then the metric runs on it."),
        onnx: Optional[str] = typer.Option(
            None, "--onnx", metavar="FILE",
            help="instead of --results: the model.onnx of `polarbev export` (export.json beside it), run in ONNX "
                 "Runtime; inference writes DIR/results_nusc.json, then the metric runs on it."),
        infos: Optional[str] = typer.Option(
            None, "--infos", metavar="DIR", help="with --checkpoint / --onnx: prepare-data's folder "
                                                 "(infos_<split>.npz)."),
        batch_size: Optional[int] = batch_size_option(
            None, "with --checkpoint: inference batch (default 4; an ONNX graph's batch is fixed at export)."),
        format_only: bool = typer.Option(
            False, "--format-only", help="with --checkpoint / --onnx: write results_nusc.json only, no metric."),
        no_ema: bool = typer.Option(False, "--no-ema", help="with --checkpoint: the raw weights instead of the EMA."),
        revolve: bool = typer.Option(
            False, "--revolve", help="with --checkpoint: the revolving test: every image is fed at its clockwise "
                                     "neighbour's camera slot, predictions are rotated back (docs/analysis.md)."),
        revolve_step: Optional[int] = typer.Option(
            None, "--revolve-step", metavar="K", help="with --revolve: camera slots to turn the rig by (default 1; "
                                                      "K x 60 degrees clockwise)."),
        revolve_mode: Optional[str] = typer.Option(
            None, "--revolve-mode", metavar="NAME", help="with --revolve: rig (default) or slots, as for revolve-test "
                                                         "(docs/analysis.md)."),
        device: Optional[str] = typer.Option(None, "--device", metavar="DEVICE", help="with --checkpoint: cpu, "
                                                                                      "cuda or cuda:N."),
        eval_fov: Optional[str] = typer.Option(
            None, "--eval-fov", metavar="LIST",
            help="score only GT and predictions inside a field of view of the key ego frame: AZ0,AZ1,RMAX "
                 "(azimuth [AZ0, AZ1) in degrees, 0 ahead, counter-clockwise; radius < RMAX m about the ego "
                 "origin), or 'grid' with --checkpoint / --onnx: the model's polar grid (its azimuth range and "
                 "radii about its BEV origin). Stated in the report (docs/metric.md)."),
    ) -> None:
        """Evaluate detections on a nuScenes split: NDS, mAP, mATE/mASE/mAOE/mAVE/mAAE, per-class AP."""
        from polarbevdet.data.nuscenes.dataroot import resolve_dataroot
        from polarbevdet.errors import UserError
        from polarbevdet.eval.config import DetectionConfig
        from polarbevdet.eval.distance import parse_distance_bins
        from polarbevdet.eval.evaluate import evaluate_results
        from polarbevdet.eval.report import print_report, write_report
        from polarbevdet.eval.results import ResultsValidationError
        from polarbevdet.utils.outdir import OutputFolder
        from polarbevdet.utils.checks import existing_file

        from polarbevdet.inference.revolve_options import check_revolve_options

        from polarbevdet.eval.fov import GRID, parse_eval_fov

        step, mode = check_revolve_options(revolve=revolve, step=revolve_step, mode=revolve_mode)
        fov = parse_eval_fov(eval_fov) if eval_fov is not None else None
        if fov is not None and format_only:
            raise UserError("--eval-fov restricts the metric; --format-only runs none (drop one of them)")
        sources = [flag for flag, given in (("--results", results), ("--checkpoint", checkpoint), ("--onnx", onnx))
                   if given is not None]
        if len(sources) > 1:
            raise UserError(f"{' and '.join(sources)}: give one source of detections, not several")
        if onnx is not None:
            from polarbevdet_cli.evaluate_onnx import run_onnx_eval

            for flag, used in (("--batch-size", batch_size is not None), ("--no-ema", no_ema), ("--revolve", revolve),
                               ("--device", device is not None)):
                if used:
                    raise UserError(f"{flag} needs --checkpoint (an ONNX graph's batch and weights are fixed at "
                                    "export; it runs in ONNX Runtime on the CPU)")
            run_onnx_eval(onnx=onnx, infos=infos, dataroot=dataroot, version=version, split=split,
                          split_file=split_file, out=out, distance_bins=distance_bins, config=config,
                          format_only=format_only, eval_fov=fov)
            return
        if checkpoint is not None:
            from polarbevdet_cli.evaluate_checkpoint import run_checkpoint_eval

            run_checkpoint_eval(checkpoint=checkpoint, infos=infos, dataroot=dataroot, version=version, split=split,
                                split_file=split_file, out=out, distance_bins=distance_bins, config=config,
                                batch_size=4 if batch_size is None else batch_size, format_only=format_only,
                                use_ema=not no_ema, revolve_step=step, revolve_mode=mode, device=device,
                                eval_fov=fov)
            return
        if results is None:
            raise UserError("--results, --checkpoint or --onnx: give the nuScenes results JSON to evaluate, a "
                            "checkpoint or an exported graph")
        for flag, used in (("--infos", infos is not None), ("--format-only", format_only), ("--no-ema", no_ema),
                           ("--revolve", revolve), ("--batch-size", batch_size is not None)):
            if used:
                raise UserError(f"{flag} needs --checkpoint")
        if fov == GRID:
            raise UserError("--eval-fov grid needs --checkpoint or --onnx (a results file has no grid); give the "
                            "field of view as AZ0,AZ1,RMAX (degrees, degrees, metres)")
        res = existing_file(results, option="--results", what="results file")
        from polarbevdet.eval.results import check_results_file_kind

        check_results_file_kind(res)  # a checkpoint passed as --results: say so, before any token is looked for
        sf = existing_file(split_file, option="--split-file", what="split file") if split_file is not None else None
        cfg_file = existing_file(config, option="--config", what="config file") if config is not None else None
        folder = OutputFolder(out, command="eval", inputs=[p for p in (res, sf, cfg_file) if p is not None])
        cfg = DetectionConfig.load(cfg_file) if cfg_file is not None else DetectionConfig.default()
        bins = parse_distance_bins(distance_bins) if distance_bins is not None else None
        root, ver = resolve_dataroot(dataroot, version)
        hint = f"the default dataroot {root} ({ver})" if dataroot is None else None
        try:
            result = evaluate_results(results_path=res, dataroot=root, version=ver, split=split, split_file=sf,
                                      cfg=cfg, distance_bins=bins, foreign_hint=hint, fov=fov)
        except ResultsValidationError as exc:
            for line in exc.lines():
                print(f"error: {line}", file=sys.stderr)
            raise typer.Exit(code=exc.exit_code) from None
        for w in result.warnings:
            print(f"warning: {w}", file=sys.stderr)
        with folder as tmp:
            names = [p.name for p in write_report(result, tmp)]
        print_report(result)
        n = len(result.split.sample_tokens) if result.split is not None else 0
        print(f"evaluated {n} samples of split {split!r} ({ver}); wrote {', '.join(names)} to {folder.path}")

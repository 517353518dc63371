"""`polarbev distance-breakdown`: mAP and per-class AP per ego-distance interval for several inputs.

Thin layer: options -> input sources (`polarbevdet.analysis.sources`: `--results NAME=R.json` files and
`--checkpoint NAME=C` checkpoints, run on the split into `--out`/predictions/NAME/results_nusc.json) ->
`distance_breakdown_table` (the metric's `evaluate_results(..., distance_bins=...)`) -> CSV, PNG, rich table.
Every input is checked before any slow work.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer

from polarbevdet_cli.common import batch_size_option

DEFAULT_BINS = "0,10,20,30,40,50"
PREDICTIONS = "predictions"  # sub-folder of --out with one results_nusc.json per checkpoint input


def register(app: typer.Typer) -> None:
    @app.command("distance-breakdown")
    def distance_breakdown(
        results: Optional[List[str]] = typer.Option(
            None, "--results", metavar="NAME=R",
            help="NAME=R.json: a nuScenes results file and its label (repeatable; one colour per input)."),
        checkpoint: Optional[List[str]] = typer.Option(
            None, "--checkpoint", metavar="NAME=C",
            help="NAME=C: a polarbev train checkpoint (file or run directory), run on the split (needs --infos); "
                 "its results go to predictions/NAME/ in the output folder (repeatable)."),
        infos: Optional[Path] = typer.Option(
            None, "--infos", metavar="DIR", help="with --checkpoint: prepare-data's folder (infos_<split>.npz)."),
        dataroot: Optional[Path] = typer.Option(
            None, "--dataroot", metavar="DIR",
            help="nuScenes dataroot (holds <version>/). Default: the embedded data_samples/."),
        version: Optional[str] = typer.Option(
            None, "--version", metavar="NAME",
            help="version folder, e.g. v1.0-trainval. Default: the dataroot's only one."),
        split: str = typer.Option(
            ..., "--split", metavar="NAME",
            help="split to score, as for polarbev eval: a predefined nuScenes split, a name of "
                 "<version>/splits.json, or a name of --split-file."),
        split_file: Optional[Path] = typer.Option(
            None, "--split-file", metavar="FILE", help='JSON {"name": \\[scene names]}: evaluate its split --split.'),
        bins: str = typer.Option(DEFAULT_BINS, "--bins", metavar="LIST",
                                 help="ego-distance edges in metres (as eval --distance-bins; 'inf' allowed last)."),
        batch_size: int = batch_size_option(4, "with --checkpoint: inference batch size."),
        device: Optional[str] = typer.Option(None, "--device", metavar="DEVICE",
                                             help="with --checkpoint: cpu, cuda or cuda:N."),
        out: Path = typer.Option(..., "--out", metavar="DIR", help="folder for distance_breakdown.csv and .png."),
        eval_fov: Optional[str] = typer.Option(
            None, "--eval-fov", metavar="LIST",
            help="score every input only inside a field of view, as polarbev eval --eval-fov: AZ0,AZ1,RMAX "
                 "(degrees, degrees, metres, about the ego origin) or 'grid' (the polar grid all --checkpoint "
                 "inputs share, about its BEV origin)."),
    ) -> None:
        """AP per ego-distance interval of each input, exactly as polarbev eval --distance-bins."""
        from polarbevdet.analysis.bins import parse_bins
        from polarbevdet.analysis.distance_breakdown import ALL, breakdown_fov, check_grid_fov, distance_breakdown_table
        from polarbevdet.eval.fov import GRID, fov_text, parse_eval_fov
        from polarbevdet.analysis.plots import distance_figure, save_png
        from polarbevdet.analysis.report import print_breakdown, write_csv
        from polarbevdet.analysis.sources import SplitRun, plan_sources
        from polarbevdet.data.nuscenes.dataroot import default_dataroot, detect_version
        from polarbevdet.errors import UserError
        from polarbevdet.utils.outdir import OutputFolder

        checkpoints = checkpoint or ()
        if checkpoints and infos is None:
            raise UserError("--checkpoint needs --infos: the prepare-data folder of the split to run on")
        if infos is not None and not checkpoints:
            raise UserError("--infos needs --checkpoint")
        plan = plan_sources(results=results or (), checkpoints=checkpoints, load=False)  # names, files present
        edges = parse_bins(bins)
        fov_spec = parse_eval_fov(eval_fov) if eval_fov is not None else None
        if fov_spec == GRID and not checkpoints:
            check_grid_fov(())  # the one-line error: results files have no grid
        root = dataroot if dataroot is not None else default_dataroot()
        folder = OutputFolder(out, command="distance-breakdown",  # validates --out before anything is read
                              inputs=[root, *plan.input_paths, *([infos] if infos else [])])
        ver = version if version is not None else detect_version(root)
        run = None
        if checkpoints:
            run = SplitRun(infos=infos, dataroot=root, version=ver, split=split, split_file=split_file,
                           batch_size=batch_size, device=device)
            run.check()  # the split's info file and the device
            plan.load_checkpoints()  # every checkpoint and its model config, before any inference
            if fov_spec == GRID:
                check_grid_fov(plan.checkpoints)  # one shared polar grid, before any inference
        with folder as tmp:
            sources = plan.resolve(run=run, work_dir=tmp / PREDICTIONS)
            info_file = run.check() if run is not None and fov_spec == GRID else None
            fov = breakdown_fov(fov_spec, checkpoints=plan.checkpoints, info_file=info_file)
            bd = distance_breakdown_table(sources=sources, dataroot=root, version=ver, split=split,
                                          split_file=split_file, edges=edges, fov=fov)
            write_csv(bd.table, tmp / "distance_breakdown.csv")
            save_png(distance_figure(bd.table, overall_map=bd.overall_map, all_label=ALL),
                     tmp / "distance_breakdown.png")
            if bd.fov is not None:  # what every input was restricted to, beside the table
                from polarbevdet.utils.atomic import write_json_atomic

                write_json_atomic(tmp / "eval_fov.json", {k: v for k, v in bd.fov.items() if not k.startswith("pred_")},
                                  indent=2)
        for w in bd.warnings:
            print(f"warning: {w}", file=sys.stderr)
        print_breakdown(bd.table, overall_map=bd.overall_map, all_label=ALL)
        if bd.fov is not None:
            shared = {k: v for k, v in bd.fov.items() if not k.startswith("pred_")}  # the GT counts are every input's
            print(f"field of view: {fov_text(shared)}")
        made = f", {PREDICTIONS}/ ({len(checkpoints)} checkpoint(s))" if checkpoints else ""
        made = (", eval_fov.json" if bd.fov is not None else "") + made
        print(f"evaluated {len(sources)} input(s) on {bd.n_samples} samples of split {split!r} ({ver}); "
              f"wrote distance_breakdown.csv, distance_breakdown.png{made} to {out}")

"""`polarbev prepare-data` (alias `prepare`): nuScenes tables -> versioned info files + summary (polarbevdet.data.infofiles.prepare)."""

from __future__ import annotations

import sys
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    def prepare_data(
        dataroot: Optional[str] = typer.Option(
            None, "--dataroot", metavar="DIR",
            help="nuScenes dataroot (holds <version>/, samples/). Default: the embedded data_samples/."),
        version: Optional[str] = typer.Option(
            None, "--version", metavar="NAME",
            help="version folder, e.g. v1.0-trainval, v1.0-mini. Default: the dataroot's only one."),
        out: str = typer.Option(
            ..., "--out", metavar="DIR",
            help="output folder for infos_<split>.npz and summary.json (new, empty, or an earlier polarbev "
                 "output, which is replaced as a whole)."),
        splits: Optional[str] = typer.Option(
            None, "--splits", metavar="LIST",
            help="comma-separated split names (default: <version>/splits.json, else the official ones)."),
        split_file: Optional[str] = typer.Option(
            None, "--split-file", metavar="FILE", help="JSON object: split name -> list of scene names."),
        tables_only: bool = typer.Option(
            False, "--tables-only", help="do not require sensor files (GT, poses and calibration only)."),
        cameras: Optional[str] = typer.Option(
            None, "--cameras", metavar="LIST",
            help="comma-separated camera channels of the rig, in slot order (default: every camera of table "
                 "sensor; a nuScenes rig in the order CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT, CAM_BACK, "
                 "CAM_BACK_LEFT, CAM_BACK_RIGHT)."),
        reference: bool = typer.Option(
            False, "--reference", help="read the tables through the reference path (one process, the dict tables) "
                                       "instead of the fast readers; the files are byte-identical."),
    ) -> None:
        """Convert a nuScenes dataroot into one info file per split and print the per-class summary."""
        from rich.console import Console

        from polarbevdet.data.nuscenes.dataroot import resolve_dataroot
        from polarbevdet.data.infofiles.prepare import prepare_data as run, summary_table
        from polarbevdet.errors import UserError
        from polarbevdet.utils.outdir import check_out_dir
        from polarbevdet.utils.checks import existing_file

        if splits is not None and split_file is not None:
            raise UserError("give either --splits or --split-file, not both")
        check_out_dir(out)  # before anything is read (prepare_data checks again, with its inputs)
        sf = existing_file(split_file, option="--split-file", what="split file") if split_file is not None else None
        root, ver = resolve_dataroot(dataroot, version)
        summary = run(root, ver, out, splits=splits, split_file=sf, tables_only=tables_only, reference=reference,
                      cameras=cameras)
        for name, s in summary["splits"].items():
            if s["samples"] == 0:
                print(f"warning: split {name!r} is empty: no key frame of its scenes in {root} ({ver}); "
                      f"infos_{name}.npz holds 0 samples", file=sys.stderr)
        console = Console()
        console.print(summary_table(summary, title=f"prepare-data {ver}"))
        console.print(f"{root} -> wrote {len(summary['splits'])} info file(s) and summary.json to {out}")

    app.command("prepare-data", help="Convert a nuScenes dataroot into one info file per split and print the "
                                     "per-class summary. Alias: prepare.")(prepare_data)
    app.command("prepare", hidden=True, help="Alias of prepare-data.")(prepare_data)

"""`polarbev prepare-data`: nuScenes tables -> versioned info files + summary (polarbevdet.data.prepare)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("prepare-data")
    def prepare_data(
        dataroot: Optional[Path] = typer.Option(
            None, "--dataroot",
            help="nuScenes dataroot (holds <version>/, samples/). Default: the embedded data_samples/."),
        version: Optional[str] = typer.Option(
            None, "--version", help="version folder, e.g. v1.0-trainval, v1.0-mini. Default: the dataroot's only one."),
        out: Path = typer.Option(..., "--out", help="output folder for infos_<split>.npz and summary.json."),
        splits: Optional[str] = typer.Option(
            None, "--splits",
            help="comma-separated split names (default: <version>/splits.json, else the official ones)."),
        split_file: Optional[Path] = typer.Option(
            None, "--split-file", help='JSON object: split name -> list of scene names.'),
        tables_only: bool = typer.Option(
            False, "--tables-only", help="do not require sensor files (GT, poses and calibration only)."),
    ) -> None:
        """Convert a nuScenes dataroot into one info file per split and print the per-class summary."""
        from rich.console import Console

        from polarbevdet.data.dataroot import default_dataroot, detect_version
        from polarbevdet.data.prepare import prepare_data as run, summary_table
        from polarbevdet.errors import UserError

        if splits is not None and split_file is not None:
            raise UserError("give either --splits or --split-file, not both")
        root = dataroot if dataroot is not None else default_dataroot()
        ver = version if version is not None else detect_version(root)
        summary = run(root, ver, out, splits=splits, split_file=split_file, tables_only=tables_only)
        console = Console()
        console.print(summary_table(summary, title=f"prepare-data {ver}"))
        console.print(f"{root} -> wrote {len(summary['splits'])} info file(s) and summary.json to {out}")

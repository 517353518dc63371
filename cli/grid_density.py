"""`polarbev grid-density`: BEV cells per m² of polar and Cartesian grids in each distance interval.

Thin layer: options -> `polarbevdet.analysis.grid_density.density_table` -> CSV, PNG, rich table. The
library is imported inside the command so that start-up stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

DEFAULT_BINS = "0,10,20,30,40,50,60,70,80"


def register(app: typer.Typer) -> None:
    @app.command("grid-density")
    def grid_density(
        preset: Optional[List[str]] = typer.Option(
            None, "--preset", metavar="NAME",
            help="model preset whose grid to include (repeatable), e.g. paper-r50-polar, tiny-cartesian."),
        grid: Optional[List[str]] = typer.Option(
            None, "--grid", metavar="SPEC",
            help="grid spec (repeatable): polar:NTxNR:RMIN-RMAX (azimuth x radius bins over RMIN-RMAX m, or "
                 "polar:NTxNR:RMAX from 0; polar:NTxNR:RMIN-RMAX:AZ0,AZ1 over the azimuths AZ0-AZ1 degrees only, "
                 "e.g. polar:256x96:0-75:-115.2,115.2), cartesian:NXxNY:H (the square ±H m) or "
                 "cartesian:NXxNY:X0,X1,Y0,Y1. "
                 "Default (no --preset/--grid): the paper's cartesian:128x128:51.2 and polar:256x64:0-51.2."),
        bins: str = typer.Option(DEFAULT_BINS, "--bins", metavar="LIST",
                                 help="distance-interval edges in metres, strictly increasing and finite."),
        out: Path = typer.Option(..., "--out", metavar="DIR",
                                 help="folder for grid_density.csv and grid_density.png."),
    ) -> None:
        """Grid density: BEV cells per m² of each grid in each distance interval, from exact areas."""
        from polarbevdet.analysis.bins import parse_bins
        from polarbevdet.analysis.grid_density import density_table
        from polarbevdet.analysis.grid_specs import select_grids
        from polarbevdet.analysis.plots import density_figure, save_png
        from polarbevdet.analysis.report import print_density, write_csv
        from polarbevdet.utils.outdir import OutputFolder

        folder = OutputFolder(out, command="grid-density")  # validates --out first
        edges = parse_bins(bins, finite=True)
        grids = select_grids(presets=preset or (), specs=grid or ())
        table = density_table(grids=grids, edges=edges)
        with folder as tmp:
            write_csv(table, tmp / "grid_density.csv")
            save_png(density_figure(table), tmp / "grid_density.png")
        print_density(table)
        print(f"wrote grid_density.csv, grid_density.png to {out}")

"""Grid density: closed forms (polar N_θ / (2π r̄ δ_r), Cartesian 1 / cell area), per-cell and Monte-Carlo
cross-checks, coverage outside the grids, grid specs and presets, and the CLI's files and bad input."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from polarbevdet.analysis.grid_density import cell_areas_in_annulus, cells_in_annulus, density_table
from polarbevdet.analysis.grid_specs import grid_spec, parse_grid_spec, preset_grid, select_grids
from polarbevdet.errors import UserError
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.model.presets import get_preset

POLAR, CART = PolarGrid(), CartesianGrid()  # the paper's 256 x 64 over 0-51.2 m and 128 x 128 over ±51.2 m


def density(grid, lo, hi) -> tuple[float, float]:
    cells, covered = cells_in_annulus(grid=grid, lo=lo, hi=hi)
    area = math.pi * (hi * hi - lo * lo)
    return cells / area, covered / area


@pytest.mark.parametrize("lo,hi", [(0.0, 0.8), (0.0, 10.4), (8.0, 16.0), (40.0, 51.2), (24.0, 24.8)])
def test_polar_density_of_whole_radial_bins(lo, hi):
    """An annulus of whole rows: N_θ cells per row over π(hi² − lo²) = N_θ / (2π r̄ δ_r), r̄ = (lo + hi) / 2."""
    d, cov = density(POLAR, lo, hi)
    expected = POLAR.n_azimuth / (2 * math.pi * 0.5 * (lo + hi) * POLAR.radius_step)
    assert d == pytest.approx(expected, rel=1e-12)
    assert cov == pytest.approx(1.0, rel=1e-12)


def test_polar_density_near_dense_far_sparse_and_zero_outside():
    d = [density(POLAR, lo, lo + 10)[0] for lo in (0, 10, 20, 30, 40)]
    assert all(a > b for a, b in zip(d, d[1:]))  # dense near, sparse far
    assert density(POLAR, 51.2, 60.0) == (0.0, 0.0)  # nothing beyond r_max
    d50, cov50 = density(POLAR, 50.0, 60.0)  # only 50-51.2 m is covered
    assert cov50 == pytest.approx((51.2**2 - 50**2) / (60**2 - 50**2), rel=1e-12)
    # row 62 = [49.6, 50.4) counts with the area fraction of [50, 50.4), row 63 = [50.4, 51.2) whole
    cells = 256 * (50.4**2 - 50**2) / (50.4**2 - 49.6**2) + 256
    assert d50 == pytest.approx(cells / (math.pi * (60**2 - 50**2)), rel=1e-12)
    inner = PolarGrid(n_azimuth=64, n_radius=10, r_min=5.0, r_max=25.0)
    assert density(inner, 0.0, 5.0) == (0.0, 0.0)  # nothing below r_min


def test_cartesian_density_inside_the_square_is_one_over_cell_area():
    for lo, hi in ((0.0, 10.0), (10.0, 20.0), (37.3, 51.2)):
        d, cov = density(CART, lo, hi)
        assert d == pytest.approx(1 / (CART.x_step * CART.y_step), rel=1e-12)
        assert cov == pytest.approx(1.0, rel=1e-12)


def test_cartesian_annulus_partly_outside_the_square():
    """50-60 m: the square's sides cut the annulus; the corners reach 72.4 m. Per-cell sum and Monte Carlo agree."""
    lo, hi = 50.0, 60.0
    cells, covered = cells_in_annulus(grid=CART, lo=lo, hi=hi)
    per_cell = cell_areas_in_annulus(grid=CART, lo=lo, hi=hi)  # 128, 128
    assert per_cell.shape == CART.shape
    assert float(per_cell.sum()) == pytest.approx(covered, rel=1e-9)
    assert float((per_cell / (CART.x_step * CART.y_step)).sum()) == pytest.approx(cells, rel=1e-9)
    rng = np.random.default_rng(1)
    n = 400_000
    pts = rng.uniform(-hi, hi, size=(n, 2))  # n, 2  uniform in the annulus' bounding box
    r = np.hypot(pts[:, 0], pts[:, 1])
    in_ann = (r >= lo) & (r < hi)
    in_sq = (np.abs(pts) < 51.2).all(axis=1)
    frac = in_sq[in_ann].mean()
    sigma = math.sqrt(frac * (1 - frac) / in_ann.sum())
    _, cov = density(CART, lo, hi)
    assert abs(cov - frac) < 4 * sigma
    assert 0.5 < cov < 0.65
    assert density(CART, 72.5, 80.0) == (0.0, 0.0)  # beyond the corners


def test_all_cells_counted_once():
    """Intervals that cover a grid count each of its cells exactly once (the paper's equal cell budget)."""
    edges = [0, 10, 20, 30, 40, 50, 60, 70, 80]
    table = density_table(grids=select_grids(), edges=edges)
    totals = table.groupby("grid")["cells"].sum()
    assert totals["polar:256x64:0-51.2"] == pytest.approx(256 * 64, rel=1e-12)
    assert totals["cartesian:128x128:51.2"] == pytest.approx(128 * 128, rel=1e-12)
    assert list(table.columns[:5]) == ["grid", "lo", "hi", "cells_per_m2", "covered_fraction"]


def test_polar_cell_areas_are_annular_sectors():
    areas = cell_areas_in_annulus(grid=POLAR, lo=0.0, hi=100.0)  # 64, 256
    rho = np.arange(65) * 0.8
    sector = 0.5 * (rho[1:] ** 2 - rho[:-1] ** 2) * (2 * math.pi / 256)  # 64
    np.testing.assert_allclose(areas, np.repeat(sector[:, None], 256, axis=1), rtol=1e-13)


def test_grid_specs_and_presets():
    g = parse_grid_spec("polar:256x64:0-51.2")
    assert g.grid == PolarGrid() and g.name == "polar:256x64:0-51.2"
    assert parse_grid_spec("polar:64x16:51.2").grid == PolarGrid(n_azimuth=64, n_radius=16)
    assert parse_grid_spec("cartesian:128x128:51.2").grid == CartesianGrid()
    rect = parse_grid_spec("cartesian:10x20:-5,15,-10,30").grid
    assert (rect.x_min, rect.x_max, rect.y_min, rect.y_max, rect.n_x, rect.n_y) == (-5, 15, -10, 30, 10, 20)
    for spec in ("polar:256x64:0-51.2", "cartesian:128x128:51.2", "cartesian:10x20:-5,15,-10,30", "polar:8x4:2.5-7"):
        assert grid_spec(parse_grid_spec(spec).grid) == spec
    assert preset_grid("paper-r50-polar").grid == PolarGrid()
    assert preset_grid("paper-r50-cartesian").grid == CartesianGrid()
    tiny = preset_grid("tiny-polar")  # whatever the tuned preset's grid is, it is the preset's, not a default
    assert tiny.grid == get_preset("tiny-polar").grid.build() and tiny.grid != PolarGrid()
    assert [g.name for g in select_grids()] == ["cartesian:128x128:51.2", "polar:256x64:0-51.2"]
    for bad in ("polar:256:51.2", "polar:0x64:51.2", "polar:256x64:60-50", "cartesian:128x128:-5", "square:1x1:1",
                "cartesian:4x4:1,1,0,2", "polar:256x64:inf"):
        with pytest.raises(UserError):
            parse_grid_spec(bad)
    with pytest.raises(UserError, match="unknown model preset"):
        preset_grid("paper-r51")
    with pytest.raises(UserError, match="twice"):
        select_grids(presets=["paper-r50-polar", "paper-r50-polar"])


def run_cli(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, POLARBEV_PROGRESS="0", COLUMNS="160")
    return subprocess.run([sys.executable, "-m", "polarbevdet_cli.main", "grid-density", *args],
                          capture_output=True, text=True, env=env, timeout=120)


def test_cli_default_writes_csv_png_and_table(tmp_path):
    out = tmp_path / "density"
    proc = run_cli("--out", str(out), "--preset", "tiny-polar", "--grid", "polar:256x64:0-51.2",
                   "--grid", "cartesian:128x128:51.2")
    assert proc.returncode == 0, proc.stderr
    table = pd.read_csv(out / "grid_density.csv")
    assert list(table["grid"].unique()) == ["tiny-polar", "polar:256x64:0-51.2", "cartesian:128x128:51.2"]
    ref = density_table(grids=select_grids(presets=["tiny-polar"], specs=["polar:256x64:0-51.2",
                                                                           "cartesian:128x128:51.2"]),
                        edges=[0, 10, 20, 30, 40, 50, 60, 70, 80])
    np.testing.assert_array_equal(table["cells_per_m2"].to_numpy(), ref["cells_per_m2"].to_numpy())  # exact round trip
    png = out / "grid_density.png"
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "cells/m²" in proc.stdout and "10.1778" in proc.stdout  # polar 0-10 m


@pytest.mark.parametrize("args,needle", [
    (["--grid", "polar:256x64"], "--grid 'polar:256x64'"),
    (["--grid", "cartesian:0x128:51.2"], "cell counts"),
    (["--bins", "0,20,10"], "--bins"),
    (["--bins", "0,10,inf"], "finite"),
    (["--preset", "nope"], "unknown model preset 'nope'"),
])
def test_cli_bad_input_is_one_line_and_writes_nothing(tmp_path, args, needle):
    out = tmp_path / "out"
    proc = run_cli("--out", str(out), *args)
    err = proc.stderr.strip()
    assert proc.returncode == 2, proc.stderr
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and "Traceback" not in proc.stderr
    assert needle in err, err
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_cli_refuses_foreign_out_folder(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    proc = run_cli("--out", str(out))
    assert proc.returncode == 2 and "not empty" in proc.stderr
    assert (out / "notes.txt").read_text() == "keep me" and sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    file_out = tmp_path / "a_file"
    file_out.write_text("x")
    proc = run_cli("--out", str(file_out))
    assert proc.returncode == 2 and "not a folder" in proc.stderr

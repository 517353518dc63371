"""Partial-azimuth grids in the analyses: `grid-density` specs with an azimuth range (and their exact areas), and
`distance-breakdown --eval-fov` (every input restricted alike, stated beside the table)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fov_cases import V, write_fov_root
from polarbevdet.analysis.grid_density import cell_areas_in_annulus, cells_in_annulus
from polarbevdet.analysis.grid_specs import grid_spec, parse_grid_spec
from polarbevdet.errors import UserError
from polarbevdet.geometry.grids import PolarGrid

WAYMO_SPEC = "polar:256x96:0-75:-115.2,115.2"


def test_partial_polar_specs_parse_and_round_trip():
    g = parse_grid_spec(WAYMO_SPEC).grid
    assert (g.n_azimuth, g.n_radius, g.r_max) == (256, 96, 75.0) and not g.periodic
    assert (g.theta_min, g.theta_max) == (-0.64 * math.pi, 0.64 * math.pi)
    assert g.azimuth_step == pytest.approx(math.pi / 200, rel=1e-14)  # facts §8
    assert grid_spec(g) == WAYMO_SPEC and parse_grid_spec(grid_spec(g)).grid == g
    assert grid_spec(parse_grid_spec("polar:256x64:0-51.2").grid) == "polar:256x64:0-51.2"  # the full turn: unchanged
    assert parse_grid_spec("polar:256x64:0-51.2:-180,180").grid == PolarGrid()
    rear = parse_grid_spec("polar:64x16:1-40:90,270").grid  # across ±180°
    assert rear.theta_max > math.pi and parse_grid_spec(grid_spec(rear)).grid == rear
    for bad in ("polar:256x96:0-75:115,-115", "polar:256x96:0-75:-200,0", "polar:256x96:0-75:-90,300",
                "polar:256x96:0-75:-90"):
        with pytest.raises(UserError, match="--grid"):
            parse_grid_spec(bad)


def test_partial_grid_density_is_the_full_turns_over_its_sector():
    part = parse_grid_spec(WAYMO_SPEC).grid
    full = PolarGrid(n_azimuth=256, n_radius=96, r_max=75.0)
    share = part.azimuth_span / (2 * math.pi)  # 0.64
    for lo, hi in ((0.0, 10.0), (12.3, 40.0), (70.0, 80.0)):
        cells_p, area_p = cells_in_annulus(grid=part, lo=lo, hi=hi)
        cells_f, area_f = cells_in_annulus(grid=full, lo=lo, hi=hi)
        assert cells_p == pytest.approx(cells_f, rel=1e-12)  # every row keeps its N_θ cells
        assert area_p == pytest.approx(share * area_f, rel=1e-12)  # covering 64 % of the annulus
        np.testing.assert_allclose(cell_areas_in_annulus(grid=part, lo=lo, hi=hi).sum(), area_p, rtol=1e-12)
    # exact sector areas: a row's cell is an annular sector of angle Δθ
    areas = cell_areas_in_annulus(grid=part, lo=0.0, hi=1e3)
    rho = np.arange(97) * part.radius_step
    np.testing.assert_allclose(areas[:, 0], 0.5 * part.azimuth_step * (rho[1:] ** 2 - rho[:-1] ** 2), rtol=1e-12)


def test_grid_density_cli_takes_a_partial_spec(tmp_path, capsys):
    from polarbevdet_cli.main import main

    assert main(["grid-density", "--grid", WAYMO_SPEC, "--grid", "polar:256x96:0-75", "--bins", "0,20,40",
                 "--out", str(tmp_path / "d")]) == 0
    csv = (tmp_path / "d" / "grid_density.csv").read_text()
    assert WAYMO_SPEC in csv
    capsys.readouterr()


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_fov_root(tmp_path_factory.mktemp("fovroot"))


def test_distance_breakdown_with_a_field_of_view(root, tmp_path, capsys):
    import pandas as pd

    from polarbevdet_cli.main import main

    r, path, _ = root
    args = ["distance-breakdown", "--results", f"a={path}", "--dataroot", str(r), "--version", V, "--split", "all",
            "--bins", "0,20,40"]
    assert main([*args, "--out", str(tmp_path / "plain")]) == 0
    assert main([*args, "--out", str(tmp_path / "fov"), "--eval-fov=-60,60,30"]) == 0
    printed = capsys.readouterr().out
    assert "field of view: azimuth [-60°, 60°), r < 30 m about the ego origin" in printed
    assert "6 GT were dropped, 2 GT scored" in printed
    fov = json.loads((tmp_path / "fov" / "eval_fov.json").read_text())
    assert fov["gt_outside"] == 6 and "pred_outside" not in fov  # predictions differ per input; the GT does not
    assert not (tmp_path / "plain" / "eval_fov.json").exists()
    plain = pd.read_csv(tmp_path / "plain" / "distance_breakdown.csv")
    inside = pd.read_csv(tmp_path / "fov" / "distance_breakdown.csv")
    car = lambda t, lo: t[(t["class"] == "car") & (t["lo"] == lo)].iloc[0]  # noqa: E731
    assert car(plain, 0.0)["n_gt"] == 4 and car(inside, 0.0)["n_gt"] == 2  # ahead + behind (10 m) vs ahead only
    assert car(inside, 0.0)["ap"] == pytest.approx(1.0) and car(plain, 0.0)["ap"] < 0.9
    assert main([*args, "--out", str(tmp_path / "no"), "--eval-fov", "grid"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs a --checkpoint input" in err[0] and not (tmp_path / "no").exists()


def test_grid_overlay_draws_a_partial_grid_with_its_two_ends():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle

    from polarbevdet.analysis import visualize

    grid = parse_grid_spec(WAYMO_SPEC).grid
    fig, ax = plt.subplots()
    text = visualize._draw_grid(ax, grid)  # the overlay's own drawing (private: no public entry draws one grid)
    assert "azimuth -115.2 to 115.2 deg" in text
    assert not [p for p in ax.patches if isinstance(p, Circle)]  # arcs, not full rings
    spokes, arcs = [c for c in ax.collections if isinstance(c, LineCollection)]
    ends = np.array(spokes.get_segments())[:, 1]  # plot coordinates (-y, x) of each spoke's outer end
    theta = np.arctan2(-ends[:, 0], ends[:, 1])
    assert len(theta) == grid.n_azimuth + 1  # both ends drawn
    assert theta.min() == pytest.approx(grid.theta_min) and theta.max() == pytest.approx(grid.theta_max)
    arc = np.array(arcs.get_segments()[-1])  # the outer arc (the first is r_min = 0)
    assert np.arctan2(-arc[:, 0], arc[:, 1]).max() == pytest.approx(grid.theta_max)
    plt.close(fig)

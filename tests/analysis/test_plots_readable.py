"""The analysis figures read well: AP axes scaled to the data (small APs are visible), an interval without GT
is a marked gap ("no GT") and not a bar of height 0, a real AP of 0 is visible on the baseline, and the grid
density bar labels of many grids are set vertical and small on a wider figure so that none overlaps another."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pandas as pd
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.patches import Rectangle

from polarbevdet.analysis.grid_density import density_table
from polarbevdet.analysis.grid_specs import select_grids
from polarbevdet.analysis.plots import COLOURS, MISSING, ap_top, density_figure, density_layout, distance_figure

INTERVALS = ((0.0, 10.0), (10.0, 20.0), (20.0, 30.0), (30.0, math.inf))
NAMES = ("polar", "cartesian")


def breakdown(ap) -> pd.DataFrame:
    """Long table as `distance_breakdown_table` makes it; `ap(name, cls, k)` -> AP of interval k."""
    rows = [{"name": n, "lo": lo, "hi": hi, "class": c, "ap": ap(n, c, k), "n_gt": 5}
            for n in NAMES for c in ("all", "car", "pedestrian", "bicycle", "trailer")
            for k, (lo, hi) in enumerate(INTERVALS)]
    return pd.DataFrame(rows)


def small_aps(n: str, c: str, k: int) -> float:
    if c == "trailer":
        return math.nan  # no GT anywhere
    if c == "bicycle" and k == 2:
        return math.nan  # no bicycle GT at 20-30 m
    if c == "pedestrian" and k == 1:
        return 0.0  # GT, nothing found
    if c == "all" and k == 3:
        return math.nan  # no GT of any class beyond 30 m
    return 0.004 * (4 - k) + (0.002 if n == "polar" else 0.0) + (0.01 if c == "car" else 0.0)


def axes_titled(fig, title: str):
    return next(a for a in fig.axes if a.get_title() == title)


def bars(ax) -> list[Rectangle]:
    return [p for p in ax.patches if isinstance(p, Rectangle) and p.get_width() < 1]


def rendered(fig):
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return canvas.get_renderer()


@pytest.fixture(scope="module")
def small():
    table = breakdown(small_aps)
    return table, distance_figure(table, overall_map={"polar": 0.011, "cartesian": 0.009})


def test_ap_axes_are_scaled_to_the_data(small):
    table, fig = small
    top = axes_titled(fig, "mAP per ego-distance interval")
    peak = table.loc[table["class"] == "all", "ap"].max()
    assert top.get_ylim() == pytest.approx((0, max(0.05, 1.15 * peak)))  # 0.05: not the fixed 1.08
    car = axes_titled(fig, "car")
    car_peak = table.loc[table["class"] == "car", "ap"].max()
    assert car.get_ylim()[1] == pytest.approx(max(0.05, 1.15 * car_peak))
    assert max(b.get_height() for b in bars(car)) > 0.3 * car.get_ylim()[1]  # the tallest bar is not a sliver
    assert ap_top([0.5, math.nan]) == pytest.approx(0.575) and ap_top([0.99]) == 1.05 and ap_top([]) == 0.05


def test_no_gt_is_a_marked_gap_and_ap_zero_is_visible(small):
    _, fig = small
    bike = axes_titled(fig, "bicycle")
    centres = sorted(round(b.get_x() + b.get_width() / 2, 6) for b in bars(bike))
    assert len(centres) == 2 * (len(INTERVALS) - 1)  # no bar at all in the interval without GT
    assert all(not (1.6 < c < 2.4) for c in centres)
    marks = [t for t in bike.texts if t.get_text() == MISSING]
    assert len(marks) == 1 and marks[0].get_position()[0] == pytest.approx(2.0)  # at that interval
    assert marks[0].get_rotation() == 90
    ped = axes_titled(fig, "pedestrian")
    assert not [t for t in ped.texts if t.get_text() == MISSING]
    zero_lines = [c for c in ped.collections if isinstance(c, LineCollection)]
    segments = [s for c in zero_lines for s in c.get_segments()]
    assert len(segments) == 2  # one baseline line per input at 10-20 m
    assert all(np.allclose(s[:, 1], 0) and 0.6 < s[:, 0].mean() < 1.4 for s in segments)
    colours = {tuple(np.round(c.get_colors()[0][:3], 3)) for c in zero_lines}
    assert len(colours) == 2  # each in its input's colour
    top = axes_titled(fig, "mAP per ego-distance interval")
    assert [t.get_position()[0] for t in top.texts if t.get_text() == MISSING] == [3.0]  # beyond 30 m
    assert top.get_xlim() == (-0.5, len(INTERVALS) - 0.5)  # the gap is inside the axes
    trailer = axes_titled(fig, "trailer")
    assert [t.get_text() for t in trailer.texts] == [MISSING]  # one centred note for a class without GT


def test_map_zero_is_labelled_and_legend_is_outside():
    table = breakdown(lambda n, c, k: 0.0 if (c == "all" and k == 0) else 0.3)
    fig = distance_figure(table)
    top = axes_titled(fig, "mAP per ego-distance interval")
    labels = [t.get_text() for t in top.texts]
    assert labels.count("0.000") == len(NAMES) and MISSING not in labels
    renderer = rendered(fig)
    assert top.get_legend().get_window_extent(renderer).x0 >= top.get_window_extent(renderer).x1


def density_grids(n: int):
    specs = ["cartesian:128x128:51.2", "polar:256x64:0-51.2", "polar:384x96:0-51.2", "cartesian:64x64:51.2"]
    return select_grids(specs=specs[:n])


EDGES_8 = [0, 10, 20, 30, 40, 50, 60, 70, 80]  # 8 intervals


@pytest.mark.parametrize("n_grids", [2, 4])
def test_density_value_labels_do_not_collide(n_grids):
    fig = density_figure(density_table(grids=density_grids(n_grids), edges=EDGES_8))
    ax = axes_titled(fig, "Grid density per distance interval")
    labels = [t for t in ax.texts if t.get_text()]
    assert len(labels) == 8 * n_grids
    lay = density_layout(n_grids, 8)
    assert {t.get_rotation() for t in labels} == {90 if n_grids > 2 else 0}
    assert {t.get_fontsize() for t in labels} == {lay["fontsize"]}
    assert fig.get_figwidth() == pytest.approx(lay["width"])
    renderer = rendered(fig)
    boxes = [t.get_window_extent(renderer) for t in labels]
    hits = [(labels[i].get_text(), labels[j].get_text()) for i, j in itertools.combinations(range(len(boxes)), 2)
            if boxes[i].overlaps(boxes[j])]
    assert not hits
    area = ax.get_window_extent(renderer)
    assert all(b.y1 <= area.y1 + 0.5 for b in boxes)  # room above the tallest bar for its label
    assert len({c for c in COLOURS[:n_grids]}) == n_grids


def test_density_figure_widens_with_more_bars():
    assert density_layout(4, 8)["width"] > density_layout(2, 8)["width"] >= 11
    assert density_layout(4, 16)["width"] > density_layout(4, 8)["width"]
    assert density_layout(6, 16)["labels"] is False  # 96 bars: the axis is read, no labels
    assert density_layout(6, 16)["width"] > density_layout(2, 8)["width"]

"""Figures of the analyses (matplotlib, Agg, no pyplot state): grouped bars per distance interval.

- `density_figure`: cells per m² and covered fraction of each grid per interval (the paper's Fig. "grid
  density at different distances").
- `distance_figure`: mAP per interval, one colour per input, and the per-class AP as small multiples;
  AP axes scaled to the data, "no GT" marking intervals without GT (NaN), a baseline line marking AP 0.
Every figure is a `matplotlib.figure.Figure` written with `save_png`.
"""

from __future__ import annotations

import math
import os
from typing import Sequence

import numpy as np

COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
           "#bcbd22", "#17becf")
MISSING = "no GT"  # marks a bar whose value is NaN (no GT in the interval), unlike a real AP of 0
AP_TOP_MIN, AP_TOP_MAX, AP_HEADROOM = 0.05, 1.05, 1.15  # AP axes: top = max AP x 1.15 within these bounds
LABEL_WIDTH_IN = {0: 0.28, 90: 0.16}  # inches a ".2f" value label needs along x, by rotation (6 pt)
BAR_WIDTH_IN = 0.08  # inches per bar slot at least, without labels
DENSITY_LABEL_MAX_BARS = 80  # more bars than this in the density panel: no value labels (read the axis)


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")


def interval_label(lo: float, hi: float) -> str:
    return f"{lo:g}–{hi:g}" if math.isfinite(hi) else f"≥{lo:g}"


def _grouped_bars(ax, groups: Sequence[str], series: dict[str, Sequence[float]], *, fmt: str | None = None,
                  label_size: float = 6, label_rotation: float = 0, missing: str | None = None) -> None:
    """Bars: one group per interval (x), one bar per series (colour), labelled with `fmt` when given.

    NaN draws no bar: with `missing`, a small grey vertical text at that position says why (one text centred
    on the group where every series is NaN). A value of exactly 0 gets a short line of its colour on the
    baseline, so that it reads as a bar of height 0 and not as a gap.
    """
    n = max(len(series), 1)
    width = 0.8 / n
    x = np.arange(len(groups))  # G
    values = {name: np.asarray(v, dtype=np.float64) for name, v in series.items()}  # name -> G
    all_nan = np.ones(len(groups), dtype=bool)  # G
    for v in values.values():
        all_nan &= np.isnan(v)
    for k, (name, v) in enumerate(values.items()):
        colour = COLOURS[k % len(COLOURS)]
        pos = x - 0.4 + (k + 0.5) * width  # G
        ok = ~np.isnan(v)
        bars = ax.bar(pos[ok], v[ok], width=width * 0.95, label=name, color=colour)
        if fmt is not None:
            ax.bar_label(bars, labels=[format(a, fmt) for a in v[ok]], fontsize=label_size, rotation=label_rotation,
                         padding=1)
        zero = ok & (v == 0)
        if zero.any():
            ax.hlines(np.zeros(int(zero.sum())), pos[zero] - 0.45 * width, pos[zero] + 0.45 * width, colors=colour,
                      linewidth=2.5, clip_on=False, zorder=3)
        if missing is not None:
            for p in pos[~ok & ~all_nan]:
                _missing_mark(ax, p, missing)
    if missing is not None:
        for g in np.flatnonzero(all_nan):
            _missing_mark(ax, float(x[g]), missing)
    ax.set_xticks(x, groups)
    ax.set_xlim(-0.5, len(groups) - 0.5)  # every group, also one without any bar
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)


def _missing_mark(ax, x: float, text: str) -> None:
    """Grey vertical `text` standing on the baseline at data x (y in axes fraction: any y scale)."""
    ax.text(x, 0.02, text, transform=ax.get_xaxis_transform(), rotation=90, ha="center", va="bottom",
            fontsize=7, color="grey")


def ap_top(values) -> float:
    """Top of an AP axis: the largest finite value x 1.15, within [0.05, 1.05] (0.05 when none is finite)."""
    v = np.asarray(list(values), dtype=np.float64)
    v = v[np.isfinite(v)]
    peak = float(v.max()) if v.size else 0.0
    return min(AP_TOP_MAX, max(AP_TOP_MIN, AP_HEADROOM * peak))


def density_layout(n_series: int, n_intervals: int) -> dict:
    """How `density_figure` labels its bars and how wide it is, from the number of grids and intervals.

    Up to 2 grids: horizontal 6 pt labels; more: vertical 6 pt labels (a narrower footprint per bar); beyond
    `DENSITY_LABEL_MAX_BARS` bars none. The figure widens (11-30 in) until every bar slot is as wide as its
    label (or `BAR_WIDTH_IN`): the density panel holds 3/5 of the width less about 1.5 in of margins, its bars
    0.8 of each group.
    """
    bars = max(n_series, 1) * max(n_intervals, 1)
    rotation = 0 if n_series <= 2 else 90
    labels = bars <= DENSITY_LABEL_MAX_BARS
    need = bars * (LABEL_WIDTH_IN[rotation] if labels else BAR_WIDTH_IN) / 0.8  # inches of density panel
    width = min(30.0, max(11.0, need * 5 / 3 + 1.5))
    return {"labels": labels, "rotation": rotation, "fontsize": 6, "width": width}


def density_figure(table):
    """`grid_density.density_table` -> Figure (cells per m² | covered fraction, per interval and grid)."""
    intervals = list(dict.fromkeys(zip(table["lo"], table["hi"])))
    groups = [interval_label(lo, hi) for lo, hi in intervals]
    by_grid = {g: t.set_index(["lo", "hi"]) for g, t in table.groupby("grid", sort=False)}
    dens = {g: [t.loc[iv, "cells_per_m2"] for iv in intervals] for g, t in by_grid.items()}
    cover = {g: [t.loc[iv, "covered_fraction"] for iv in intervals] for g, t in by_grid.items()}
    lay = density_layout(len(by_grid), len(intervals))
    fig = _figure(lay["width"], 4.2)
    ax_d, ax_c = fig.subplots(1, 2, width_ratios=(3, 2))
    _grouped_bars(ax_d, groups, dens, fmt=".2f" if lay["labels"] else None, label_size=lay["fontsize"],
                  label_rotation=lay["rotation"])
    peak = max((float(np.nanmax(v)) for v in dens.values() if np.isfinite(v).any()), default=0.0)
    if peak > 0:
        ax_d.set_ylim(0, peak * (1.18 if lay["rotation"] else 1.1))  # room for the labels above the bars
    ax_d.set_xlabel("distance from the ego (m)")
    ax_d.set_ylabel("BEV cells per m²")
    ax_d.set_title("Grid density per distance interval")
    ax_d.legend(fontsize=8, loc="upper right")
    _grouped_bars(ax_c, groups, cover)
    ax_c.set_ylim(0, 1.05)
    ax_c.set_xlabel("distance from the ego (m)")
    ax_c.set_ylabel("fraction of the annulus inside the grid")
    ax_c.set_title("Coverage")
    ax_c.tick_params(axis="x", labelsize=7)
    return fig


def distance_figure(table, *, overall_map: dict[str, float] | None = None, all_label: str = "all"):
    """`distance_breakdown` table -> Figure: mAP per interval (top), AP per class (small multiples).

    Every AP axis is scaled to its data (`ap_top`); each class panel has its own scale. An interval without
    GT (AP NaN) leaves a gap marked "no GT"; an AP of 0 is a baseline line (and "0.000" in the mAP panel).
    """
    from matplotlib.ticker import MaxNLocator

    names = list(dict.fromkeys(table["name"]))
    intervals = list(dict.fromkeys(zip(table["lo"], table["hi"])))
    groups = [interval_label(lo, hi) for lo, hi in intervals]
    classes = [c for c in dict.fromkeys(table["class"]) if c != all_label]
    lookup = table.set_index(["name", "class", "lo", "hi"])["ap"]

    def series(cls: str) -> dict[str, list[float]]:
        return {n: [float(lookup.get((n, cls, lo, hi), math.nan)) for lo, hi in intervals] for n in names}

    n_cols = 5
    n_rows = math.ceil(len(classes) / n_cols)
    fig = _figure(14, 4.0 + 2.3 * n_rows)
    top, bottom = fig.subfigures(2, 1, height_ratios=(4.0, 2.3 * max(n_rows, 1)))
    ax = top.subplots()
    labelled = {f"{n} (mAP {overall_map[n]:.3f})" if overall_map and n in overall_map else n: v
                for n, v in series(all_label).items()}
    _grouped_bars(ax, groups, labelled, fmt=".3f", missing=MISSING)
    ax.set_xlabel("ego distance (m)")
    ax.set_ylabel("mAP (classes with GT in the interval)")
    ax.set_title("mAP per ego-distance interval")
    ax.set_ylim(0, ap_top(v for vs in labelled.values() for v in vs))
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    if classes:
        axes = np.atleast_1d(bottom.subplots(n_rows, n_cols)).ravel()
        for a, cls in zip(axes, classes):
            values = series(cls)
            flat = [v for vs in values.values() for v in vs]
            no_gt = all(math.isnan(v) for v in flat)
            _grouped_bars(a, groups, values, missing=None if no_gt else MISSING)
            if no_gt:
                a.text(0.5, 0.5, MISSING, transform=a.transAxes, ha="center", va="center", color="grey")
            a.set_title(cls, fontsize=9)
            a.set_ylim(0, ap_top(flat))
            a.yaxis.set_major_locator(MaxNLocator(4))
            a.tick_params(axis="x", labelsize=6, rotation=45)
            a.tick_params(axis="y", labelsize=7)
        for a in axes[len(classes):]:
            a.set_visible(False)
        bottom.supylabel("AP (each class its own scale)", fontsize=8)
    return fig


def save_png(fig, path: str | os.PathLike, *, dpi: int = 120) -> None:
    fig.savefig(path, dpi=dpi, format="png")

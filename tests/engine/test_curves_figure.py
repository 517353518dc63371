"""curves.png reads well: a single logged step is visible (markers, one step of x either side, integer ticks),
13 loss terms are told apart (tab10 colours, line styles), the legend sits outside the loss axes with the bold
black total first, and `eval/*` metrics get a third panel only when some record has one."""

from __future__ import annotations

import math

import numpy as np
import pytest
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_hex
from PIL import Image

from polarbevdet.engine.curves import curves_figure, plot_curves

TERMS = ("heatmap", "bbox", "depth", "aux2d_heatmap", "aux2d_wh", "aux2d_offset", "aux2d_depth", "vel", "rot",
         "dim", "z", "offset", "attr")  # 13, as a full PolarBEVDet run logs


def record(step: int, rng) -> dict:
    r = {"step": step, "lr": 2e-4 * (1 - step / 1000), "loss": 0.0}
    for k, t in enumerate(TERMS):
        v = (k + 1) * 0.05 * math.exp(-step / 300) + rng.uniform(0.01, 0.02)
        r[f"loss_{t}"] = v
        r["loss"] += v
    return r


def records(steps) -> list[dict]:
    rng = np.random.default_rng(0)
    return [record(int(s), rng) for s in steps]


def rendered(fig):
    """Draw `fig` on an Agg canvas (as savefig does) -> its renderer, for window extents."""
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return canvas.get_renderer()


def loss_lines(fig):
    return fig.axes[0].get_lines()


def test_a_single_logged_step_is_visible():
    fig = curves_figure(records([10]))
    lines = loss_lines(fig)
    assert len(lines) == 1 + len(TERMS)
    assert all(line.get_marker() == "o" for line in lines)  # one point per line: drawn as a marker
    assert fig.axes[1].get_lines()[0].get_marker() == "o"  # lr too
    lo, hi = fig.axes[-1].get_xlim()
    assert lo <= 9 and hi >= 11 and hi - lo <= 4  # one step either side, not an empty ±0.5 axis
    rendered(fig)
    ticks = [t for t in fig.axes[-1].get_xticks() if lo <= t <= hi]
    assert ticks and all(float(t).is_integer() for t in ticks)  # not 9.6, 9.8, ...


def test_many_points_have_plain_lines():
    fig = curves_figure(records(range(0, 500, 5)))
    assert all(line.get_marker() in (None, "None", "", " ") for line in loss_lines(fig))
    lo, hi = fig.axes[-1].get_xlim()
    assert lo < 0 and 495 < hi < 520


def test_terms_are_distinguishable_and_total_leads_the_legend_outside():
    fig = curves_figure(records(range(0, 200, 10)))
    total, *terms = loss_lines(fig)
    assert to_hex(total.get_color()) == "#000000" and total.get_linewidth() >= 2
    tab10 = {to_hex(c) for c in colormaps["tab10"].colors}
    styles = [(to_hex(t.get_color()), t.get_linestyle()) for t in terms]
    assert len(set(styles)) == len(TERMS)  # no two terms drawn alike
    assert {c for c, _ in styles} <= tab10  # strong colours, not tab20's pastel halves
    ax = fig.axes[0]
    legend = ax.get_legend()
    texts = [t.get_text() for t in legend.get_texts()]
    assert texts[0] == "total" and texts[1:] == sorted(TERMS)
    renderer = rendered(fig)
    leg_box, ax_box = legend.get_window_extent(renderer), ax.get_window_extent(renderer)
    assert leg_box.x0 >= ax_box.x1  # right of the axes: it covers no curve
    assert leg_box.x1 <= fig.bbox.x1 + 1  # and is inside the picture


def test_eval_metrics_get_a_third_panel():
    recs = records(range(0, 300, 10))
    for r in recs:
        if r["step"] % 100 == 0 and r["step"]:
            r["eval/NDS"] = 0.1 + r["step"] / 1000
            r["eval/mAP"] = 0.05 + r["step"] / 2000
    assert len(curves_figure(records(range(0, 300, 10))).axes) == 2  # no eval/*: no panel
    fig = curves_figure(recs)
    assert len(fig.axes) == 3
    ax = fig.axes[2]
    nds, m_ap = ax.get_lines()
    assert list(nds.get_xdata()) == [100, 200] and list(m_ap.get_xdata()) == [100, 200]  # logged steps only
    assert list(nds.get_ydata()) == pytest.approx([0.2, 0.3])
    assert nds.get_marker() == "o" and m_ap.get_marker() == "o"
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[0].startswith("NDS") and "0.300" in labels[0] and labels[1].startswith("mAP")
    assert ax.get_ylim()[0] == 0
    assert ax.get_shared_x_axes().joined(ax, fig.axes[0])


def test_plot_curves_writes_a_png(tmp_path):
    path = plot_curves(records([3]), tmp_path / "curves.png")
    assert path == tmp_path / "curves.png"
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size == (1100, 700)
    assert [p.name for p in tmp_path.iterdir()] == ["curves.png"]  # atomic: no temporary left behind

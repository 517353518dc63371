"""`curves.png` of a run: every loss term (log scale), the learning rate and, when logged, the evaluation
metrics against the optimiser step.

- Loss panel: the total first (bold black), then each `loss_*` term in a tab10 colour, the line style
  changing every 10 terms so that no two terms look alike; the legend sits outside the axes, on the right.
- lr panel below; a third panel of the `eval/*` metrics (NDS and mAP first) only when some record has one,
  each metric drawn at the steps that logged it, with markers.
- Few records (<= `MARKER_MAX_POINTS`): markers on every line, so a single logged step is visible; the step
  axis has integer ticks and reaches one step beyond the data on either side at least.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Sequence

from polarbevdet.utils.atomic import atomic_path

MARKER_MAX_POINTS = 20  # records up to which every line gets markers
LINE_STYLES = ("-", "--", "-.", ":")
EVAL_PREFIX = "eval/"
EVAL_FIRST = ("eval/NDS", "eval/mAP")  # drawn first, in this order; other eval/* keys follow sorted
# what the evaluation panel draws (the per-class APs and TP errors are in metrics.jsonl and TensorBoard)
EVAL_PANEL = ("eval/NDS", "eval/mAP")  # (TP errors > 1 would crush their scale)


def _value(record: dict[str, Any], key: str) -> float:
    v = record.get(key)
    return float("nan") if v is None else float(v)


def eval_keys(records: Sequence[dict[str, Any]]) -> list[str]:
    """The `eval/*` keys of any record: NDS and mAP first, the rest sorted."""
    keys = {k for r in records for k in r if k.startswith(EVAL_PREFIX)}
    return [k for k in EVAL_FIRST if k in keys] + sorted(keys - set(EVAL_FIRST))


def _step_limits(steps: Sequence[int]) -> tuple[float, float]:
    """x range: the logged steps plus max(1 step, 3 % of the span) either side."""
    lo, hi = min(steps), max(steps)
    pad = max(1.0, 0.03 * (hi - lo))
    return lo - pad, hi + pad


def curves_figure(records: Sequence[dict[str, Any]]):
    """Log records (dicts with "step", "loss", "lr", "loss_*", optionally "eval/*") -> matplotlib Figure."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    evals = [r for r in records if any(k.startswith(EVAL_PREFIX) for k in r)]  # evaluation records
    records = [r for r in records if "loss" in r or not any(k.startswith(EVAL_PREFIX) for k in r)]  # training log
    steps = [int(r["step"]) for r in records]  # R
    terms = sorted({k for r in records for k in r if k.startswith("loss_")})
    metrics = [k for k in eval_keys(evals) if k in EVAL_PANEL]
    marker = {"marker": "o", "markersize": 3.5} if len(records) <= MARKER_MAX_POINTS else {}
    ratios = [3, 1] + ([1.4] if metrics else [])
    fig = Figure(figsize=(11, 7 + (2 if metrics else 0)), layout="constrained")
    axes = fig.subplots(len(ratios), 1, sharex=True, gridspec_kw={"height_ratios": ratios})
    ax_loss, ax_lr = axes[0], axes[1]

    ax_loss.plot(steps, [_value(r, "loss") for r in records], color="black", lw=2.2, label="total", zorder=3,
                 **marker)
    colours = colormaps["tab10"].colors
    for i, name in enumerate(terms):
        ax_loss.plot(steps, [_value(r, name) for r in records], lw=1.2, color=colours[i % len(colours)],
                     linestyle=LINE_STYLES[(i // len(colours)) % len(LINE_STYLES)], label=name[len("loss_"):],
                     **marker)
    ax_loss.set_yscale("log")
    ax_loss.set_ylabel("loss (weighted)")
    ax_loss.grid(True, which="both", alpha=0.3)
    ax_loss.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
                   ncol=1 if len(terms) < 24 else 2)

    ax_lr.plot(steps, [_value(r, "lr") for r in records], color="tab:blue", **marker)
    ax_lr.set_ylabel("lr")
    ax_lr.grid(True, alpha=0.3)

    if metrics:
        ax_ev = axes[2]
        for i, key in enumerate(metrics):
            pts = [(int(r["step"]), _value(r, key)) for r in evals if key in r]
            xs, ys = [p[0] for p in pts], [p[1] for p in pts]
            last = next((y for y in reversed(ys) if math.isfinite(y)), float("nan"))
            ax_ev.plot(xs, ys, color=colours[i % len(colours)], lw=1.5, marker="o", markersize=4,
                       label=f"{key[len(EVAL_PREFIX):]} (last {last:.3f})")
        ax_ev.set_ylabel("evaluation")
        ax_ev.set_ylim(bottom=0)
        ax_ev.grid(True, alpha=0.3)
        ax_ev.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)

    bottom = axes[-1]
    bottom.set_xlabel("optimiser step")
    bottom.xaxis.set_major_locator(MaxNLocator(integer=True))
    all_steps = steps + [int(r["step"]) for r in evals]
    if all_steps:
        bottom.set_xlim(*_step_limits(all_steps))
    return fig


def plot_curves(records: Sequence[dict[str, Any]], path: str | os.PathLike) -> Path:
    """`curves_figure(records)` written to `path` as PNG (atomically: a complete file or none)."""
    fig = curves_figure(records)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    return path

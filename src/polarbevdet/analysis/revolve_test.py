"""`polarbev revolve-test`: the paper's revolving test of polar vs. Cartesian checkpoints (after AeDet).

For every checkpoint the split is evaluated twice through `inference.evaluate_checkpoint` (the code path of
`polarbev eval --checkpoint`): the original view, and the revolved view (`inference.revolve`: the rig turned
clockwise by K camera slots, every image fed at the slot its camera now occupies, predictions turned back by
K·60° about the rig centre before export, scored against the unmodified GT). Each run's files go to
`out/<NAME>/original/` and `out/<NAME>/revolved/` (results_nusc.json, metrics_summary.json, per_class.csv).

The table (`revolve_test.csv`, long format) has, per checkpoint, the rows view = original, revolved and
drop (= revolved − original, per column: negative NDS/mAP and positive errors are losses), with columns
name, representation (the model config's `grid.kind`: polar or cartesian), view, NDS, mAP, mATE, mASE, mAOE,
mAVE, mAAE, revolve_step, revolve_mode, preset, step. The paper's numbers (Tab. "revolve test", R50 on nuScenes
val, K = 1): drops of −0.004 NDS / −0.003 mAP (polar) and −0.024 NDS / −0.014 mAP (Cartesian).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from polarbevdet.analysis.sources import CheckpointInput, SplitRun, load_checkpoint_input, run_checkpoint
from polarbevdet.errors import UserError

METRICS = ("NDS", "mAP", "mATE", "mASE", "mAOE", "mAVE", "mAAE")
COLUMNS = ("name", "representation", "view", *METRICS, "revolve_step", "revolve_mode", "preset", "step")
VIEWS = ("original", "revolved")
DROP = "drop"
CSV_NAME = "revolve_test.csv"
# The paper's drops (revolved − original) at K = 1, as fractions (its table is in percentage points).
PAPER_DROPS = {"polar": {"NDS": -0.004, "mAP": -0.003}, "cartesian": {"NDS": -0.024, "mAP": -0.014}}
_TP = {"mATE": "trans_err", "mASE": "scale_err", "mAOE": "orient_err", "mAVE": "vel_err", "mAAE": "attr_err"}


@dataclass
class RevolveTest:
    table: Any  # pandas DataFrame with COLUMNS: per checkpoint original, revolved, drop
    runs: dict[tuple[str, str], Path] = field(default_factory=dict)  # (name, view) -> its sub-folder
    n_samples: int = 0
    warnings: list[str] = field(default_factory=list)


def summary_metrics(summary: dict[str, Any]) -> dict[str, float]:
    """metrics_summary.json (devkit keys) -> NDS, mAP and the five mean TP errors."""
    out = {"NDS": float(summary["nd_score"]), "mAP": float(summary["mean_ap"])}
    out.update({k: float(summary["tp_errors"][v]) for k, v in _TP.items()})
    return out


def check_names(inputs: Sequence[CheckpointInput]) -> None:
    """Names become sub-folders beside revolve_test.csv: they must not be its name."""
    for c in inputs:
        if c.name == CSV_NAME:
            raise UserError(f"--checkpoint {c.name}=...: the name {CSV_NAME!r} is taken by the table; choose another")


def revolve_test(*, inputs: Sequence[CheckpointInput], run: SplitRun, out_dir: str | os.PathLike,
                 revolve_step: int = 1, revolve_mode: str = "rig", detection_cfg=None) -> RevolveTest:
    """Evaluate every checkpoint in the original and the revolved view; rows, drops and the run folders."""
    import pandas as pd

    from polarbevdet.eval.report import write_report

    if revolve_step < 1:
        raise UserError(f"--revolve-step {revolve_step}: expected a number of camera slots >= 1")
    check_names(inputs)
    for c in inputs:
        if c.checkpoint is None:
            load_checkpoint_input(c)
    rows, runs, warnings, n = [], {}, [], 0
    for c in inputs:
        got = {}
        for view in VIEWS:
            sub = Path(out_dir) / c.name / view
            sub.mkdir(parents=True, exist_ok=True)
            ev = run_checkpoint(c, run=run, out_dir=sub, evaluate=True, detection_cfg=detection_cfg,
                                revolve_step=revolve_step if view == "revolved" else 0, revolve_mode=revolve_mode)
            write_report(ev.result, sub)
            warnings += [f"{c.name} ({view}): {w}" for w in ev.result.warnings]
            n = len(ev.result.split.sample_tokens) if ev.result.split is not None else n
            got[view] = summary_metrics(ev.result.summary)
            runs[(c.name, view)] = sub
            meta = {"preset": ev.preset, "step": ev.step}
        got[DROP] = {m: got["revolved"][m] - got["original"][m] for m in METRICS}
        for view in (*VIEWS, DROP):
            rows.append({"name": c.name, "representation": c.representation, "view": view, **got[view],
                         "revolve_step": revolve_step, "revolve_mode": revolve_mode, **meta})
    return RevolveTest(table=pd.DataFrame(rows, columns=list(COLUMNS)), runs=runs, n_samples=n, warnings=warnings)


def paper_caption() -> str:
    p, c = PAPER_DROPS["polar"], PAPER_DROPS["cartesian"]
    return (f"paper (R50, nuScenes val, K = 1): polar {p['NDS']:+.3f} NDS / {p['mAP']:+.3f} mAP, "
            f"Cartesian {c['NDS']:+.3f} NDS / {c['mAP']:+.3f} mAP")


def print_revolve_test(table, *, num_cameras: int = 6, console=None) -> None:
    """One row per checkpoint and view, the drop rows in bold; the paper's drops in the caption. `num_cameras`: the
    rig's (one slot = 360° / N; nuScenes: 60°)."""
    from rich.console import Console
    from rich.table import Table

    k, mode = (int(table["revolve_step"].iloc[0]), str(table["revolve_mode"].iloc[0])) if len(table) else (1, "rig")
    t = Table(title=f"Revolving test: original vs. revolved by {k} slot(s) ({360 * k / num_cameras:g}°, mode {mode})",
              caption=f"drop = revolved − original; {paper_caption()}", title_justify="left",
              caption_justify="left")
    for col in ("input", "representation", "view", *METRICS):
        t.add_column(col, justify="right" if col in METRICS else "left")
    names = list(dict.fromkeys(table["name"]))
    for name in names:
        part = table[table["name"] == name]
        for i, (_, r) in enumerate(part.iterrows()):
            drop = r["view"] == DROP
            rep = "Cartesian" if r["representation"] == "cartesian" else str(r["representation"])
            cells = [f"{r[m]:+.4f}" if drop else f"{r[m]:.4f}" for m in METRICS]
            t.add_row(name if i == 0 else "", rep if i == 0 else "", str(r["view"]), *cells,
                      style="bold" if drop else None, end_section=i == len(part) - 1)
    (console or Console()).print(t)

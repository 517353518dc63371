"""Write and print an evaluation: metrics_summary.json (devkit schema), per_class.csv, distance_breakdown.csv.

- `metrics_summary.json`: the devkit's file, same keys and order, `json.dump(indent=2)` formatting and NaN
  written as the bare literal `NaN` (what Python's json, and therefore the devkit, writes).
- `per_class.csv`: class, ap, ap@each threshold, the five TP errors, n_gt, n_pred (after the filters);
  NaN as `nan`.
- `distance_breakdown.csv`: lo, hi, class, ap, n_gt (see `evaluate.distance_breakdown`).
Every file is written atomically.
"""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path
from typing import Any

from polarbevdet.eval.config import TP_METRIC_LABELS, TP_METRICS
from polarbevdet.utils.atomic import write_json_atomic, write_text_atomic

SUMMARY_FILE = "metrics_summary.json"
PER_CLASS_FILE = "per_class.csv"
DISTANCE_FILE = "distance_breakdown.csv"


def _num(v: float) -> str:
    return "nan" if isinstance(v, float) and math.isnan(v) else repr(float(v))


def per_class_csv(result) -> str:
    s = result.summary
    ths = list(next(iter(s["label_aps"].values())).keys()) if s["label_aps"] else []
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["class", "ap", *[f"ap_{t}" for t in ths], *TP_METRICS, "n_gt", "n_pred"])
    for name, ap in s["mean_dist_aps"].items():
        w.writerow([name, _num(ap), *[_num(s["label_aps"][name][t]) for t in ths],
                    *[_num(s["label_tp_errors"][name][m]) for m in TP_METRICS],
                    result.n_gt.get(name, 0), result.n_pred.get(name, 0)])
    return buf.getvalue()


def distance_csv(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["lo", "hi", "class", "ap", "n_gt"])
    for r in rows:
        w.writerow([_num(r["lo"]), _num(r["hi"]), r["class"], _num(r["ap"]), r["n_gt"]])
    return buf.getvalue()


def write_report(result, out_dir: str | os.PathLike) -> list[Path]:
    """Write the report files into `out_dir` (created if needed). Returns the paths written."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        from polarbevdet.errors import UserError

        raise UserError(f"--out {out}: exists and is not a folder")
    paths = [out / SUMMARY_FILE, out / PER_CLASS_FILE]
    write_json_atomic(paths[0], result.summary, indent=2)
    write_text_atomic(paths[1], per_class_csv(result))
    if result.distance_rows is not None:
        paths.append(out / DISTANCE_FILE)
        write_text_atomic(paths[2], distance_csv(result.distance_rows))
    return paths


def _fmt(v: float) -> str:
    return "nan" if math.isnan(v) else f"{v:.3f}"


def print_report(result, *, console=None) -> None:
    """The devkit's printout as rich tables: summary block and per-class AP / ATE / ASE / AOE / AVE / AAE."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    s = result.summary
    fov = getattr(result, "fov", None)  # --eval-fov: only boxes inside it were scored
    title = "nuScenes detection (devkit 1.2.0 metric" + (", inside a field of view)" if fov else ")")
    head = Table(title=title, show_header=False, title_justify="left")
    head.add_column("metric")
    head.add_column("value", justify="right")
    head.add_row("mAP", f"{s['mean_ap']:.4f}")
    for m in TP_METRICS:
        head.add_row(TP_METRIC_LABELS[m], f"{s['tp_errors'][m]:.4f}")
    head.add_row("NDS", f"{s['nd_score']:.4f}", style="bold")
    head.add_row("Eval time", f"{s['eval_time']:.1f}s")
    source = (s.get("meta") or {}).get("checkpoint")
    if isinstance(source, dict):  # eval --checkpoint: which file, step and weights were scored
        head.add_row("Checkpoint", f"{source.get('path')} (step {source.get('step')}, {source.get('weights')} weights)")
    if fov:
        from polarbevdet.eval.fov import fov_text

        head.add_row("Field of view", fov_text(fov), style="bold")
    console.print(head)
    table = Table(title="Per-class results", title_justify="left")
    for col in ("Object Class", "AP", "ATE", "ASE", "AOE", "AVE", "AAE", "GT", "Pred"):
        table.add_column(col, justify="left" if col == "Object Class" else "right")
    for name, ap in s["mean_dist_aps"].items():
        tp = s["label_tp_errors"][name]
        table.add_row(name, _fmt(ap), *[_fmt(tp[m]) for m in TP_METRICS],
                      str(result.n_gt.get(name, 0)), str(result.n_pred.get(name, 0)))
    console.print(table)
    if result.distance_rows:
        dt = Table(title="AP by ego distance (m)", title_justify="left")
        dt.add_column("class")
        bins = []
        for r in result.distance_rows:
            if (r["lo"], r["hi"]) not in bins:
                bins.append((r["lo"], r["hi"]))
        for lo, hi in bins:
            dt.add_column(f"{lo:g}-{hi:g}", justify="right")
        names = list(dict.fromkeys(r["class"] for r in result.distance_rows))
        lookup = {(r["class"], r["lo"], r["hi"]): r for r in result.distance_rows}
        for name in names:
            dt.add_row(name, *[_fmt(lookup[(name, lo, hi)]["ap"]) for lo, hi in bins],
                       style="bold" if name == "mAP" else None)
        console.print(dt)

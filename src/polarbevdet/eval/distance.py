"""Distance breakdown (`--distance-bins`): AP per interval of ego distance (definition in docs/metric.md).

For each bin [lo, hi) the standard evaluation runs on GT and predictions restricted to boxes whose ego
distance (the BEV distance of the range filter) lies in the bin, after the standard filters.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from polarbevdet.data.classes import CLASS_INDEX
from polarbevdet.errors import UserError
from polarbevdet.eval.accumulate import accumulate_all
from polarbevdet.eval.boxes import BoxArrays
from polarbevdet.eval.config import DetectionConfig
from polarbevdet.eval.metrics import calc_ap


def parse_distance_bins(text: str | Sequence[float]) -> list[float]:
    """'0,10,20,30,40,50' -> edges; strictly increasing, >= 0 ('inf' allowed as the last edge)."""
    if isinstance(text, str):
        items = text.split(",")
        if any(not x.strip() for x in items):  # "0,,10", "0,10,": an empty edge is a typo, not nothing
            raise UserError(f"--distance-bins {text!r}: an empty edge between commas; expected comma-separated metres "
                            "such as 0,10,20,30,40,50")
        try:
            edges = [float(x) for x in items]
        except ValueError:
            raise UserError(f"--distance-bins {text!r}: expected comma-separated metres such as 0,10,20,30,40,50") from None
    else:
        edges = [float(x) for x in text]
    ok = len(edges) >= 2 and all(e >= 0 and not np.isnan(e) for e in edges) and all(np.isfinite(edges[:-1]))
    if not ok or any(b <= a for a, b in zip(edges, edges[1:])):
        raise UserError(f"--distance-bins {text!r}: expected at least 2 strictly increasing edges >= 0 "
                        "(e.g. 0,10,20,30,40,50)")
    return edges


def distance_breakdown(gt: BoxArrays, pred: BoxArrays, *, gt_dist: np.ndarray, pred_dist: np.ndarray,
                       cfg: DetectionConfig, edges: Sequence[float]) -> list[dict[str, Any]]:
    """Per [lo, hi) bin of ego distance: the standard evaluation on GT and predictions restricted to the bin.

    Rows (lo, hi, class, ap, n_gt): ap = mean over thresholds of the class AP (NaN when the bin holds no GT
    of the class); one row `class = "mAP"` per bin = mean of the classes' ap over those with GT in the bin.
    """
    rows: list[dict[str, Any]] = []
    for lo, hi in zip(edges, edges[1:]):
        gm = (gt_dist >= lo) & (gt_dist < hi)
        pm = (pred_dist >= lo) & (pred_dist < hi)
        g, p = gt.subset(gm), pred.subset(pm)
        cv = accumulate_all(g, p, cfg=cfg, tp_errors=False)
        aps = []
        for name in cfg.class_names:
            n = int((g.label == CLASS_INDEX[name]).sum())
            ap = float(np.mean([calc_ap(cv[(name, th)], cfg.min_recall, cfg.min_precision) for th in cfg.dist_ths]))
            ap = ap if n else float("nan")
            if n:
                aps.append(ap)
            rows.append({"lo": lo, "hi": hi, "class": name, "ap": ap, "n_gt": n})
        rows.append({"lo": lo, "hi": hi, "class": "mAP", "ap": float(np.mean(aps)) if aps else float("nan"),
                     "n_gt": int(len(g))})
    return rows

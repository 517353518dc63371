"""The nuScenes detection evaluation pipeline: tables + results file -> the devkit's metrics (spec, all §).

    split -> results (validated) -> GT -> ego distances -> filters -> per (class, threshold) matching
          -> AP / TP errors / NDS (+ optional distance breakdown)

`evaluate_results` is what `polarbev eval --results` runs; `evaluate_boxes` is the in-memory core (used by
the distance breakdown and by callers that already hold arrays). Nothing here imports torch.
"""

from __future__ import annotations

import contextlib
import gc
import os
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Iterator, Sequence

import numpy as np

from polarbevdet.data.classes import CLASS_INDEX
from polarbevdet.data.tables import NuScenesTables
from polarbevdet.eval.accumulate import (
    ClassBoxes,
    MetricCurves,
    candidate_edges,
    curves,
    greedy_match,
    pair_errors,
    rank_order,
)
from polarbevdet.eval.boxes import BoxArrays
from polarbevdet.eval.config import DetectionConfig
from polarbevdet.eval.filters import ego_distance, keep_mask
from polarbevdet.eval.gt import lidar_ego_translations, load_ground_truth
from polarbevdet.eval.metrics import calc_ap, metrics_summary, summarize
from polarbevdet.eval.results import load_results
from polarbevdet.eval.split import EvalSplit, select_split


@dataclass
class EvalResult:
    summary: dict[str, Any]  # exactly the devkit's metrics_summary.json
    curves: dict[tuple[str, float], MetricCurves]
    n_gt: dict[str, int]  # GT boxes per class after the filters
    n_pred: dict[str, int]  # predictions per class after the filters
    split: EvalSplit | None = None
    distance_rows: list[dict[str, Any]] | None = None  # distance_breakdown.csv
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


def accumulate_all(gt: BoxArrays, pred: BoxArrays, cfg: DetectionConfig,
                   tp_errors: bool = True) -> dict[tuple[str, float], MetricCurves]:
    """MetricCurves of every (class, threshold) from filtered GT and predictions (same sample indexing).

    GT rows must be sample-major (non-decreasing `sample`); prediction rows are in tie order.
    """
    out: dict[tuple[str, float], MetricCurves] = {}
    ths = [float(t) for t in cfg.dist_ths]
    max_th = max(ths)
    for name in cfg.class_names:
        c = CLASS_INDEX[name]
        grows = np.flatnonzero(gt.label == c)
        prows = np.flatnonzero(pred.label == c)
        prows = prows[rank_order(pred.score[prows])]
        npos = int(grows.shape[0])
        scores = pred.score[prows]
        cb = ClassBoxes(pred_sample=pred.sample[prows], pred_xy=pred.translation[prows, :2], pred_score=scores,
                        gt_sample=gt.sample[grows], gt_xy=gt.translation[grows, :2], pred_rows=prows, gt_rows=grows)
        if npos and prows.shape[0]:
            er, eg, ed = candidate_edges(cb, max_th)
        else:
            er = eg = np.zeros(0, dtype=np.int64)
            ed = np.zeros(0)
        period = np.pi if name == "barrier" else 2 * np.pi
        for th_raw, th in zip(cfg.dist_ths, ths):
            if npos == 0:
                out[(name, th_raw)] = MetricCurves.no_predictions()
                continue
            sel = ed < th
            match = greedy_match(er[sel], eg[sel], prows.shape[0], npos)
            is_tp = match >= 0
            errs = mscores = None
            if tp_errors and th_raw == cfg.dist_th_tp and is_tp.any():
                ranks = np.flatnonzero(is_tp)
                errs = pair_errors(pred, gt, prows[ranks], grows[match[ranks]], period)
                mscores = scores[ranks]
            out[(name, th_raw)] = curves(is_tp, scores, npos, errs, mscores)
    return out


def evaluate_boxes(gt: BoxArrays, pred: BoxArrays, cfg: DetectionConfig) -> tuple[dict[str, Any], dict]:
    """Summary (without eval_time/cfg/meta) and curves of already filtered boxes."""
    cv = accumulate_all(gt, pred, cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # nanmean of an all-NaN metric (custom configs)
        return summarize(cfg, cv), cv


def parse_distance_bins(text: str | Sequence[float]) -> list[float]:
    """'0,10,20,30,40,50' -> edges; strictly increasing, >= 0 ('inf' allowed as the last edge)."""
    from polarbevdet.errors import UserError

    if isinstance(text, str):
        try:
            edges = [float(x) for x in text.split(",") if x.strip()]
        except ValueError:
            raise UserError(f"--distance-bins {text!r}: expected comma-separated metres such as 0,10,20,30,40,50") from None
    else:
        edges = [float(x) for x in text]
    ok = len(edges) >= 2 and all(e >= 0 and not np.isnan(e) for e in edges) and all(np.isfinite(edges[:-1]))
    if not ok or any(b <= a for a, b in zip(edges, edges[1:])):
        raise UserError(f"--distance-bins {text!r}: expected at least 2 strictly increasing edges >= 0 "
                        "(e.g. 0,10,20,30,40,50)")
    return edges


def distance_breakdown(gt: BoxArrays, gt_dist: np.ndarray, pred: BoxArrays, pred_dist: np.ndarray,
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
        cv = accumulate_all(g, p, cfg, tp_errors=False)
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


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector: parsing a val submission creates ~50 M small objects (no cycles),
    and the collector's repeated passes over them would otherwise cost more than the parse itself."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def evaluate_results(
    results_path: str | os.PathLike,
    dataroot: str | os.PathLike,
    version: str,
    split: str,
    split_file: str | os.PathLike | None = None,
    cfg: DetectionConfig | None = None,
    distance_bins: Sequence[float] | None = None,
) -> EvalResult:
    """Evaluate a nuScenes results file exactly as nuscenes-devkit 1.2.0 `DetectionEval` does."""
    with gc_paused():
        return _evaluate_results(results_path, dataroot, version, split, split_file, cfg, distance_bins)


def _evaluate_results(results_path, dataroot, version, split, split_file, cfg, distance_bins) -> EvalResult:
    cfg = cfg or DetectionConfig.default()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    tables = NuScenesTables(dataroot, version)
    es = select_split(tables, split, split_file)
    preds = load_results(results_path, es.sample_tokens, tables.index("sample"), es.predefined,
                         cfg.max_boxes_per_sample, split_name=split)
    t1 = time.perf_counter()
    timings["load_results"] = t1 - t0
    gt, racks = load_ground_truth(tables, es.sample_tokens)
    ego = lidar_ego_translations(tables, es.sample_tokens)
    # Predictions index their own (tie-order) sample list; move them onto the split's indexing.
    canon = {t: i for i, t in enumerate(es.sample_tokens)}
    remap = np.array([canon[t] for t in preds.sample_tokens], dtype=np.int64)
    pred = preds.boxes
    pred.sample = remap[pred.sample] if len(pred) else pred.sample
    t2 = time.perf_counter()
    timings["load_gt"] = t2 - t1

    gt_dist, pred_dist = ego_distance(gt, ego), ego_distance(pred, ego)
    gk = keep_mask(gt, ego, racks, cfg, gt_dist)
    pk = keep_mask(pred, ego, racks, cfg, pred_dist)
    gt_f, pred_f = gt.subset(gk), pred.subset(pk)
    t3 = time.perf_counter()
    summary, cv = evaluate_boxes(gt_f, pred_f, cfg)
    eval_time = time.perf_counter() - t3
    timings["filter"] = t3 - t2
    timings["evaluate"] = eval_time

    rows = None
    if distance_bins is not None:
        t4 = time.perf_counter()
        rows = distance_breakdown(gt_f, gt_dist[gk], pred_f, pred_dist[pk], cfg, distance_bins)
        timings["distance_breakdown"] = time.perf_counter() - t4
    n_gt = {n: int((gt_f.label == CLASS_INDEX[n]).sum()) for n in cfg.class_names}
    n_pred = {n: int((pred_f.label == CLASS_INDEX[n]).sum()) for n in cfg.class_names}
    return EvalResult(
        summary=metrics_summary(cfg, summary, eval_time, preds.meta), curves=cv, n_gt=n_gt, n_pred=n_pred,
        split=es, distance_rows=rows, warnings=preds.warnings, timings=timings,
    )

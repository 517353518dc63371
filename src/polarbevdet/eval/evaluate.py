"""The nuScenes detection evaluation pipeline: tables + results file -> the devkit's metrics (spec, all §).

    split -> results (validated) -> GT -> ego distances -> filters (+ optional field of view, `eval.fov`)
          -> per (class, threshold) matching -> AP / TP errors / NDS (+ optional distance breakdown)

`evaluate_results` is what `polarbev eval --results` runs; `evaluate_boxes` is the in-memory core for
callers that already hold filtered `BoxArrays`. Nothing here imports torch.
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from polarbevdet.data.classes import CLASS_INDEX
from polarbevdet.data.nuscenes.tables import NuScenesTables, gc_paused
from polarbevdet.eval.accumulate import MetricCurves, accumulate_all
from polarbevdet.eval.boxes import BoxArrays
from polarbevdet.eval.config import DetectionConfig
from polarbevdet.eval.distance import distance_breakdown
from polarbevdet.eval.filters import ego_distance, keep_mask
from polarbevdet.eval.fov import FieldOfView, fov_mask
from polarbevdet.eval.gt import lidar_ego_poses, lidar_ego_translations, load_ground_truth
from polarbevdet.eval.metrics import metrics_summary, summarize
from polarbevdet.eval.background import ResultsLoader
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
    fov: dict[str, Any] | None = None  # --eval-fov: summary["meta"]["eval_fov"] (what, and the boxes it dropped)


def evaluate_boxes(gt: BoxArrays, pred: BoxArrays, *, cfg: DetectionConfig) -> tuple[dict[str, Any], dict]:
    """Summary (without eval_time/cfg/meta) and curves of already filtered boxes."""
    cv = accumulate_all(gt, pred, cfg=cfg, progress=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # nanmean of an all-NaN metric (custom configs)
        return summarize(cfg, cv), cv


def evaluate_results(
    results_path: str | os.PathLike,
    *,
    dataroot: str | os.PathLike,
    version: str,
    split: str,
    split_file: str | os.PathLike | None = None,
    cfg: DetectionConfig | None = None,
    distance_bins: Sequence[float] | None = None,
    fork: bool | None = None,
    foreign_hint: str | None = None,
    fov: FieldOfView | None = None,
) -> EvalResult:
    """Evaluate a nuScenes results file exactly as nuscenes-devkit 1.2.0 `DetectionEval` does.

    `split`: a predefined split name, a name of `<version>/splits.json`, or (with `split_file`) a name of that
    file. `fork`: parse the results file in a child process while the GT loads (default: where `os.fork`
    exists, unless POLARBEV_EVAL_FORK=0); the numbers do not depend on it. `foreign_hint`: see `load_results`.
    `fov`: score only GT and predictions inside this field of view (`eval.fov`, `--eval-fov`), stated in the
    summary's meta (`eval_fov`); None (the default) is the devkit's metric unchanged.
    """
    with gc_paused():
        return _evaluate_results(results_path, dataroot=dataroot, version=version, split=split,
                                 split_file=split_file, cfg=cfg, distance_bins=distance_bins, fork=fork,
                                 foreign_hint=foreign_hint, fov=fov)


def _evaluate_results(results_path: str | os.PathLike, *, dataroot: str | os.PathLike, version: str, split: str,
                      split_file: str | os.PathLike | None, cfg: DetectionConfig | None,
                      distance_bins: Sequence[float] | None, fork: bool | None,
                      foreign_hint: str | None = None, fov: FieldOfView | None = None) -> EvalResult:
    cfg = cfg or DetectionConfig.default()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    tables = NuScenesTables(dataroot, version)
    es = select_split(tables, split, split_file=split_file)
    # the results file is parsed (in a child process where possible) while the GT is read from the tables
    loader = ResultsLoader(results_path, split_tokens=es.sample_tokens, known_tokens=tables.index("sample"),
                           predefined=es.predefined, max_boxes_per_sample=cfg.max_boxes_per_sample,
                           split_name=split, fork=fork, foreign_hint=foreign_hint)
    try:
        gt, racks = load_ground_truth(tables, es.sample_tokens)
        if fov is None:
            ego, ego_rotation = lidar_ego_translations(tables, es.sample_tokens), None
        else:
            ego, ego_rotation = lidar_ego_poses(tables, es.sample_tokens)
    except BaseException:
        loader.cancel()
        raise
    t1 = time.perf_counter()
    timings["load_gt"] = t1 - t0
    preds = loader.result()
    # Predictions index their own (tie-order) sample list; move them onto the split's indexing.
    canon = {t: i for i, t in enumerate(es.sample_tokens)}
    remap = np.array([canon[t] for t in preds.sample_tokens], dtype=np.int64)
    pred = preds.boxes
    pred.sample = remap[pred.sample] if len(pred) else pred.sample
    t2 = time.perf_counter()
    timings["load_results_wait"] = t2 - t1

    gt_dist, pred_dist = ego_distance(gt, ego), ego_distance(pred, ego)
    gk = keep_mask(gt, ego_xyz=ego, racks=racks, cfg=cfg, dist=gt_dist)
    pk = keep_mask(pred, ego_xyz=ego, racks=racks, cfg=cfg, dist=pred_dist)
    fov_meta = None
    if fov is not None:  # both sides: a box outside is neither a miss nor a false positive
        pose = dict(ego_translation=ego, ego_rotation=ego_rotation, sample_tokens=list(es.sample_tokens))
        g_in, p_in = fov_mask(gt, fov, **pose), fov_mask(pred, fov, **pose)
        fov_meta = {**fov.describe(), "gt_outside": int((gk & ~g_in).sum()), "pred_outside": int((pk & ~p_in).sum()),
                    "gt_inside": int((gk & g_in).sum()), "pred_inside": int((pk & p_in).sum())}
        gk, pk = gk & g_in, pk & p_in
    gt_f, pred_f = gt.subset(gk), pred.subset(pk)
    t3 = time.perf_counter()
    summary, cv = evaluate_boxes(gt_f, pred_f, cfg=cfg)
    eval_time = time.perf_counter() - t3
    timings["filter"] = t3 - t2
    timings["evaluate"] = eval_time

    rows = None
    if distance_bins is not None:
        t4 = time.perf_counter()
        rows = distance_breakdown(gt_f, pred_f, gt_dist=gt_dist[gk], pred_dist=pred_dist[pk], cfg=cfg,
                                  edges=distance_bins)
        timings["distance_breakdown"] = time.perf_counter() - t4
    n_gt = {n: int((gt_f.label == CLASS_INDEX[n]).sum()) for n in cfg.class_names}
    n_pred = {n: int((pred_f.label == CLASS_INDEX[n]).sum()) for n in cfg.class_names}
    meta = preds.meta if fov_meta is None else {**(preds.meta or {}), "eval_fov": fov_meta}
    return EvalResult(
        summary=metrics_summary(cfg, summary, eval_time=eval_time, meta=meta), curves=cv, n_gt=n_gt, n_pred=n_pred,
        split=es, distance_rows=rows, warnings=preds.warnings, timings=timings, fov=fov_meta,
    )

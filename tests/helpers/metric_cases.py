"""Prediction sets for the metric tests: built from a dataroot's GT, written as nuScenes results files.

Cases (all deterministic given the seed):
- `copied`: every GT box of the 10 classes as a prediction (GT velocity, NaN where the GT has none; GT
  attribute), random scores; zero-point GT copies become false positives, as in the devkit.
- `noisy`: GT with centre noise (spread over the 4 thresholds), size noise, yaw noise with pi flips, velocity
  noise, wrong attributes (also of other classes), 20 % misses, near-duplicates and many low-score false
  positives of random classes all around the ego; some non-unit quaternions, some boxes with `num_pts`
  (0 -> removed) or `ego_translation`; NaN velocities for a few.
- `tied`: `noisy` with every score drawn from {0.25, 0.5, 0.75}: exact ties everywhere.
- `sparse`: `noisy` without trailer/bus/pedestrian predictions and with every third sample empty.
- `dense`: `noisy` topped up with false positives to exactly `max_boxes` (500) boxes per sample.
`reorder(results)` reverses the key order and every box list (ties then resolve differently).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from polarbevdet.data.nuscenes.annotations import load_annotations
from polarbevdet.data.classes import ATTRIBUTES, DETECTION_CLASSES
from polarbevdet.data.nuscenes.tables import NuScenesTables
from polarbevdet.eval.boxes import quaternion_yaw
from polarbevdet.eval.gt import lidar_ego_translations

CASES = ("copied", "noisy", "tied", "sparse", "dense")


def _quat(yaw: float, scale: float = 1.0) -> list[float]:
    return [scale * math.cos(yaw / 2), 0.0, 0.0, scale * math.sin(yaw / 2)]


def split_samples(dataroot: str | Path, version: str) -> list[str]:
    return [s["token"] for s in NuScenesTables(dataroot, version).table("sample")]


def gt_boxes(dataroot: str | Path, version: str, tokens: list[str]) -> tuple[dict[str, list[dict]], np.ndarray]:
    tables = NuScenesTables(dataroot, version)
    ann = load_annotations(tables, tokens)
    ego = lidar_ego_translations(tables, tokens)
    out = {}
    for tok in tokens:
        a = ann[tok]
        yaws = quaternion_yaw(a.rotation) if len(a) else np.zeros(0)
        out[tok] = [{
            "sample_token": tok, "translation": a.translation[i].tolist(), "size": a.size_wlh[i].tolist(),
            "rotation": a.rotation[i].tolist(), "yaw": float(yaws[i]), "velocity": a.velocity[i].tolist(),
            "detection_name": a.detection_names[i], "attribute_name": a.attribute_names[i],
        } for i in range(len(a))]
    return out, ego


def _box(tok, t, s, r, v, name, attr, score) -> dict[str, Any]:
    return {"sample_token": tok, "translation": [float(x) for x in t], "size": [float(x) for x in s],
            "rotation": [float(x) for x in r], "velocity": [float(x) for x in v], "detection_name": name,
            "attribute_name": attr, "detection_score": float(score)}


def _fp(rng, tok, ego, score_hi=0.35):
    r = rng.uniform(0, 58)
    a = rng.uniform(-math.pi, math.pi)
    name = DETECTION_CLASSES[rng.integers(10)]
    t = [ego[0] + r * math.cos(a), ego[1] + r * math.sin(a), ego[2] + rng.normal(1, 0.5)]
    s = np.exp(rng.normal(0, 0.4, 3)) * [1.9, 4.5, 1.6]
    attr = "" if rng.random() < 0.3 else ATTRIBUTES[rng.integers(8)]
    return _box(tok, t, s, _quat(rng.uniform(-math.pi, math.pi)), rng.normal(0, 2, 2), name, attr,
                rng.uniform(0, score_hi))


def make_results(case: str, gt: dict[str, list[dict]], ego: np.ndarray, seed: int = 0,
                 max_boxes: int = 500, fp_per_sample: int = 25, score: float | None = None) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    tokens = list(gt)
    results: dict[str, list[dict]] = {}
    for s, tok in enumerate(tokens):
        boxes = []
        for g in gt[tok]:
            if case == "copied":
                boxes.append(_box(tok, g["translation"], g["size"], g["rotation"], g["velocity"],
                                  g["detection_name"], g["attribute_name"],
                                  rng.uniform(0.05, 1) if score is None else score))
                continue
            if rng.random() < 0.2:
                continue  # miss
            sigma = rng.choice([0.1, 0.4, 0.9, 1.8])
            t = np.array(g["translation"]) + rng.normal(0, sigma, 3)
            size = np.array(g["size"]) * np.exp(rng.normal(0, 0.15, 3))
            yaw = g["yaw"] + rng.normal(0, 0.25) + (math.pi if rng.random() < 0.1 else 0.0)
            v = np.array(g["velocity"])
            v = np.where(np.isnan(v), rng.normal(0, 1, 2), v + rng.normal(0, 0.6, 2))
            if rng.random() < 0.05:
                v = np.array([math.nan, math.nan])
            attr = g["attribute_name"]
            if rng.random() < 0.2:
                attr = ATTRIBUTES[rng.integers(8)]
            b = _box(tok, t, size, _quat(yaw, 1.3 if rng.random() < 0.1 else 1.0), v, g["detection_name"], attr,
                     rng.uniform(0.25, 1))
            if rng.random() < 0.05:
                b["num_pts"] = int(rng.integers(0, 3))
            if rng.random() < 0.05:
                b["ego_translation"] = [1.0, 2.0, 3.0]
            boxes.append(b)
            if rng.random() < 0.3:  # a near-duplicate with a lower score
                d = dict(b, translation=(t + rng.normal(0, 0.5, 3)).tolist(), detection_score=b["detection_score"] * 0.6)
                d.pop("num_pts", None)
                boxes.append(d)
        if case != "copied":
            boxes += [_fp(rng, tok, ego[s]) for _ in range(fp_per_sample)]
        if case == "dense":
            boxes = boxes[:max_boxes] + [_fp(rng, tok, ego[s], 0.3) for _ in range(max_boxes - len(boxes[:max_boxes]))]
        if case == "tied":
            for b in boxes:
                b["detection_score"] = float(rng.choice([0.25, 0.5, 0.75]))
        if case == "sparse":
            boxes = [b for b in boxes if b["detection_name"] not in ("trailer", "bus", "pedestrian")]
            if s % 3 == 0:
                boxes = []
        order = rng.permutation(len(boxes)) if case != "copied" else np.arange(len(boxes))
        results[tok] = [boxes[i] for i in order][:max_boxes]
    return {"meta": {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
                     "use_external": False, "case": case, "seed": seed}, "results": results}


def reorder(sub: dict[str, Any]) -> dict[str, Any]:
    res = sub["results"]
    return {"meta": sub["meta"], "results": {k: list(reversed(res[k])) for k in reversed(list(res))}}


def write_results(path: str | Path, sub: dict[str, Any]) -> Path:
    path = Path(path)
    path.write_text(json.dumps(sub), encoding="utf-8")  # NaN velocities as bare NaN, like Python writers
    return path


def compare_summaries(ours: dict, theirs: dict, tol: float = 1e-9) -> list[str]:
    """Differences between two metrics_summary.json trees (key order included), ignoring eval_time."""
    diffs: list[str] = []

    def walk(a, b, path):
        if isinstance(a, dict) or isinstance(b, dict):
            if not (isinstance(a, dict) and isinstance(b, dict)) or list(a) != list(b):
                diffs.append(f"{path}: keys {list(a) if isinstance(a, dict) else a!r} != "
                             f"{list(b) if isinstance(b, dict) else b!r}")
                return
            for k in a:
                if path == "" and k == "eval_time":
                    continue
                walk(a[k], b[k], f"{path}/{k}")
        elif isinstance(a, list) or isinstance(b, list):
            if not (isinstance(a, list) and isinstance(b, list)) or len(a) != len(b):
                diffs.append(f"{path}: {a!r} != {b!r}")
                return
            for i, (x, y) in enumerate(zip(a, b)):
                walk(x, y, f"{path}[{i}]")
        elif isinstance(a, float) or isinstance(b, float):
            if type(a) is not type(b):
                diffs.append(f"{path}: type {type(a).__name__} != {type(b).__name__}")
            elif not (math.isnan(a) and math.isnan(b)) and not abs(a - b) <= tol:
                diffs.append(f"{path}: {a!r} != {b!r} (diff {abs(a - b):.3g})")
        elif a != b or type(a) is not type(b):
            diffs.append(f"{path}: {a!r} != {b!r}")

    walk(ours, theirs, "")
    if "eval_time" not in ours or not isinstance(ours["eval_time"], float):
        diffs.append("eval_time missing or not a float")
    return diffs


def max_abs_diff(ours: dict, theirs: dict) -> float:
    """Largest |difference| of the numbers of two summaries (eval_time excluded)."""
    worst = 0.0

    def walk(a, b, top):
        nonlocal worst
        if isinstance(a, dict):
            for k in a:
                if not (top and k == "eval_time") and isinstance(b, dict) and k in b:
                    walk(a[k], b[k], False)
        elif isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
            if math.isnan(a) != math.isnan(b):
                worst = math.inf
            elif not math.isnan(a):
                worst = max(worst, abs(a - b))

    walk(ours, theirs, True)
    return worst

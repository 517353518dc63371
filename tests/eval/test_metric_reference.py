"""The vectorised metric against the plain loop implementation of tests/metric_reference.py.

Kernels (matching, candidate pairs, rack test, yaw, angles) on random adversarial inputs, and the whole
pipeline (GT loading, filters, matching, AP/TP/NDS) on the real mini_val GT with several prediction sets.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import metric_reference as ref
from metric_cases import gt_boxes, make_results, reorder, write_results
from polarbevdet.data.nuscenes.annotations import load_annotations
from polarbevdet.data.nuscenes.tables import NuScenesTables
from polarbevdet.eval.accumulate import ClassBoxes, candidate_edges, greedy_match, rank_order
from polarbevdet.eval.boxes import angle_diff, quaternion_yaw
from polarbevdet.eval.evaluate import evaluate_results
from polarbevdet.eval.filters import in_any_rack
from polarbevdet.eval.gt import Racks, lidar_ego_translations
from polarbevdet.eval.split import select_split

V = "v1.0-mini"


# -- kernels --------------------------------------------------------------------------------------------------
def sequential_greedy(pref: list[list[int]]) -> list[int]:
    """pref[rank] = the prediction's candidate GTs, best first. Plain devkit greedy."""
    taken, out = set(), []
    for cands in pref:
        g = next((c for c in cands if c not in taken), -1)
        if g >= 0:
            taken.add(g)
        out.append(g)
    return out


@pytest.mark.parametrize("seed", range(40))
def test_greedy_match_equals_sequential(seed):
    rng = np.random.default_rng(seed)
    n_pred, n_gt = int(rng.integers(1, 300)), int(rng.integers(1, 40))
    density = rng.choice([0.02, 0.2, 0.8])  # from sparse to every prediction wanting most GT
    pref, rank, gt = [], [], []
    for p in range(n_pred):
        cands = [int(g) for g in rng.permutation(n_gt) if rng.random() < density]
        pref.append(cands)
        rank += [p] * len(cands)
        gt += cands
    got = greedy_match(np.array(rank, dtype=np.int64), np.array(gt, dtype=np.int64), n_pred, n_gt)
    assert got.tolist() == sequential_greedy(pref)


def test_rank_order_is_devkit_sort():
    rng = np.random.default_rng(0)
    scores = rng.choice([0.1, 0.5, 0.5, 0.9, 0.0, -0.0], size=500)
    expected = [i for (v, i) in sorted((v, i) for (i, v) in enumerate(scores.tolist()))][::-1]
    assert rank_order(scores).tolist() == expected


def test_candidate_edges_equal_brute_force():
    rng = np.random.default_rng(1)
    P, G, S = 400, 60, 7
    ps, gs = np.sort(rng.integers(0, S, P)), np.sort(rng.integers(0, S, G))
    pxy, gxy = rng.uniform(0, 12, (P, 2)), rng.uniform(0, 12, (G, 2))
    gxy[5] = gxy[4]  # equal distances: the lower GT index first
    cb = ClassBoxes(ps, pxy, np.zeros(P), gs, gxy, np.arange(P), np.arange(G))
    import polarbevdet.eval.accumulate as acc

    old = acc.PAIR_CHUNK
    acc.PAIR_CHUNK = 97  # force many chunks
    try:
        r, g, d = candidate_edges(cb, 4.0)
    finally:
        acc.PAIR_CHUNK = old
    brute = sorted((p, math.hypot(*(pxy[p] - gxy[q])), q) for p in range(P) for q in range(G)
                   if ps[p] == gs[q] and math.hypot(*(pxy[p] - gxy[q])) < 4.0)
    assert list(zip(r.tolist(), g.tolist())) == [(p, q) for p, _, q in brute]
    assert np.allclose(d, [x for _, x, _ in brute], rtol=0, atol=1e-12)


def test_rack_test_equals_reference():
    rng = np.random.default_rng(2)
    R = 12
    racks = Racks(sample=rng.integers(0, 3, R), translation=rng.uniform(-5, 5, (R, 3)),
                  size=rng.uniform(0.5, 4, (R, 3)), rotation=rng.normal(size=(R, 4)))
    pts, smp = rng.uniform(-7, 7, (3000, 3)), rng.integers(0, 3, 3000)
    got = in_any_rack(pts, smp, racks)
    expected = [any(ref.in_rack(p.tolist(), {"translation": racks.translation[k].tolist(),
                                              "size": racks.size[k].tolist(), "rotation": racks.rotation[k].tolist()})
                    for k in range(R) if racks.sample[k] == s) for p, s in zip(pts, smp)]
    assert got.tolist() == expected
    assert 30 < got.sum() < 2900  # both outcomes well represented


def test_yaw_and_angle_diff_equal_reference():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(2000, 4)) * rng.choice([1.0, 1e-3, 50.0], size=(2000, 1))
    yaws = quaternion_yaw(q)
    assert np.allclose(yaws, [ref.yaw(x.tolist()) for x in q], rtol=0, atol=1e-12)
    a, b = rng.uniform(-4, 4, 2000), rng.uniform(-4, 4, 2000)
    for period in (math.pi, 2 * math.pi):
        got = angle_diff(a, b, period)
        assert got.tolist() == [ref.angle_diff(x, y, period) for x, y in zip(a.tolist(), b.tolist())]


# -- GT loading -----------------------------------------------------------------------------------------------
def _raw_tables(root):
    t = NuScenesTables(root, V)
    names = ("sample", "sample_annotation", "instance", "category", "attribute", "sensor", "calibrated_sensor",
             "ego_pose", "sample_data")
    return t, {n: t.table(n) for n in names}


def test_annotations_equal_reference_loader(realgt_minival):
    tables, raw = _raw_tables(realgt_minival)
    tokens = [s["token"] for s in raw["sample"]]
    ours = load_annotations(tables, tokens)
    gt, racks = ref.load_gt(raw, tokens)
    n_racks = 0
    for tok in tokens:
        a, r = ours[tok], gt[tok]
        assert a.tokens == [b["token"] for b in r]
        assert a.detection_names == [b["detection_name"] for b in r]
        assert a.attribute_names == [b["attribute_name"] for b in r]
        assert a.translation.tolist() == [b["translation"] for b in r]
        assert a.size_wlh.tolist() == [b["size"] for b in r]
        assert (a.num_lidar_pts + a.num_radar_pts).tolist() == [b["num_pts"] for b in r]
        np.testing.assert_array_equal(a.velocity, np.array([b["velocity"] for b in r]).reshape(-1, 2))
        assert a.rack_translation.tolist() == [x["translation"] for x in racks[tok]]
        n_racks += len(racks[tok])
    assert n_racks > 0
    total = sum(len(a) for a in ours.values())
    nan_vel = sum(int(np.isnan(a.velocity[:, 0]).sum()) for a in ours.values())
    assert total == 4441 + 69 and 0 < nan_vel < total  # README: 4441 mini_val boxes of the 10 classes
    ego = lidar_ego_translations(tables, tokens)
    assert ego.tolist() == [ref.ego_positions(raw, tokens)[t] for t in tokens]


# -- the whole pipeline -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def minival(realgt_minival):
    tables, raw = _raw_tables(realgt_minival)
    tokens = list(select_split(tables, "mini_val").sample_tokens)
    gt, racks = ref.load_gt(raw, tokens)
    ego = ref.ego_positions(raw, tokens)
    boxes, ego_arr = gt_boxes(realgt_minival, V, tokens)
    return {"root": realgt_minival, "tokens": tokens, "gt": gt, "racks": racks, "ego": ego, "boxes": boxes,
            "ego_arr": ego_arr}


def _compare(ours: dict, theirs: dict, tol=1e-12):
    for key in ("label_aps", "label_tp_errors"):
        for name, d in theirs[key].items():
            for k, v in d.items():
                o = ours[key][name][k]
                assert (math.isnan(o) and math.isnan(v)) or abs(o - v) <= tol, (key, name, k, o, v)
    for key in ("mean_ap", "nd_score"):
        assert abs(ours[key] - theirs[key]) <= tol, key
    for m, v in theirs["tp_errors"].items():
        assert abs(ours["tp_errors"][m] - v) <= tol, m


@pytest.mark.parametrize("case,seed,split,reordered", [
    ("noisy", 21, "mini_val", False), ("tied", 22, "mini_val", False), ("tied", 22, "mini_val", True),
    ("tied", 22, "real_minival", True), ("sparse", 23, "real_minival", False), ("copied", 24, "mini_val", False),
])
def test_pipeline_equals_reference(minival, tmp_path, case, seed, split, reordered):
    sub = make_results(case, minival["boxes"], minival["ego_arr"], seed=seed, fp_per_sample=15)
    if reordered:
        sub = reorder(sub)
    path = write_results(tmp_path / "r.json", sub)
    ours = evaluate_results(path, dataroot=minival["root"], version=V, split=split).summary
    loaded = json.loads(path.read_text())["results"]
    # the tie order of each path: predefined -> the file's key order, custom -> the sample table's order
    keys = list(loaded) if split == "mini_val" else minival["tokens"]
    preds = {t: loaded[t] for t in keys}
    theirs = ref.evaluate(minival["gt"], preds, minival["ego"], minival["racks"])
    _compare(ours, theirs)
    assert theirs["mean_ap"] > 0.05

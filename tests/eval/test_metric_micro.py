"""Hand-made cases with answers known on paper (spec §4-§9), on tiny dataroots written by metric_tables."""

from __future__ import annotations

import json
import math

import pytest

from metric_tables import Ann, Frame, Scene, write_dataroot, yaw_quat
from polarbevdet.eval.evaluate import evaluate_results

V = "v1.0-test-micro"


def pred(tok, xyz, name="car", score=0.5, size=(2.0, 4.0, 1.5), rot=(1.0, 0.0, 0.0, 0.0), vel=(0.0, 0.0),
         attr="", **extra):
    return {"sample_token": tok, "translation": list(xyz), "size": list(size), "rotation": list(rot),
            "velocity": list(vel), "detection_name": name, "attribute_name": attr, "detection_score": score, **extra}


def run(tmp_path, frames, preds_fn, scenes=None):
    """Write the frames as one scene, predictions from preds_fn(sample_tokens), evaluate (custom split)."""
    scenes = scenes or [Scene("scene-a", frames)]
    info = write_dataroot(tmp_path / "root", V, scenes, splits={"all": [s.name for s in scenes]})
    toks = info["samples"]
    res = {"meta": {"use_camera": True}, "results": preds_fn(toks)}
    path = tmp_path / "results.json"
    path.write_text(json.dumps(res))
    return evaluate_results(path, dataroot=tmp_path / "root", version=V, split="all")


def only_car(summary):
    return summary["label_aps"]["car"], summary["label_tp_errors"]["car"]


def test_one_gt_one_prediction_exact(tmp_path):
    # a car moving at 2 m/s in x over 3 frames (0.5 s apart): GT velocity (2, 0) in the middle frame
    frames = [Frame(boxes=[Ann("vehicle.car", (10.0 + k, 5.0, 1.0), attribute="vehicle.moving", instance="c")])
              for k in range(3)]

    def preds(toks):
        return {t: ([pred(t, (11.0, 5.0, 1.0), vel=(2.0, 0.0), attr="vehicle.moving")] if i == 1 else [])
                for i, t in enumerate(toks)}

    # only the middle sample has a prediction; the other two GT are misses: recall 1/3
    s = run(tmp_path, frames, preds).summary
    aps, tps = only_car(s)
    # precision 1 up to recall 1/3 (points 0..33), then 0: AP = (33 - 10) * 0.9 / 90 / 0.9 = 23/90
    assert aps["0.5"] == pytest.approx(23 / 90, abs=1e-12)
    assert tps == {"trans_err": 0.0, "scale_err": 0.0, "orient_err": 0.0, "vel_err": 0.0, "attr_err": 0.0}


def test_one_gt_one_prediction_summary(tmp_path):
    frames = [Frame(boxes=[Ann("vehicle.car", (10.0 + k, 5.0, 1.0), attribute="vehicle.moving", instance="c")])
              for k in range(3)]

    def preds(toks):
        return {t: [pred(t, (10.0 + i, 5.0, 1.0), vel=(2.0, 0.0), attr="vehicle.moving", score=0.9)]
                for i, t in enumerate(toks)}

    s = run(tmp_path, frames, preds).summary
    assert s["mean_dist_aps"]["car"] == pytest.approx(1.0, abs=1e-12)
    assert s["mean_ap"] == pytest.approx(0.1, abs=1e-15)
    # car errors 0, every other class 1; cone has no orient/vel/attr, barrier no vel/attr
    assert s["tp_errors"]["trans_err"] == pytest.approx(0.9)
    assert s["tp_errors"]["orient_err"] == pytest.approx(8 / 9)
    assert s["tp_errors"]["vel_err"] == pytest.approx(7 / 8)
    assert s["tp_errors"]["attr_err"] == pytest.approx(7 / 8)
    nds = (5 * 0.1 + 0.1 + 0.1 + 1 / 9 + 1 / 8 + 1 / 8) / 10
    assert s["nd_score"] == pytest.approx(nds, abs=1e-12)
    assert math.isnan(s["label_tp_errors"]["traffic_cone"]["orient_err"])
    assert math.isnan(s["label_tp_errors"]["barrier"]["vel_err"])
    assert s["label_tp_errors"]["barrier"]["orient_err"] == 1.0


@pytest.mark.parametrize("offset,expected", [
    (0.5 - 1e-9, {"0.5": 1.0, "1.0": 1.0, "2.0": 1.0, "4.0": 1.0}),
    (0.5, {"0.5": 0.0, "1.0": 1.0, "2.0": 1.0, "4.0": 1.0}),
    (1.0 - 1e-9, {"0.5": 0.0, "1.0": 1.0, "2.0": 1.0, "4.0": 1.0}),
    (1.0, {"0.5": 0.0, "1.0": 0.0, "2.0": 1.0, "4.0": 1.0}),
    (2.0 - 1e-9, {"0.5": 0.0, "1.0": 0.0, "2.0": 1.0, "4.0": 1.0}),
    (2.0, {"0.5": 0.0, "1.0": 0.0, "2.0": 0.0, "4.0": 1.0}),
    (4.0 - 1e-9, {"0.5": 0.0, "1.0": 0.0, "2.0": 0.0, "4.0": 1.0}),
    (4.0, {"0.5": 0.0, "1.0": 0.0, "2.0": 0.0, "4.0": 0.0}),
])
def test_threshold_boundaries(tmp_path, offset, expected):
    """Match iff distance < threshold (strict); TP errors come from the 2 m matches only."""
    frames = [Frame(boxes=[Ann("vehicle.car", (20.0, 0.0, 1.0))])]
    s = run(tmp_path, frames, lambda toks: {toks[0]: [pred(toks[0], (20.0 + offset, 0.0, 1.0))]}).summary
    aps, tps = only_car(s)
    assert aps == pytest.approx(expected, abs=1e-12)
    if expected["2.0"] == 1.0:
        assert tps["trans_err"] == pytest.approx(offset, abs=1e-12)
    else:  # no match at 2 m: every TP error of the class is 1, although AP@4m may be 1
        assert tps["trans_err"] == 1.0 and tps["scale_err"] == 1.0


@pytest.mark.parametrize("xy,kept", [((30.0, 40.0), False), ((30.0, 39.999), True), ((-50.0, 0.0), False)])
def test_box_exactly_at_class_range(tmp_path, xy, kept):
    """Range filter d < 50 m (strict) for cars, on GT and predictions alike; ego at (100, 200)."""
    ego = (100.0, 200.0, 0.5)
    frames = [Frame(ego=ego, boxes=[Ann("vehicle.car", (ego[0] + xy[0], ego[1] + xy[1], 1.0))])]
    r = run(tmp_path, frames, lambda toks: {toks[0]: [pred(toks[0], (ego[0] + xy[0], ego[1] + xy[1], 1.0))]})
    assert r.n_gt["car"] == int(kept) and r.n_pred["car"] == int(kept)
    assert r.summary["mean_dist_aps"]["car"] == pytest.approx(1.0 if kept else 0.0, abs=1e-12)


def test_class_ranges_differ(tmp_path):
    """A pedestrian at 45 m is out of range (40 m), a car at 45 m is in."""
    frames = [Frame(boxes=[Ann("human.pedestrian.child", (45.0, 0.0, 1.0), size=(0.6, 0.6, 1.7)),
                           Ann("vehicle.car", (0.0, 45.0, 1.0))])]
    r = run(tmp_path, frames, lambda toks: {toks[0]: []})
    assert r.n_gt["pedestrian"] == 0 and r.n_gt["car"] == 1


def test_bicycle_inside_a_rack(tmp_path):
    """Cycles whose centre is inside a rack (closed cuboid, any rotation) are removed; other classes stay."""
    rack_rot = yaw_quat(math.pi / 4)
    boxes = [
        Ann("static_object.bicycle_rack", (10.0, 0.0, 1.0), size=(2.0, 6.0, 2.0), rotation=rack_rot),
        Ann("vehicle.bicycle", (11.5, 1.5, 1.0), size=(0.6, 1.8, 1.2)),  # inside the rotated rack
        Ann("vehicle.bicycle", (12.5, 0.0, 1.0), size=(0.6, 1.8, 1.2)),  # inside the axis-aligned hull only
        Ann("vehicle.motorcycle", (9.0, -1.0, 1.0), size=(0.8, 2.0, 1.4)),  # inside
        Ann("vehicle.car", (10.0, 0.0, 1.0)),  # inside, but racks only filter cycles
        # an axis-aligned rack and a bicycle exactly on its face (closed: removed)
        Ann("static_object.bicycle_rack", (30.0, 0.0, 1.0), size=(2.0, 4.0, 2.0)),
        Ann("vehicle.bicycle", (32.0, 0.0, 1.0), size=(0.6, 1.8, 1.2)),
        Ann("vehicle.bicycle", (32.001, 0.0, 1.0), size=(0.6, 1.8, 1.2)),  # just outside: kept
    ]
    frames = [Frame(boxes=boxes)]

    def preds(toks):
        t = toks[0]
        return {t: [pred(t, (11.5, 1.5, 1.0), "bicycle", size=(0.6, 1.8, 1.2)),  # in the rack: dropped
                    pred(t, (12.5, 0.0, 1.0), "bicycle", 0.4, size=(0.6, 1.8, 1.2)),
                    pred(t, (32.001, 0.0, 1.0), "bicycle", 0.3, size=(0.6, 1.8, 1.2))]}

    r = run(tmp_path, frames, preds)
    assert r.n_gt["bicycle"] == 2 and r.n_gt["motorcycle"] == 0 and r.n_gt["car"] == 1
    assert r.n_pred["bicycle"] == 2
    assert r.summary["mean_dist_aps"]["bicycle"] == pytest.approx(1.0, abs=1e-12)


def test_zero_point_gt_and_num_pts_predictions(tmp_path):
    """GT with 0 lidar+radar points are dropped; a prediction that says num_pts = 0 is dropped too."""
    frames = [Frame(boxes=[Ann("vehicle.car", (10.0, 0.0, 1.0), num_lidar_pts=0, num_radar_pts=0),
                           Ann("vehicle.car", (20.0, 0.0, 1.0), num_lidar_pts=0, num_radar_pts=2)])]

    def preds(toks):
        t = toks[0]
        return {t: [pred(t, (10.0, 0.0, 1.0), score=0.9), pred(t, (20.0, 0.0, 1.0), score=0.8),
                    pred(t, (25.0, 0.0, 1.0), score=0.95, num_pts=0)]}

    r = run(tmp_path, frames, preds)
    assert r.n_gt["car"] == 1 and r.n_pred["car"] == 2
    # ranks: 0.9 (FP, its GT was dropped), 0.8 (TP): (rec, prec) = (0, 0), (1, 1/2); no envelope, so
    # P(r) = r / 2 between them; AP = sum_{r=0.21..1.00} (r/2 - 0.1) / 90 / 0.9 = 16.2 / 81 = 0.2
    assert r.summary["label_aps"]["car"]["0.5"] == pytest.approx(0.2, abs=1e-12)


def test_greedy_order_and_ties(tmp_path):
    """Higher score matches first; among equal scores the later box in the file goes first."""
    frames = [Frame(boxes=[Ann("vehicle.car", (10.0, 0.0, 1.0))])]

    def preds_scores(first, second):
        return lambda toks: {toks[0]: [pred(toks[0], (10.0, 0.3, 1.0), score=first),
                                       pred(toks[0], (10.0, 0.1, 1.0), score=second)]}

    hi_first = run(tmp_path / "a", frames, preds_scores(0.9, 0.5)).summary
    assert hi_first["label_tp_errors"]["car"]["trans_err"] == pytest.approx(0.3)
    tied = run(tmp_path / "b", frames, preds_scores(0.5, 0.5)).summary
    assert tied["label_tp_errors"]["car"]["trans_err"] == pytest.approx(0.1)  # the later box wins the tie


def test_nearest_gt_wins_lowest_index_on_equal_distance(tmp_path):
    frames = [Frame(boxes=[Ann("vehicle.car", (10.0, 1.0, 1.0), size=(2.0, 4.0, 1.5)),
                           Ann("vehicle.car", (10.0, -1.0, 1.0), size=(1.0, 4.0, 1.5))])]

    def preds(toks):
        return {toks[0]: [pred(toks[0], (10.0, 0.0, 1.0), size=(2.0, 4.0, 1.5))]}

    s = run(tmp_path, frames, preds).summary
    assert s["label_tp_errors"]["car"]["scale_err"] == 0.0  # matched the first GT (same size)


def test_orientation_period_barrier_and_flips(tmp_path):
    """A pi flip is no error for a barrier (period pi) and an error of pi for a car."""
    frames = [Frame(boxes=[Ann("movable_object.barrier", (10.0, 0.0, 1.0), size=(2.0, 0.5, 1.0),
                               rotation=yaw_quat(0.3)),
                           Ann("vehicle.car", (0.0, 10.0, 1.0), rotation=yaw_quat(0.3))])]

    def preds(toks):
        t = toks[0]
        return {t: [pred(t, (10.0, 0.0, 1.0), "barrier", size=(2.0, 0.5, 1.0), rot=yaw_quat(0.3 + math.pi)),
                    pred(t, (0.0, 10.0, 1.0), "car", rot=yaw_quat(0.3 + math.pi))]}

    s = run(tmp_path, frames, preds).summary
    assert s["label_tp_errors"]["barrier"]["orient_err"] == pytest.approx(0.0, abs=1e-12)
    assert s["label_tp_errors"]["car"]["orient_err"] == pytest.approx(math.pi, abs=1e-12)


def test_nan_velocities_and_empty_attributes(tmp_path):
    """NaN velocity (pred or GT) is ignored in vel_err; all ignored -> 1. GT attribute '' -> attr_err ignored."""
    frames = [Frame(boxes=[Ann("vehicle.car", (10.0, 0.0, 1.0)), Ann("vehicle.car", (20.0, 0.0, 1.0))])]

    def preds(toks):
        t = toks[0]
        return {t: [pred(t, (10.0, 0.0, 1.0), vel=(float("nan"), float("nan")), attr="vehicle.parked"),
                    pred(t, (20.0, 0.0, 1.0), vel=(1.0, 0.0), score=0.4)]}

    s = run(tmp_path, frames, preds).summary
    # GT velocities are NaN (single-frame instances): every vel_err is NaN -> 1; GT attributes '' -> 1
    assert s["label_tp_errors"]["car"]["vel_err"] == 1.0
    assert s["label_tp_errors"]["car"]["attr_err"] == 1.0
    assert s["label_tp_errors"]["car"]["trans_err"] == 0.0


def test_empty_submission_gives_a_zero_report(tmp_path):
    frames = [Frame(boxes=[Ann("vehicle.car", (10.0, 0.0, 1.0))])]
    s = run(tmp_path, frames, lambda toks: {toks[0]: []}).summary
    assert s["mean_ap"] == 0.0 and s["nd_score"] == 0.0
    assert all(v == 1.0 for v in s["tp_errors"].values())
    assert list(s) == ["label_aps", "mean_dist_aps", "mean_ap", "label_tp_errors", "tp_errors", "tp_scores",
                       "nd_score", "eval_time", "cfg", "meta"]


def test_gt_velocity_rule(tmp_path):
    """Centred difference over 1 s; a 2 s gap (> 1.5 s one-sided) gives NaN; >3 s centred gives NaN."""
    from polarbevdet.data.nuscenes.annotations import load_annotations
    from polarbevdet.data.nuscenes.tables import NuScenesTables

    frames = [Frame(boxes=[Ann("vehicle.car", (0.0, 0.0, 0.0), instance="a")]),
              Frame(boxes=[Ann("vehicle.car", (1.0, 2.0, 0.0), instance="a")]),
              Frame(boxes=[Ann("vehicle.car", (2.0, 4.0, 0.0), instance="a")]),
              Frame(boxes=[Ann("vehicle.car", (5.0, 4.0, 0.0), instance="a")], dt_us=2_000_000)]
    info = write_dataroot(tmp_path, V, [Scene("s", frames)])
    ann = load_annotations(NuScenesTables(tmp_path, V), info["samples"])
    v = [ann[t].velocity[0] for t in info["samples"]]
    assert v[0] == pytest.approx([2.0, 4.0])  # one-sided over 0.5 s
    assert v[1] == pytest.approx([2.0, 4.0])  # centred over 1 s
    assert v[2] == pytest.approx([(5 - 1) / 2.5, (4 - 2) / 2.5])  # centred over 2.5 s (<= 3 s)
    assert all(math.isnan(x) for x in v[3])  # one-sided over 2 s > 1.5 s

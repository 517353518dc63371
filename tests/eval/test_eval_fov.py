"""`--eval-fov`: the metric restricted to a polar field of view of the key ego frame (GT and predictions alike),
stated in metrics_summary.json's meta and the printed report; without it the metric is unchanged."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fov_cases import V, write_fov_root
from polarbevdet.errors import UserError
from polarbevdet.eval.evaluate import evaluate_results
from polarbevdet.eval.fov import GRID, grid_fov, parse_eval_fov, resolve_eval_fov
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_fov_root(tmp_path_factory.mktemp("fovroot"))


def _eval(root, fov=None):
    r, path, _ = root
    return evaluate_results(path, dataroot=r, version=V, split="all", fov=fov, fork=False)


def test_fov_drops_gt_and_predictions_outside_and_says_so(root):
    plain = _eval(root)
    assert plain.n_gt["car"] == 8 and plain.fov is None and "eval_fov" not in plain.summary["meta"]
    assert plain.summary["mean_dist_aps"]["car"] < 0.9  # the confident false positive ranks first
    fov = parse_eval_fov("-60,60,30")
    res = _eval(root, fov)
    assert res.n_gt["car"] == 2 and res.n_pred["car"] == 2  # "ahead" in each of the two samples
    assert res.summary["mean_dist_aps"]["car"] == pytest.approx(1.0)
    meta = res.summary["meta"]["eval_fov"]
    assert meta == {"azimuth_deg": [-60.0, 60.0], "r_min": 0.0, "r_max": 30.0, "pole": "the ego origin",
                    "source": "--eval-fov -60,60,30", "gt_outside": 6, "pred_outside": 8, "gt_inside": 2,
                    "pred_inside": 2}
    assert res.summary["meta"]["use_camera"] is True  # the results file's own meta is kept
    # a turn to the left: the field of view is in the ego frame (the heading matters, not the map's axes)
    left = _eval(root, parse_eval_fov("60,120,30"))
    assert left.n_gt["car"] == 2 and left.summary["meta"]["eval_fov"]["gt_inside"] == 2


def test_a_field_of_view_that_holds_everything_changes_no_number(root):
    plain, everything = _eval(root), _eval(root, parse_eval_fov("-180,180,1000"))
    a, b = dict(plain.summary), dict(everything.summary)
    for s in (a, b):
        s.pop("eval_time")
    assert b["meta"].pop("eval_fov")["gt_outside"] == 0
    assert json.dumps(a) == json.dumps(b)  # NaN included (NaN != NaN in a dict comparison)


def test_parse_eval_fov():
    fov = parse_eval_fov(" -115.2, 115.2, 75 ")
    assert (fov.azimuth_min, fov.azimuth_max, fov.r_max) == (-0.64 * math.pi, 0.64 * math.pi, 75.0)
    assert parse_eval_fov("GRID") == GRID
    full = parse_eval_fov("-180,180,50")
    assert full.grid.periodic and full.azimuth_min == -math.pi
    assert full.contains(np.array([[-10.0, 0.0], [-10.0, -1e-12], [49.9, 0.0], [50.0, 0.0]])).tolist() == [
        True, True, True, False]
    rear = parse_eval_fov("90,270,40")  # across ±180°
    assert rear.contains(np.array([[-10.0, 0.0], [-10.0, -1.0], [10.0, 0.0], [np.nan, 0.0]])).tolist() == [
        True, True, False, False]
    for bad in ("-60,60", "a,b,c", "60,-60,30", "-200,0,30", "-60,60,0", "-90,300,30", "0,10,inf"):
        with pytest.raises(UserError) as exc:
            parse_eval_fov(bad)
        assert "--eval-fov" in str(exc.value) and "\n" not in str(exc.value)


def test_grid_mode_is_the_models_grid_about_its_bev_origin(data_samples_infos):
    from polarbevdet.data.infofiles.infos import load_infos
    from polarbevdet.data.loading.augment import camera_center

    records = load_infos(data_samples_infos / "infos_val.npz")
    grid = PolarGrid(n_azimuth=256, n_radius=96, r_max=75.0, theta_min=-0.64 * math.pi, theta_max=0.64 * math.pi)
    fov = resolve_eval_fov(GRID, grid=grid, camera_centre=True, records=records, source="test")
    assert (fov.azimuth_min, fov.azimuth_max, fov.r_min, fov.r_max) == (grid.theta_min, grid.theta_max, 0.0, 75.0)
    rec = records[0]
    c = camera_center(np.stack([cam.keyego_T_cam(rec.global_T_ego) for cam in rec.cameras]))
    assert fov.poles([rec.token]).tolist() == [[c[0], c[1]]] and abs(c[0]) > 0.1  # a real offset
    plain = resolve_eval_fov(GRID, grid=grid, camera_centre=False, records=records, source="test")
    assert plain.poles([rec.token]).tolist() == [[0.0, 0.0]] and plain.pole_text.startswith("the ego origin")
    assert resolve_eval_fov(None, grid=grid, camera_centre=True, records=records, source="test") is None
    with pytest.raises(UserError, match="not polar"):
        grid_fov(CartesianGrid(), source="the grid of checkpoint x")


def test_grid_mode_scores_exactly_the_boxes_inside_the_grid(data_samples_infos, tmp_path):
    """GT inside the grid, counted independently from the info file (its ego-frame centres minus each sample's camera
    centre), equals what the metric keeps (the tables' global centres through the key ego pose); predictions too."""
    from conftest import DATA_SAMPLES
    from polarbevdet.data.infofiles.infos import load_infos
    from polarbevdet.eval.config import DetectionConfig
    from polarbevdet.eval.filters import class_ranges

    records = load_infos(data_samples_infos / "infos_val.npz")
    grid = PolarGrid(n_azimuth=256, n_radius=96, r_max=75.0, theta_min=-0.64 * math.pi, theta_max=0.64 * math.pi)
    fov = resolve_eval_fov(GRID, grid=grid, camera_centre=True, records=records, source="test")
    ranges = class_ranges(DetectionConfig.default())
    expect_gt, res = 0, {}
    for rec in records:
        pole = np.array(fov.poles([rec.token])[0])
        gt = rec.gt
        keep = (gt.num_points != 0) & (np.hypot(gt.center_ego[:, 0], gt.center_ego[:, 1]) < ranges[gt.labels])
        xy = gt.center_ego[keep, :2] - pole
        rel = grid.azimuth_offset(np.arctan2(xy[:, 1], xy[:, 0]))
        expect_gt += int(((rel >= 0) & (rel < grid.azimuth_span) & (np.hypot(xy[:, 0], xy[:, 1]) < 75.0)).sum())
        boxes = []  # one car 12 m ahead of the camera centre (inside), one 12 m behind it (outside)
        for dx in (12.0, -12.0):
            p = rec.global_T_ego @ np.array([pole[0] + dx, pole[1], 0.5, 1.0])
            boxes.append({"sample_token": rec.token, "translation": p[:3].tolist(), "size": [2.0, 4.0, 1.5],
                          "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [0.0, 0.0], "detection_name": "car",
                          "attribute_name": "vehicle.parked", "detection_score": 0.5})
        res[rec.token] = boxes
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"meta": {"use_camera": True}, "results": res}))
    out = evaluate_results(path, dataroot=DATA_SAMPLES, version="v1.0-synth", split="synth_val", fov=fov, fork=False)
    meta = out.summary["meta"]["eval_fov"]
    assert meta["gt_inside"] == expect_gt and meta["gt_outside"] > 0 and expect_gt > 0
    assert meta["pred_inside"] == meta["pred_outside"] == len(records)
    assert meta["pole"].startswith("each sample's camera centre")


def test_cli_states_the_field_of_view_and_refuses_grid_without_a_model(root, tmp_path, capsys):
    from polarbevdet_cli.main import main

    r, path, _ = root
    out = tmp_path / "out"
    args = ["eval", "--results", str(path), "--dataroot", str(r), "--version", V, "--split", "all", "--out"]
    assert main([*args, str(out), "--eval-fov=-60,60,30"]) == 0
    printed = capsys.readouterr().out
    assert "Field of view" in printed and "azimuth [-60°, 60°)" in printed and "6 GT and 8 predictions" in printed
    meta = json.loads((out / "metrics_summary.json").read_text())["meta"]
    assert meta["eval_fov"]["gt_inside"] == 2
    for bad, words in (("grid", "needs --checkpoint or --onnx"), ("-60,60", "expected AZ0,AZ1,RMAX")):
        assert main([*args, str(tmp_path / "no"), "--eval-fov", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], err
        assert not (tmp_path / "no").exists()
    plain = tmp_path / "plain"
    assert main([*args, str(plain)]) == 0
    assert "Field of view" not in capsys.readouterr().out
    assert "eval_fov" not in json.loads((plain / "metrics_summary.json").read_text())["meta"]

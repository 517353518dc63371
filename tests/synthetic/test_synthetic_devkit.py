"""The official nuscenes-devkit loads a generated dataroot and sees exactly what we generated.

Runs tests/devkit/devkit_load_synthetic.py in the devkit environment (fixture `devkit_python`) and compares:
table sizes, the DetectionEval GT of the custom splits box by box, `box_velocity` against the true
velocities of the world, `points_in_box` recounts against num_lidar_pts, and `get_sample_data` boxes of every
camera. For the nuScenes rig and for the five-camera `waymo5` rig (other channel names, two image sizes).
"""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import DEVKIT_SCRIPTS

from polarbevdet.data.classes import CATEGORY_TO_DETECTION, TABLE_NAMES
from polarbevdet.synthetic import SyntheticConfig, make_synthetic
from polarbevdet.synthetic.frames import scene_time, scene_timing
from polarbevdet.synthetic.world import build_scene
from polarbevdet.synthetic.writer import TableWriter
from polarbevdet.geometry.transforms import make_transform

ORACLE = DEVKIT_SCRIPTS / "devkit_load_synthetic.py"
CFG = SyntheticConfig(seed=13, scenes=2, samples_per_scene=5, objects_per_scene=50, resolution=(320, 180), workers=0)
CFGS = {"nuscenes": CFG, "waymo5": CFG.with_overrides(rig="waymo5", resolution=(240, 160))}

pytestmark = pytest.mark.devkit


@pytest.fixture(scope="module", params=sorted(CFGS))
def generated(request, tmp_path_factory, devkit_python):
    cfg = CFGS[request.param]
    root = tmp_path_factory.mktemp("synth-devkit") / "root"
    make_synthetic(root, cfg)
    tables = {n: json.loads((root / cfg.version / f"{n}.json").read_text()) for n in TABLE_NAMES}
    results = {}
    for split in ("synth_train", "synth_val"):
        out = root.parent / f"{split}.json"
        proc = subprocess.run([devkit_python, str(ORACLE), "--dataroot", str(root), "--version", cfg.version,
                               "--split", split, "--recount", "10", "--out", str(out)],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
        results[split] = json.loads(out.read_text())
    return root, tables, results, cfg


def _truth(tables: dict, cfg: SyntheticConfig) -> dict[str, tuple]:
    """annotation token -> (world, scene time, actor index), recomputed from the worlds."""
    writer = TableWriter(cfg)
    out = {}
    for s in range(cfg.scenes):
        world = build_scene(cfg, s, geometry=False)
        for k, tim in enumerate(scene_timing(world, cfg.samples_per_scene, cfg.seed)):
            for i in range(len(world.actors)):
                out[writer.token("sample_annotation", s, k, i)] = (world, scene_time(world, tim.lidar_us), i)
    return out


def test_devkit_tables_and_split_gt_equal_ours(generated):
    root, tables, results, cfg = generated
    res = results["synth_val"]
    assert res["tables"] == {n: len(tables[n]) for n in res["tables"]}
    splits = json.loads((root / cfg.version / "splits.json").read_text())
    scenes = {s["token"]: s["name"] for s in tables["scene"]}
    cats = {c["token"]: c["name"] for c in tables["category"]}
    inst = {i["token"]: cats[i["category_token"]] for i in tables["instance"]}
    atts = {a["token"]: a["name"] for a in tables["attribute"]}
    for split, res in results.items():
        ours = [s["token"] for s in tables["sample"] if scenes[s["scene_token"]] in splits[split]]
        assert res["split_samples"] == ours and ours
        n_boxes = 0
        for tok in ours:
            expected = [a for a in tables["sample_annotation"] if a["sample_token"] == tok
                        and inst[a["instance_token"]] in CATEGORY_TO_DETECTION]
            got = res["gt"][tok]
            assert len(got) == len(expected)
            for g, a in zip(got, expected):
                assert g["detection_name"] == CATEGORY_TO_DETECTION[inst[a["instance_token"]]]
                assert g["translation"] == a["translation"] and g["size"] == a["size"]
                assert np.allclose(g["rotation"], a["rotation"], atol=1e-12)
                assert g["num_pts"] == a["num_lidar_pts"] + a["num_radar_pts"]
                assert g["attribute_name"] == (atts[a["attribute_tokens"][0]] if a["attribute_tokens"] else "")
                n_boxes += 1
        assert n_boxes > 20


def test_devkit_velocity_recovers_the_true_motion(generated):
    """On straight roads the devkit's finite difference equals the true velocity of constant-speed movers;
    on curves it equals the chord through the world's own positions (and the tangent to first order)."""
    _, tables, results, cfg = generated
    truth = _truth(tables, cfg)
    vel = results["synth_val"]["velocity"]
    ann = {a["token"]: a for a in tables["sample_annotation"]}
    stamp = {s["token"]: s["timestamp"] for s in tables["sample"]}
    checked = straight = 0
    for a in tables["sample_annotation"]:
        v = vel[a["token"]]
        if not a["prev"] and not a["next"]:
            assert v[0] is None and v[1] is None
            continue
        world, t, i = truth[a["token"]]
        first, last = ann[a["prev"] or a["token"]], ann[a["next"] or a["token"]]
        t0 = (stamp[first["sample_token"]] - world.start_us) * 1e-6
        t1 = (stamp[last["sample_token"]] - world.start_us) * 1e-6
        x0, y0, _, _ = world.actor_poses(t0)
        x1, y1, _, _ = world.actor_poses(t1)
        chord = ((x1[i] - x0[i]) / (t1 - t0), (y1[i] - y0[i]) / (t1 - t0))
        assert math.hypot(v[0] - chord[0], v[1] - chord[1]) < 0.005  # mm-rounded positions over >= 0.5 s
        prof = world.actors[i].motion.profile
        if prof.v0 != prof.v1:  # accelerating: the finite difference is only approximate
            continue
        vx, vy = world.actor_velocities(t)
        tol = 0.01 if world.road.kappa == 0 else 0.2
        assert math.hypot(v[0] - vx[i], v[1] - vy[i]) < tol, (world.actors[i].kind, v, vx[i], vy[i])
        checked += 1
        straight += world.road.kappa == 0 and math.hypot(vx[i], vy[i]) > 1.0
    assert checked > 50 and straight > 10  # seed 13: one straight and one curved scene


def test_devkit_point_recount_and_camera_boxes(generated):
    _, tables, results, cfg = generated
    res = results["synth_val"]
    anns = {a["token"]: a for a in tables["sample_annotation"]}
    assert len(res["recount"]) > 30
    for tok, n in res["recount"].items():
        assert n == anns[tok]["num_lidar_pts"], tok
    # get_sample_data: boxes in each camera frame, with the camera's own ego pose
    sd = {(s["sample_token"], s["filename"].split("/")[1]): s for s in tables["sample_data"]}
    cs = {c["token"]: c for c in tables["calibrated_sensor"]}
    ep = {e["token"]: e for e in tables["ego_pose"]}
    cams = res["cameras"]
    from polarbevdet.synthetic.camera_rig import load_rig

    assert sorted(cams["channels"]) == sorted(load_rig(cfg.rig).channels)  # every camera of the rig
    n = 0
    for ch, info in cams["channels"].items():
        rec = sd[(cams["sample"], ch)]
        c = cs[rec["calibrated_sensor_token"]]
        assert np.allclose(info["intrinsic"], c["camera_intrinsic"])
        e = ep[rec["ego_pose_token"]]
        g = make_transform(np.array(e["rotation"]), np.array(e["translation"])) @ make_transform(
            np.array(c["rotation"]), np.array(c["translation"]))
        for b in info["boxes"]:
            ours = np.linalg.inv(g) @ np.append(anns[b["token"]]["translation"], 1.0)
            assert np.allclose(ours[:3], b["center"], atol=1e-6)
            n += 1
    assert n > 5

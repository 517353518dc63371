"""Our samples and GT equal the official nuscenes-devkit's, box by box (oracle: tests/devkit/devkit_gt.py).

Compared per sample (same order): annotation tokens and order, detection class, attribute, `box_velocity`
(NaN where the devkit gives NaN), num_lidar/radar_pts, the global box, the box in the key-frame ego frame,
every box centre in every camera frame (the devkit's `get_sample_data` chain), the LiDAR points the
devkit maps into each image, the eval loader's `load_gt`, and the per-class counts of boxes with >= 1
point that `prepare-data` reports.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import DEVKIT_SCRIPTS

from polarbevdet.data.classes import DETECTION_CLASSES
from polarbevdet.data.infofiles.prepare import count_boxes, prepare_data
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.data.loading.sensor_io import read_lidar_points
from polarbevdet.geometry.transforms import invert_transform, project_to_image, transform_points, wrap_angle

pytestmark = pytest.mark.devkit
ORACLE = DEVKIT_SCRIPTS / "devkit_gt.py"


def run_oracle(python: str, root: Path, version: str, out: Path, *extra: str) -> dict:
    proc = subprocess.run([python, str(ORACLE), "--dataroot", str(root), "--version", version, "--out", str(out),
                           *extra], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


def close(a, b, atol):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape
    assert np.array_equal(np.isnan(a), np.isnan(b)), (a, b)
    np.testing.assert_allclose(a[~np.isnan(a)], b[~np.isnan(b)], atol=atol, rtol=0)


def compare(ours, dk: dict, root: Path, points: bool) -> None:
    assert [r.token for r in ours] == [s["token"] for s in dk["samples"]]
    n_boxes = 0
    for r, s in zip(ours, dk["samples"]):
        assert (r.scene_name, r.timestamp, r.prev, r.next, r.lidar.path) == (
            s["scene_name"], s["timestamp"], s["prev"], s["next"], s["lidar_path"])
        close(r.global_T_ego[:3, 3], s["ego_translation"], 0)
        g, boxes = r.gt, s["boxes"]
        assert g.annotation_tokens == [b["token"] for b in boxes]  # same boxes, same (table) order
        assert [DETECTION_CLASSES[i] for i in g.labels] == [b["detection_name"] for b in boxes]
        assert g.attributes == [b["attribute_name"] for b in boxes]
        assert g.instance_tokens == [b["instance_token"] for b in boxes]
        assert g.num_lidar_pts.tolist() == [b["num_lidar_pts"] for b in boxes]
        assert g.num_radar_pts.tolist() == [b["num_radar_pts"] for b in boxes]
        if not boxes:
            continue
        n_boxes += len(boxes)
        close(g.velocity_global, [b["velocity"] for b in boxes], 1e-12)
        close(g.center_global, [b["translation"] for b in boxes], 0)
        close(g.rotation_global, [b["rotation"] for b in boxes], 0)
        close(g.size_lwh, [[b["size"][1], b["size"][0], b["size"][2]] for b in boxes], 0)
        close(g.center_ego, [b["center_ego"] for b in boxes], 1e-9)
        close(g.velocity_ego, [b["velocity_ego"] for b in boxes], 1e-9)
        dyaw = wrap_angle(g.yaw_ego - np.array([b["yaw_ego"] for b in boxes]))
        assert np.abs(dyaw).max() < 1e-9
        # mmdetection3d-style infos use pyquaternion's yaw_pitch_roll; it differs by the ego's tilt only
        dypr = wrap_angle(g.yaw_ego - np.array([b["yaw_pitch_roll_ego"] for b in boxes]))
        assert np.abs(dypr).max() < 5e-3
        for cam in r.cameras if s["cameras"] else []:
            c = s["cameras"][cam.channel]
            assert cam.image_path == c["filename"]
            close(cam.intrinsics.ravel(), c["intrinsic"], 0)
            cam_T_key = invert_transform(cam.keyego_T_cam(r.global_T_ego))
            ours_c = transform_points(cam_T_key, g.center_ego)
            close(ours_c, [c["centers"][t] for t in g.annotation_tokens], 1e-8)
    if points:
        for r, s in zip(ours, dk["samples"]):
            pts = read_lidar_points(root / r.lidar.path)[:, :3]
            for cam in r.cameras:
                cam_T_lidar = invert_transform(cam.global_T_ego @ cam.ego_T_cam) @ r.global_T_ego @ r.lidar.ego_T_lidar
                uv, depth = project_to_image(cam.intrinsics, transform_points(cam_T_lidar, pts))
                keep = ((depth > 1.0) & (uv[:, 0] > 1) & (uv[:, 0] < cam.width - 1) & (uv[:, 1] > 1)
                        & (uv[:, 1] < cam.height - 1))  # the devkit's map_pointcloud_to_image filter
                c = s["cameras"][cam.channel]
                assert int(keep.sum()) == len(c["points_depth"]) > 1000
                # the devkit moves the points in float32 (LidarPointCloud) through global coordinates of
                # ~1 km, which costs ~1e-4 m; we stay in float64
                close(uv[keep].T, c["points_uv"], 0.05)
                close(depth[keep], c["points_depth"], 2e-3)
    assert n_boxes == sum(len(s["boxes"]) for s in dk["samples"])


def devkit_counts(dk: dict, scenes: set[str] | None = None) -> dict[str, int]:
    counts = dict.fromkeys(DETECTION_CLASSES, 0)
    for s in dk["samples"]:
        if scenes is None or s["scene_name"] in scenes:
            for b in s["boxes"]:
                counts[b["detection_name"]] += b["num_lidar_pts"] + b["num_radar_pts"] >= 1
    return counts


@pytest.mark.parametrize("which,version,split", [("real_a", "v1.0-mini", "mini_train"),
                                                 ("real_b", "v1.0-trainval", "val")])
def test_real_fixtures_equal_devkit(which, version, split, request, devkit_python, tmp_path):
    root = request.getfixturevalue(which)
    dk = run_oracle(devkit_python, root, version, tmp_path / "dk.json", "--points", "--eval-split", split)
    ours = load_samples(root, version)
    compare(ours, dk, root, points=True)
    assert {k: v for k, v in count_boxes(ours).items() if v} == dk["counts"]
    summary = prepare_data(root, version, tmp_path / "out", splits=[split])
    assert summary["splits"][split]["boxes"] == devkit_counts(dk)
    # the devkit's eval loader (load_gt) agrees too
    for r in ours:
        ref = dk["load_gt"][r.token]
        assert [[DETECTION_CLASSES[l], a] for l, a in zip(r.gt.labels, r.gt.attributes)] == [x[:2] for x in ref]
        close(r.gt.velocity_global, [x[2] for x in ref], 1e-12)
        assert r.gt.num_points.tolist() == [x[3] for x in ref]


def test_realgt_minival_equals_devkit(realgt_minival, devkit_python, tmp_path):
    dk = run_oracle(devkit_python, realgt_minival, "v1.0-mini", tmp_path / "dk.json", "--eval-split", "mini_val",
                    "--camera-every", "7")
    assert sum(bool(s["cameras"]) for s in dk["samples"]) == 12  # camera chain checked on 12 of 82 samples
    ours = load_samples(realgt_minival, "v1.0-mini", check_files=False)
    compare(ours, dk, realgt_minival, points=False)
    vel = np.concatenate([r.gt.velocity_global for r in ours])
    assert np.isnan(vel).any() and (~np.isnan(vel)).sum() > 3000  # both cases are exercised
    summary = prepare_data(realgt_minival, "v1.0-mini", tmp_path / "out", splits=["mini_val"], tables_only=True)
    val_scenes = {"scene-0103", "scene-0916"}
    assert summary["splits"]["mini_val"]["boxes"] == devkit_counts(dk, val_scenes)
    assert summary["splits"]["mini_val"]["samples"] == len(dk["load_gt"]) == 81
    by = {r.token: r for r in ours}
    for tok, ref in dk["load_gt"].items():
        r = by[tok]
        assert [DETECTION_CLASSES[l] for l in r.gt.labels] == [x[0] for x in ref]
        close(r.gt.velocity_global, [x[2] for x in ref], 1e-12)
        assert r.gt.num_points.tolist() == [x[3] for x in ref]


def test_synthetic_equals_devkit(devkit_python, tmp_path):
    synthetic = pytest.importorskip("polarbevdet.synthetic", reason="synthetic generator not available yet")
    if not hasattr(synthetic, "make_synthetic"):
        pytest.skip("polarbevdet.synthetic.make_synthetic not available yet")
    from polarbevdet.synthetic import SyntheticConfig, make_synthetic

    root = tmp_path / "synth"
    make_synthetic(root, SyntheticConfig(seed=0, scenes=2, samples_per_scene=4, objects_per_scene=20,
                                         tables_only=True, version="v1.0-synth"))
    dk = run_oracle(devkit_python, root, "v1.0-synth", tmp_path / "dk.json")
    ours = load_samples(root, "v1.0-synth", check_files=False)
    compare(ours, dk, root, points=False)
    assert sum(len(r.gt) for r in ours) > 20
    vel = np.concatenate([r.gt.velocity_global for r in ours])
    assert (~np.isnan(vel)).any()
    summary = prepare_data(root, "v1.0-synth", tmp_path / "out", tables_only=True)
    splits = json.loads((root / "v1.0-synth" / "splits.json").read_text())
    for name, scenes in splits.items():
        name = next(n for n in summary["splits"] if splits[n] == scenes)  # duplicates are prepared once
        assert summary["splits"][name]["boxes"] == devkit_counts(dk, set(scenes))
        assert summary["splits"][name]["samples"] == sum(s["scene_name"] in scenes for s in dk["samples"])

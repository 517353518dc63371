"""`load_samples` on the REAL nuScenes fixtures: records, hand-computed boxes, camera and LiDAR projection.

The hand computations read the table JSON with the standard library and do the quaternion maths with
pyquaternion, independently of polarbevdet.geometry. The overlay image (LiDAR points coloured by depth,
GT box corners and centres, on the 6 real images) is written to the test's tmp folder for a human look.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pyquaternion import Quaternion

from polarbevdet.data.classes import CAMERA_CHANNELS, DETECTION_CLASSES
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.data.loading.sensor_io import read_image_rgb, read_lidar_points
from polarbevdet.geometry.transforms import (
    box_corners,
    invert_transform,
    project_to_image,
    quat_to_matrix,
    transform_points,
)


def tables_json(root: Path, version: str, name: str) -> list[dict]:
    return json.loads((root / version / f"{name}.json").read_text())


def by_token(records: list[dict]) -> dict[str, dict]:
    return {r["token"]: r for r in records}


@pytest.fixture(scope="module")
def sample_a(real_a):
    (rec,) = load_samples(real_a, "v1.0-mini")
    return rec


@pytest.fixture(scope="module")
def sample_b(real_b):
    (rec,) = load_samples(real_b, "v1.0-trainval")
    return rec


@pytest.fixture(scope="module")
def minival(realgt_minival):
    return load_samples(realgt_minival, "v1.0-mini", check_files=False)


def test_record_fields_real_a(sample_a, real_a):
    r = sample_a
    assert r.token == "ca9a282c9e77460f8360f564131a8af5" and r.scene_name == "scene-0061"
    assert r.prev == "" and r.next == ""
    assert [c.channel for c in r.cameras] == list(CAMERA_CHANNELS)
    for c in r.cameras:
        assert (real_a / c.image_path).is_file() and c.image_path.startswith(f"samples/{c.channel}/")
        assert (c.width, c.height) == (1600, 900)
        h, w, _ = read_image_rgb(real_a / c.image_path).shape
        assert (w, h) == (c.width, c.height)
        assert str(c.timestamp) in c.image_path
        assert 0 < r.timestamp - c.timestamp < 50_000  # cameras fire up to ~45 ms before the LiDAR
    assert r.lidar.timestamp == r.timestamp and (real_a / r.lidar.path).is_file()
    # the mix of classes the README lists (pushable_pullable dropped)
    names = [DETECTION_CLASSES[i] for i in r.gt.labels]
    assert len(names) == 68 and names.count("pedestrian") == 30 and names.count("barrier") == 22
    assert np.isnan(r.gt.velocity_global).all()  # no prev/next in a one-frame fixture: devkit gives NaN
    assert np.isnan(r.gt.velocity_ego).all()


@pytest.mark.parametrize("fixture,version", [("real_a", "v1.0-mini"), ("real_b", "v1.0-trainval")])
def test_calibration_and_poses_match_tables(fixture, version, request):
    root = request.getfixturevalue(fixture)
    (r,) = load_samples(root, version)
    sd = by_token(tables_json(root, version, "sample_data"))
    cs = by_token(tables_json(root, version, "calibrated_sensor"))
    ep = by_token(tables_json(root, version, "ego_pose"))
    for cam in r.cameras:
        rec = sd[cam.sample_data_token]
        c, e = cs[rec["calibrated_sensor_token"]], ep[rec["ego_pose_token"]]
        np.testing.assert_allclose(cam.intrinsics, np.array(c["camera_intrinsic"]), atol=0)
        np.testing.assert_allclose(cam.ego_T_cam[:3, :3], Quaternion(c["rotation"]).rotation_matrix, atol=1e-12)
        np.testing.assert_allclose(cam.ego_T_cam[:3, 3], c["translation"], atol=0)
        np.testing.assert_allclose(cam.global_T_ego[:3, :3], Quaternion(e["rotation"]).rotation_matrix, atol=1e-12)
        np.testing.assert_allclose(cam.global_T_ego[:3, 3], e["translation"], atol=0)
        assert cam.timestamp == rec["timestamp"] == e["timestamp"]
    lid = sd[r.lidar.sample_data_token]
    np.testing.assert_allclose(r.global_T_ego[:3, 3], ep[lid["ego_pose_token"]]["translation"], atol=0)


@pytest.mark.parametrize("token", ["ef63a697930c4b20a6b9791f423351da", "83d881a6b3d94ef3a3bc3b585cc514f8"])
def test_boxes_by_hand_real_a(sample_a, real_a, token):
    """The two annotations whose full records are published: ego-frame box computed by hand."""
    ann = by_token(tables_json(real_a, "v1.0-mini", "sample_annotation"))[token]
    sd = by_token(tables_json(real_a, "v1.0-mini", "sample_data"))[sample_a.lidar.sample_data_token]
    pose = by_token(tables_json(real_a, "v1.0-mini", "ego_pose"))[sd["ego_pose_token"]]
    q_pose = Quaternion(pose["rotation"])
    center = q_pose.inverse.rotate(np.array(ann["translation"]) - np.array(pose["translation"]))
    orient = q_pose.inverse * Quaternion(ann["rotation"])
    heading = orient.rotate([1.0, 0.0, 0.0])
    i = sample_a.gt.annotation_tokens.index(token)
    g = sample_a.gt
    np.testing.assert_allclose(g.center_ego[i], center, atol=1e-9)
    assert g.yaw_ego[i] == pytest.approx(np.arctan2(heading[1], heading[0]), abs=1e-9)
    w, l, h = ann["size"]
    np.testing.assert_allclose(g.size_lwh[i], [l, w, h])
    np.testing.assert_allclose(g.center_global[i], ann["translation"])
    np.testing.assert_allclose(g.rotation_global[i], ann["rotation"])
    assert g.num_lidar_pts[i] == ann["num_lidar_pts"] and g.num_radar_pts[i] == ann["num_radar_pts"]
    assert g.instance_tokens[i] == ann["instance_token"] and g.visibility[i] == ann["visibility_token"]
    attr = by_token(tables_json(real_a, "v1.0-mini", "attribute"))[ann["attribute_tokens"][0]]["name"]
    assert g.attributes[i] == attr
    if token.startswith("83d8"):
        assert DETECTION_CLASSES[g.labels[i]] == "truck" and l > 10  # the parked truck, 10.2 m long


def test_velocity_by_hand_minival(minival, realgt_minival):
    """Centred and one-sided finite differences from the JSON, rotated into ego by hand (spec §2.4)."""
    anns = by_token(tables_json(realgt_minival, "v1.0-mini", "sample_annotation"))
    ts = {s["token"]: s["timestamp"] for s in tables_json(realgt_minival, "v1.0-mini", "sample")}
    checked = {"both": 0, "prev": 0, "next": 0}
    for r in minival[5:12]:
        q_pose = Quaternion(matrix=r.global_T_ego[:3, :3], atol=1e-7)
        for i, tok in enumerate(r.gt.annotation_tokens[:15]):
            a = anns[tok]
            first = anns[a["prev"]] if a["prev"] else a
            last = anns[a["next"]] if a["next"] else a
            if not a["prev"] and not a["next"]:
                assert np.isnan(r.gt.velocity_global[i]).all()
                continue
            dt = 1e-6 * ts[last["sample_token"]] - 1e-6 * ts[first["sample_token"]]
            v = (np.array(last["translation"]) - np.array(first["translation"])) / dt
            kind = "both" if a["prev"] and a["next"] else "prev" if a["prev"] else "next"
            checked[kind] += 1
            np.testing.assert_allclose(r.gt.velocity_global[i], v[:2], atol=1e-12)
            v_ego = q_pose.inverse.rotate(np.array([v[0], v[1], 0.0]))
            np.testing.assert_allclose(r.gt.velocity_ego[i], v_ego[:2], atol=1e-9)
            # rotated, not translated: the speed survives up to the ego's small pitch/roll
            assert np.linalg.norm(r.gt.velocity_ego[i]) == pytest.approx(np.linalg.norm(v[:2]), rel=2e-2, abs=1e-6)
    assert checked["both"] > 20


def test_temporal_links_minival(minival):
    by = {r.token: r for r in minival}
    for r in minival:
        if r.next:
            n = by[r.next]
            assert n.scene_token == r.scene_token and n.prev == r.token
            assert 0.3e6 < n.timestamp - r.timestamp < 0.7e6  # key frames at 2 Hz
    assert sum(1 for r in minival if r.prev == "") == 3  # three scenes


def camera_pixels(r, cam, points_ego):
    """Key-ego points -> this camera's pixels through global and the camera's own ego pose."""
    cam_T_keyego = invert_transform(cam.keyego_T_cam(r.global_T_ego))
    return project_to_image(cam.intrinsics, transform_points(cam_T_keyego, points_ego))


def hand_pixels(r, cam, center_global):
    """Devkit chain by hand with pyquaternion: global -> camera's ego -> camera -> pixels."""
    qe = Quaternion(matrix=cam.global_T_ego[:3, :3], atol=1e-7)
    qc = Quaternion(matrix=cam.ego_T_cam[:3, :3], atol=1e-7)
    p = qe.inverse.rotate(np.asarray(center_global) - cam.global_T_ego[:3, 3])
    p = qc.inverse.rotate(p - cam.ego_T_cam[:3, 3])
    uvw = cam.intrinsics @ p
    return uvw[:2] / uvw[2], p[2]


@pytest.mark.parametrize("which", ["real_a", "real_b", "minival"])
def test_gt_boxes_project_to_sensible_pixels(which, request):
    samples = request.getfixturevalue("minival")[::8] if which == "minival" else [
        request.getfixturevalue({"real_a": "sample_a", "real_b": "sample_b"}[which])]
    n_in = 0
    for r in samples:
        seen = np.zeros(len(r.gt), dtype=bool)
        for cam in r.cameras:
            uv, depth = camera_pixels(r, cam, r.gt.center_ego)
            inside = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
            for i in np.flatnonzero(inside):
                ref_uv, ref_depth = hand_pixels(r, cam, r.gt.center_global[i])
                np.testing.assert_allclose(uv[i], ref_uv, atol=1e-6)
                assert depth[i] == pytest.approx(ref_depth, abs=1e-9)
                # a sensible pixel: the box spans a size in pixels consistent with its size and depth
                corners = box_corners(r.gt.center_ego[i], r.gt.size_lwh[i], r.gt.yaw_ego[i])[0]
                cuv, cdepth = camera_pixels(r, cam, corners)
                if (cdepth > 0.5).all():
                    span = np.ptp(cuv[:, 1])
                    expect = cam.intrinsics[1, 1] * r.gt.size_lwh[i, 2] / depth[i]
                    assert 0.5 * expect < span < 3.0 * expect + 5
            seen |= inside
            n_in += int(inside.sum())
            # centres in front of the camera project in the direction of the camera's optical axis
            fwd = transform_points(invert_transform(cam.keyego_T_cam(r.global_T_ego)), r.gt.center_ego)[:, 2] > 0
            assert np.all(fwd == (depth > 0))
        far = np.linalg.norm(r.gt.center_ego[:, :2], axis=1) > 3.0
        assert seen[far].mean() > 0.7  # six cameras cover almost all around the car
    assert n_in > 30


def lidar_in_cameras(r, root):
    """LiDAR points lidar -> ego -> global -> camera's ego -> camera -> pixels, per camera."""
    pts = read_lidar_points(root / r.lidar.path)
    p_ego = transform_points(r.lidar.ego_T_lidar, pts[:, :3])
    out = {}
    for cam in r.cameras:
        cam_T_global = invert_transform(cam.global_T_ego @ cam.ego_T_cam)
        p_cam = transform_points(cam_T_global @ r.lidar.global_T_ego, p_ego)
        uv, depth = project_to_image(cam.intrinsics, p_cam)
        keep = (depth > 1.0) & (uv[:, 0] > 1) & (uv[:, 0] < cam.width - 1) & (uv[:, 1] > 1) & (uv[:, 1] < cam.height - 1)
        out[cam.channel] = (uv[keep], depth[keep])
    return p_ego, out


@pytest.mark.parametrize("which", ["real_a", "real_b"])
def test_lidar_points_in_boxes_equal_num_lidar_pts(which, request):
    """Recounting the real sweep's points inside each GT box (full 3-D box in ego) gives num_lidar_pts."""
    r = request.getfixturevalue({"real_a": "sample_a", "real_b": "sample_b"}[which])
    root = request.getfixturevalue(which)
    p_ego, _ = lidar_in_cameras(r, root)
    ego_R_global = r.global_T_ego[:3, :3].T
    for i in range(len(r.gt)):
        rot = ego_R_global @ quat_to_matrix(r.gt.rotation_global[i])  # box -> ego (with the ego's tilt)
        local = (p_ego - r.gt.center_ego[i]) @ rot
        lwh = r.gt.size_lwh[i]
        n = int(np.all(np.abs(local) <= lwh / 2, axis=1).sum())
        assert n == r.gt.num_lidar_pts[i], r.gt.annotation_tokens[i]


def _depth_colours(depth: np.ndarray) -> np.ndarray:
    import matplotlib

    t = np.clip((np.log(depth) - np.log(1.0)) / (np.log(60.0) - np.log(1.0)), 0, 1)
    return (matplotlib.colormaps["turbo"](t)[:, :3] * 255).astype(np.uint8)


def write_overlay(r, root: Path, path: Path, scale: float = 0.5) -> dict[str, int]:
    """3 x 2 mosaic of the six images with LiDAR points (coloured by depth) and GT boxes drawn on them."""
    from PIL import Image, ImageDraw

    _, proj = lidar_in_cameras(r, root)
    tiles, counts = [], {}
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    for cam in r.cameras:
        im = Image.fromarray(read_image_rgb(root / cam.image_path))
        draw = ImageDraw.Draw(im)
        uv, depth = proj[cam.channel]
        counts[cam.channel] = len(depth)
        rad = cam.width / 800.0  # 2 px dots on 1600 px images
        for (u, v), col in zip(uv, _depth_colours(depth)):
            if rad < 1:
                draw.point((u, v), fill=tuple(int(c) for c in col))
            else:
                draw.ellipse([u - rad, v - rad, u + rad, v + rad], fill=tuple(int(c) for c in col))
        corners = box_corners(r.gt.center_ego, r.gt.size_lwh, r.gt.yaw_ego)  # M, 8, 3
        for i in range(len(r.gt)):
            cuv, cd = camera_pixels(r, cam, corners[i])
            if (cd <= 0.5).any():
                continue
            if not ((cuv[:, 0] > 0) & (cuv[:, 0] < cam.width) & (cuv[:, 1] > 0) & (cuv[:, 1] < cam.height)).any():
                continue
            colour = (255, 40, 40) if r.gt.num_points[i] > 0 else (255, 255, 255)
            lw = max(1, round(1.5 * rad))
            for a, b in edges:
                draw.line([tuple(cuv[a]), tuple(cuv[b])], fill=colour, width=lw)
            ((cu, cv),), _ = camera_pixels(r, cam, r.gt.center_ego[i : i + 1])
            draw.ellipse([cu - 3 * lw, cv - 3 * lw, cu + 3 * lw, cv + 3 * lw], outline=(255, 255, 0), width=lw)
        draw.text((20, 20), cam.channel, fill=(255, 255, 255))
        tiles.append(im.resize((int(cam.width * scale), int(cam.height * scale))))
    w, h = tiles[0].size
    mosaic = Image.new("RGB", (3 * w, 2 * h))
    for k, t in enumerate(tiles):  # top: FRONT_LEFT, FRONT, FRONT_RIGHT; bottom: BACK_LEFT, BACK, BACK_RIGHT
        slot = {"CAM_FRONT_LEFT": 0, "CAM_FRONT": 1, "CAM_FRONT_RIGHT": 2,
                "CAM_BACK_RIGHT": 3, "CAM_BACK": 4, "CAM_BACK_LEFT": 5}[r.cameras[k].channel]
        mosaic.paste(t, ((slot % 3) * w, (slot // 3) * h))
    mosaic.save(path)
    return counts


@pytest.mark.parametrize("which", ["real_a", "real_b"])
def test_lidar_projects_into_images_and_overlay(which, request, tmp_path):
    r = request.getfixturevalue({"real_a": "sample_a", "real_b": "sample_b"}[which])
    root = request.getfixturevalue(which)
    path = tmp_path / f"overlay_{which}.png"
    counts = write_overlay(r, root, path)
    _, counts_uv = lidar_in_cameras(r, root)
    print(f"overlay written to {path}")
    assert path.is_file() and path.stat().st_size > 100_000
    # ~34.7k points in the sweep; every camera sees thousands of them, inside its frame
    assert all(n > 2000 for n in counts.values()), counts
    assert 15_000 < sum(counts.values()) < 34_720
    # LiDAR points that land in the middle of a box's image are about as deep as the box
    corners = box_corners(r.gt.center_ego, r.gt.size_lwh, r.gt.yaw_ego)  # M, 8, 3
    checked = 0
    for cam in r.cameras:
        uv, depth = counts_uv[cam.channel]
        for i in np.flatnonzero(r.gt.num_lidar_pts >= 30):
            cuv, cd = camera_pixels(r, cam, corners[i])
            if (cd <= 1).any() or not ((cuv >= 0).all() and (cuv[:, 0] < cam.width).all() and (cuv[:, 1] < cam.height).all()):
                continue
            lo, hi = cuv.min(axis=0), cuv.max(axis=0)
            mid, half = (lo + hi) / 2, (hi - lo) / 4  # the central half of the box's image
            near = np.all(np.abs(uv - mid) < half, axis=1)
            if near.sum() >= 3:
                checked += 1
                ((_, _),), centre_depth = camera_pixels(r, cam, r.gt.center_ego[i : i + 1])
                assert abs(np.median(depth[near]) - centre_depth[0]) < r.gt.size_lwh[i, :2].max(), r.gt.annotation_tokens[i]
    assert checked >= 3


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    """A fresh, small make-synthetic dataroot with images and LiDAR (the generator of issue 2 §4)."""
    synthetic = pytest.importorskip("polarbevdet.synthetic", reason="synthetic generator not available")
    root = tmp_path_factory.mktemp("synth") / "root"
    synthetic.make_synthetic(root, synthetic.SyntheticConfig(seed=0, scenes=2, samples_per_scene=3,
                                                             objects_per_scene=20, resolution=(400, 225)))
    return root


def test_synthetic_lidar_counts_projection_and_overlay(synthetic_root, tmp_path):
    """On generated data too: ray-cast points inside each box = num_lidar_pts; points land in the images."""
    samples = load_samples(synthetic_root, "v1.0-synth")
    assert len(samples) == 6 and all(len(r.cameras) == 6 for r in samples)
    for r in samples:
        p_ego, proj = lidar_in_cameras(r, synthetic_root)
        ego_R_global = r.global_T_ego[:3, :3].T
        for i in range(len(r.gt)):
            local = (p_ego - r.gt.center_ego[i]) @ (ego_R_global @ quat_to_matrix(r.gt.rotation_global[i]))
            assert int(np.all(np.abs(local) <= r.gt.size_lwh[i] / 2, axis=1).sum()) == r.gt.num_lidar_pts[i]
        assert all(len(d) > 500 for _, d in proj.values())
    path = tmp_path / "overlay_synthetic.png"
    write_overlay(samples[1], synthetic_root, path, scale=1.0)
    print(f"overlay written to {path}")
    assert path.stat().st_size > 50_000

"""The synthetic nuScenes generator: determinism, table consistency, sensor geometry, CLI behaviour.

Tiny configurations at low resolution; the devkit comparison is in test_synthetic_devkit.py.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from polarbevdet.data.classes import CAMERA_CHANNELS, CATEGORY_TO_DETECTION, TABLE_NAMES
from polarbevdet.synthetic import SyntheticConfig, make_synthetic, parse_resolution
from polarbevdet.synthetic.actors import build_parts
from polarbevdet.synthetic.catalog import CATEGORIES, KINDS, visibility_token
from polarbevdet.synthetic.frames import scene_time, scene_timing
from polarbevdet.synthetic.generate import render_sample
from polarbevdet.synthetic.parts import INSET
from polarbevdet.synthetic.render import ID_GROUND, Renderer
from polarbevdet.synthetic.world import build_scene
from polarbevdet.errors import UserError
from polarbevdet.geometry.transforms import box_corners, make_transform, yaw_from_quat

TINY = SyntheticConfig(seed=3, scenes=2, samples_per_scene=4, objects_per_scene=50, resolution=(320, 180), workers=0)


def load_tables(root: Path, version: str = "v1.0-synth") -> dict[str, list[dict]]:
    return {n: json.loads((root / version / f"{n}.json").read_text()) for n in TABLE_NAMES}


def by_token(records: list[dict]) -> dict[str, dict]:
    return {r["token"]: r for r in records}


def tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def sensor_T(tables: dict, sd: dict) -> np.ndarray:
    """global_T_sensor of a sample_data record from the tables alone."""
    cs = by_token(tables["calibrated_sensor"])[sd["calibrated_sensor_token"]]
    ep = by_token(tables["ego_pose"])[sd["ego_pose_token"]]
    return (make_transform(np.array(ep["rotation"]), np.array(ep["translation"]))
            @ make_transform(np.array(cs["rotation"]), np.array(cs["translation"])))


def points_in_box(points: np.ndarray, ann: dict) -> np.ndarray:
    w, l, h = ann["size"]
    yaw = float(yaw_from_quat(np.array(ann["rotation"])))
    rel = points - np.array(ann["translation"])
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]
    return (np.abs(x) <= l / 2) & (np.abs(y) <= w / 2) & (np.abs(rel[:, 2]) <= h / 2)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, dict, dict]:
    root = tmp_path_factory.mktemp("synth") / "root"
    summary = make_synthetic(root, TINY)
    return root, load_tables(root), summary


# -- determinism and layout ----------------------------------------------------------------------------
def test_same_config_gives_identical_bytes_whatever_the_workers(tmp_path):
    cfg = TINY.with_overrides(scenes=2, samples_per_scene=2, resolution=(160, 90), objects_per_scene=30)
    make_synthetic(tmp_path / "a", cfg)
    make_synthetic(tmp_path / "b", cfg.with_overrides(workers=2))
    a, b = tree_digest(tmp_path / "a"), tree_digest(tmp_path / "b")
    assert a == b and len(a) > 30
    make_synthetic(tmp_path / "c", cfg.with_overrides(seed=4))
    c = tree_digest(tmp_path / "c")
    assert c["v1.0-synth/sample_annotation.json"] != a["v1.0-synth/sample_annotation.json"]


def test_a_finished_pool_is_closed_not_terminated(tmp_path, monkeypatch):
    """The normal path lets the workers leave on close()'s sentinels; terminate() (SIGTERM while a worker may be
    blocked on the task queue's lock) is for errors and Ctrl-C only: it once left the demo waiting forever."""
    import multiprocessing.pool

    calls = []
    real_terminate = multiprocessing.pool.Pool.terminate
    monkeypatch.setattr(multiprocessing.pool.Pool, "terminate",
                        lambda self: (calls.append("terminate"), real_terminate(self))[1])
    cfg = TINY.with_overrides(scenes=2, samples_per_scene=2, resolution=(160, 90), objects_per_scene=30, workers=2)
    make_synthetic(tmp_path / "ok", cfg)
    assert calls == [] and (tmp_path / "ok" / "synthetic.json").is_file()
    import polarbevdet.synthetic.generate as generate

    def fail(*args, **kwargs):
        raise KeyboardInterrupt  # Ctrl-C in the middle of the generation

    monkeypatch.setattr(generate, "_generate", fail)
    with pytest.raises(KeyboardInterrupt):
        make_synthetic(tmp_path / "cut", cfg)
    assert calls == ["terminate"] and not (tmp_path / "cut").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left


def test_layout_and_summary(tiny):
    root, tables, summary = tiny
    assert (root / "synthetic.json").is_file()
    for n in TABLE_NAMES:
        assert (root / "v1.0-synth" / f"{n}.json").is_file()
    assert summary["samples"] == 8 and summary["images"] == 48 and summary["samples_per_second"] > 0
    assert summary["annotations"] == len(tables["sample_annotation"])
    splits = json.loads((root / "v1.0-synth" / "splits.json").read_text())
    names = {s["name"] for s in tables["scene"]}
    assert set(splits["train"]) | set(splits["val"]) == names and not set(splits["train"]) & set(splits["val"])
    assert splits["synth_val"] == splits["val"] and splits["synth_train"] == splits["train"]
    assert all(n.startswith("synth-") for n in names)
    # every detection class appears, and a few non-detection objects too
    cats = by_token(tables["category"])
    inst_cat = {i["token"]: cats[i["category_token"]]["name"] for i in tables["instance"]}
    present = {inst_cat[a["instance_token"]] for a in tables["sample_annotation"]}
    assert {CATEGORY_TO_DETECTION[c] for c in present if c in CATEGORY_TO_DETECTION} == set(
        CATEGORY_TO_DETECTION.values())
    assert present - set(CATEGORY_TO_DETECTION), "no non-detection objects (racks, bins, debris)"


# -- tables ----------------------------------------------------------------------------------------------
def test_every_reference_resolves_and_chains_are_consistent(tiny):
    root, t, _ = tiny
    idx = {n: by_token(t[n]) for n in TABLE_NAMES}
    for n in TABLE_NAMES:
        assert len(idx[n]) == len(t[n]), f"duplicate tokens in {n}"
    assert {c["name"] for c in t["category"]} == {n for n, _ in CATEGORIES}
    assert {v["token"] for v in t["visibility"]} == {"1", "2", "3", "4"}
    for cs in t["calibrated_sensor"]:
        assert cs["sensor_token"] in idx["sensor"]
    map_logs = {tok for m in t["map"] for tok in m["log_tokens"]}
    assert map_logs == set(idx["log"])
    for m in t["map"]:
        assert (root / m["filename"]).is_file()
    for sc in t["scene"]:
        assert sc["log_token"] in idx["log"]
        chain, tok = [], sc["first_sample_token"]
        while tok:
            s = idx["sample"][tok]
            assert s["scene_token"] == sc["token"]
            chain.append(s)
            tok = s["next"]
        assert chain[-1]["token"] == sc["last_sample_token"] and len(chain) == sc["nbr_samples"]
        dts = np.diff([s["timestamp"] for s in chain])
        assert np.all(np.abs(dts - 500_000) < 10_000), dts
        assert all(chain[i]["prev"] == chain[i - 1]["token"] for i in range(1, len(chain)))
    lidar_of = {}
    for sd in t["sample_data"]:
        assert sd["sample_token"] in idx["sample"] and sd["ego_pose_token"] in idx["ego_pose"]
        assert idx["ego_pose"][sd["ego_pose_token"]]["timestamp"] == sd["timestamp"]
        assert (root / sd["filename"]).is_file()
        for link in ("prev", "next"):
            if sd[link]:
                other = idx["sample_data"][sd[link]]
                assert other["calibrated_sensor_token"] == sd["calibrated_sensor_token"]
                assert (other["timestamp"] > sd["timestamp"]) == (link == "next")
        channel = idx["sensor"][idx["calibrated_sensor"][sd["calibrated_sensor_token"]]["sensor_token"]]["channel"]
        if channel == "LIDAR_TOP":
            lidar_of[sd["sample_token"]] = sd
    for sd in t["sample_data"]:  # cameras fire a few ms before the LiDAR, with their own ego pose
        lid = lidar_of[sd["sample_token"]]
        assert idx["sample"][sd["sample_token"]]["timestamp"] == lid["timestamp"]
        if sd is not lid:
            assert -50_000 < sd["timestamp"] - lid["timestamp"] < 0 and sd["ego_pose_token"] != lid["ego_pose_token"]
    for inst in t["instance"]:
        assert inst["category_token"] in idx["category"]
        chain, tok = [], inst["first_annotation_token"]
        while tok:
            a = idx["sample_annotation"][tok]
            assert a["instance_token"] == inst["token"]
            chain.append(a)
            tok = a["next"]
        assert chain[-1]["token"] == inst["last_annotation_token"] and len(chain) == inst["nbr_annotations"]
        times = [idx["sample"][a["sample_token"]]["timestamp"] for a in chain]
        assert times == sorted(times) and len(set(times)) == len(times)
    for a in t["sample_annotation"]:
        assert a["sample_token"] in idx["sample"] and a["visibility_token"] in idx["visibility"]
        assert all(at in idx["attribute"] for at in a["attribute_tokens"]) and len(a["attribute_tokens"]) <= 1
        assert a["num_lidar_pts"] >= 0 and a["num_radar_pts"] >= 0 and min(a["size"]) > 0


def test_attributes_match_class_and_motion(tiny):
    _, t, _ = tiny
    cats, atts = by_token(t["category"]), by_token(t["attribute"])
    inst_cat = {i["token"]: cats[i["category_token"]]["name"] for i in t["instance"]}
    ann = by_token(t["sample_annotation"])
    samples = by_token(t["sample"])
    seen = defaultdict(set)
    for a in t["sample_annotation"]:
        det = CATEGORY_TO_DETECTION.get(inst_cat[a["instance_token"]])
        attr = atts[a["attribute_tokens"][0]]["name"] if a["attribute_tokens"] else ""
        prefix = {"car": "vehicle", "truck": "vehicle", "bus": "vehicle", "trailer": "vehicle",
                  "construction_vehicle": "vehicle", "pedestrian": "pedestrian", "motorcycle": "cycle",
                  "bicycle": "cycle"}.get(det, "")
        assert attr.split(".")[0] == prefix if prefix else attr == "", (det, attr)
        if a["next"]:  # displacement to the next key frame agrees with moving / still attributes
            nxt = ann[a["next"]]
            dt = 1e-6 * (samples[nxt["sample_token"]]["timestamp"] - samples[a["sample_token"]]["timestamp"])
            speed = np.hypot(*(np.array(nxt["translation"][:2]) - a["translation"][:2])) / dt
            seen[attr].add(round(speed, 1))
    assert max(seen["vehicle.moving"]) > 3.0 and max(seen["vehicle.parked"]) < 0.05
    assert max(seen["pedestrian.standing"]) < 0.3 and max(seen["pedestrian.moving"]) > 0.5


# -- sensors ---------------------------------------------------------------------------------------------
def test_lidar_points_inside_boxes_equal_num_lidar_pts(tiny):
    root, t, _ = tiny
    sd_by_sample = {sd["sample_token"]: sd for sd in t["sample_data"] if sd["filename"].endswith(".pcd.bin")}
    anns = defaultdict(list)
    for a in t["sample_annotation"]:
        anns[a["sample_token"]].append(a)
    zero = positive = 0
    for sample_token, sd in sd_by_sample.items():
        pts = np.fromfile(root / sd["filename"], dtype=np.float32).reshape(-1, 5)
        assert pts.shape[0] > 5000 and set(np.unique(pts[:, 4]).astype(int)) <= set(range(32))
        assert 0 <= pts[:, 3].min() and pts[:, 3].max() <= 255
        g = sensor_T(t, sd)
        pg = pts[:, :3].astype(np.float64) @ g[:3, :3].T + g[:3, 3]
        for a in anns[sample_token]:
            n = int(points_in_box(pg, a).sum())
            assert n == a["num_lidar_pts"], (a["token"], n, a["num_lidar_pts"])
            zero += n == 0
            positive += n > 0
    assert positive > 50 and zero > 0


@pytest.fixture(scope="module")
def one_sample():
    world = build_scene(TINY, 0)
    timing = scene_timing(world, TINY.samples_per_scene, TINY.seed)[2]
    renderer = Renderer(world, *TINY.resolution)
    anns, out = render_sample(world, renderer, timing, TINY, None)
    return world, timing, anns, out


def test_lidar_depth_agrees_with_rendered_depth(one_sample):
    """Project the sweep into each camera (the camera's own pose): on static surfaces the LiDAR range and
    the rendered depth agree, so the images and the point cloud show the same world."""
    from polarbevdet.synthetic.frames import global_T_sensor
    from polarbevdet.synthetic.sensors import rig

    world, timing, _, out = one_sample
    sweep, g_lidar = out["sweep"], out["global_T_lidar"]
    static = sweep.owner < 0  # moving objects shift in the few ms between LiDAR and camera
    pg = sweep.points[static, :3].astype(np.float64) @ g_lidar[:3, :3].T + g_lidar[:3, 3]
    errs, behind = [], []
    for ch in CAMERA_CHANNELS:
        g_cam = global_T_sensor(world, timing.camera_us[ch], ch)
        k = rig(world.rig["calib_log"])[ch].scaled_intrinsic(*TINY.resolution)
        pc = (pg - g_cam[:3, 3]) @ g_cam[:3, :3]
        front = pc[:, 2] > 1.0
        uvw = pc[front] @ k.T
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        # integer pixel coordinates are pixel centres: pixel (r, c) covers [c - 0.5, c + 0.5) x [r - 0.5, r + 0.5)
        cols_f, rows_f = np.floor(u + 0.5), np.floor(v + 0.5)
        ok = (cols_f >= 0) & (cols_f < TINY.resolution[0]) & (rows_f >= 0) & (rows_f < TINY.resolution[1])
        rows, cols = rows_f[ok].astype(int), cols_f[ok].astype(int)
        rd, z = out["renders"][ch].depth[rows, cols], pc[front][ok, 2]
        # the camera may see a nearer object (it looks from elsewhere), but never through a LiDAR surface
        behind.append(rd > z * 1.05 + 0.1)
        both_static = out["renders"][ch].ids[rows, cols] < 0
        errs.append(np.abs(rd - z)[both_static] / z[both_static])
    err, behind = np.concatenate(errs), np.concatenate(behind)
    assert err.size > 3000
    assert np.median(err) < 0.005 and np.mean(err < 0.05) > 0.95, (np.median(err), np.mean(err < 0.05))
    assert np.mean(behind) < 0.01, np.mean(behind)


def test_objects_appear_where_their_boxes_project(one_sample, tmp_path):
    """Well-visible boxes project onto pixels of their own object; the JPEG matches the render; and the
    six images make a mosaic written for inspection."""
    from polarbevdet.synthetic.frames import global_T_sensor
    from polarbevdet.synthetic.sensors import rig

    world, timing, anns, out = one_sample
    checked = 0
    for j in np.flatnonzero(np.array(anns.visibility) == "4"):
        w, l, h = anns.size_wlh[j]
        corners = box_corners(anns.translation[j][None], np.array([[l, w, h]]), anns.yaw[j:j + 1])[0]
        for ch in CAMERA_CHANNELS:
            g_cam = global_T_sensor(world, timing.camera_us[ch], ch)
            k = rig(world.rig["calib_log"])[ch].scaled_intrinsic(*TINY.resolution)
            pc = (corners - g_cam[:3, 3]) @ g_cam[:3, :3]
            if (pc[:, 2] < 1.0).any():
                continue
            uv = (pc @ k.T)[:, :2] / pc[:, 2:3]
            x0, y0 = np.floor(uv.min(0)).astype(int)
            x1, y1 = np.ceil(uv.max(0)).astype(int)
            if x0 < 0 or y0 < 0 or x1 > TINY.resolution[0] or y1 > TINY.resolution[1] or (x1 - x0) * (y1 - y0) < 40:
                continue
            region = out["renders"][ch].ids[y0:y1, x0:x1]
            assert np.mean(region == anns.actor[j]) > 0.15, (world.actors[anns.actor[j]].kind, ch)
            checked += 1
    assert checked >= 3
    # colour: cones are orange where they are seen
    for ch in CAMERA_CHANNELS:
        r = out["renders"][ch]
        for i in np.unique(r.ids[r.ids >= 0]):
            if world.actors[i].kind == "traffic_cone" and np.sum(r.ids == i) > 30:
                rgb = r.image[r.ids == i].astype(float)
                assert np.mean((rgb[:, 0] > rgb[:, 2] + 40) | (rgb.min(1) > 150)) > 0.6  # orange or white band
    mosaic = np.concatenate([np.concatenate([out["renders"][c].image for c in CAMERA_CHANNELS[i:i + 3]], 1)
                             for i in (0, 3)], 0)
    Image.fromarray(mosaic).save(tmp_path / "mosaic.png")
    assert mosaic.shape == (2 * TINY.resolution[1], 3 * TINY.resolution[0], 3) and mosaic.std() > 20


def test_jpeg_files_match_the_renders(tiny):
    root, t, _ = tiny
    world = build_scene(TINY, 0)
    timing = scene_timing(world, TINY.samples_per_scene, TINY.seed)[0]
    _, out = render_sample(world, Renderer(world, *TINY.resolution), timing, TINY, None)
    for sd in t["sample_data"]:
        if sd["timestamp"] == timing.camera_us["CAM_FRONT"] and "CAM_FRONT__" in sd["filename"]:
            jpg = np.asarray(Image.open(root / sd["filename"]).convert("RGB")).astype(float)
            assert jpg.shape == (sd["height"], sd["width"], 3)
            assert np.abs(jpg - out["renders"]["CAM_FRONT"].image).mean() < 6.0
            break
    else:
        pytest.fail("CAM_FRONT of the first sample not found")
    # ground pixels are shaded by texture, not flat
    ground = out["renders"]["CAM_FRONT"].ids == ID_GROUND
    assert out["renders"]["CAM_FRONT"].image[ground].std() > 5


# -- world construction ------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", sorted(KINDS))
def test_parts_stay_inside_their_box_without_coplanar_overlaps(kind):
    w, l, h = KINDS[kind].size_mean
    for rider in (False, True):
        parts = build_parts(kind, l, w, h, np.random.default_rng(0), rider=rider, moving=rider)
        lo, hi = parts.center - parts.size / 2, parts.center + parts.size / 2
        half = np.array([l, w, h]) / 2
        assert np.all(hi[:, :2] <= half[:2] - INSET + 1e-9) and np.all(lo[:, :2] >= -half[:2] + INSET - 1e-9)
        assert np.all(hi[:, 2] <= half[2] - INSET + 1e-9) and np.all(lo[:, 2] >= -half[2] - 1e-9)
        for k in range(3):  # same-facing faces in one plane that overlap would z-fight
            for side in ((hi, lo) if k < 2 else (hi,)):
                same = np.abs(side[:, None, k] - side[None, :, k]) < 1e-4
                ov = np.ones_like(same)
                for j in {0, 1, 2} - {k}:
                    ov &= np.minimum(hi[:, None, j], hi[None, :, j]) - np.maximum(lo[:, None, j], lo[None, :, j]) > 1e-4
                assert not np.any(np.triu(same & ov, 1)), (kind, k)


def test_objects_never_overlap_and_move_at_class_speeds():
    world = build_scene(TINY.with_overrides(objects_per_scene=120, samples_per_scene=10), 1, geometry=False)
    sizes = world.actor_sizes
    racks = {a.index for a in world.actors if a.kind == "bicycle_rack"}
    for t in (0.0, 2.3, 4.5):
        x, y, _, yaw = world.actor_poses(t)
        for i in range(len(world.actors)):
            for j in range(i + 1, len(world.actors)):
                if i in racks or j in racks:
                    continue  # bicycles stand inside racks by design
                d = np.hypot(x[i] - x[j], y[i] - y[j])
                if d < 0.5 * (np.hypot(*sizes[i, :2]) + np.hypot(*sizes[j, :2])):
                    ci = box_corners([[x[i], y[i], 0]], [[sizes[i, 1], sizes[i, 0], 1]], [yaw[i]])[0, :4, :2]
                    cj = box_corners([[x[j], y[j], 0]], [[sizes[j, 1], sizes[j, 0], 1]], [yaw[j]])[0, :4, :2]
                    from shapely.geometry import Polygon
                    assert Polygon(ci).intersection(Polygon(cj)).area < 1e-6, (world.actors[i].kind, world.actors[j].kind)
    vx, vy = world.actor_velocities(1.0)
    speed = np.hypot(vx, vy)
    for a, v in zip(world.actors, speed):
        limit = {"pedestrian": 2.0, "child": 2.0, "bicycle": 6.5, "traffic_cone": 0.0, "barrier": 0.0}.get(a.kind, 15.5)
        assert v <= limit + 1e-9, (a.kind, v)


def test_visibility_bins():
    assert [visibility_token(f) for f in (0.0, 0.39, 0.4, 0.59, 0.6, 0.79, 0.8, 1.0)] == list("11223344")


def test_tables_only_keeps_poses_and_timestamps(tmp_path):
    cfg = TINY.with_overrides(scenes=2, samples_per_scene=3, resolution=(160, 90))
    full = make_synthetic(tmp_path / "full", cfg)
    fast = make_synthetic(tmp_path / "fast", cfg.with_overrides(tables_only=True))
    assert full["images"] == 36 and fast["images"] == 0
    assert not (tmp_path / "fast" / "samples").exists()
    for name in ("sample", "sample_data", "ego_pose", "scene", "calibrated_sensor", "log", "map"):
        a = (tmp_path / "full" / "v1.0-synth" / f"{name}.json").read_bytes()
        assert a == (tmp_path / "fast" / "v1.0-synth" / f"{name}.json").read_bytes(), name
    anns = load_tables(tmp_path / "fast")["sample_annotation"]
    assert anns and any(a["num_lidar_pts"] > 0 for a in anns)


def test_world_times_match_tables(tiny):
    """Poses in the tables are the world's ego poses at each record's own timestamp."""
    _, t, _ = tiny
    world = build_scene(TINY, 0, geometry=False)
    timing = scene_timing(world, TINY.samples_per_scene, TINY.seed)
    ep = {e["timestamp"]: e for e in t["ego_pose"]}
    for tim in timing:
        for us in (tim.lidar_us, *tim.camera_us.values()):
            x, y, yaw, _, _ = world.ego_pose(scene_time(world, us))
            e = ep[us]
            assert np.allclose(e["translation"][:2], [x, y], atol=1e-9)
            assert abs(float(yaw_from_quat(np.array(e["rotation"]))) - float(yaw)) < 1e-2


# -- bad input ----------------------------------------------------------------------------------------------
def test_bad_arguments_are_one_line_errors(tmp_path):
    for args in (["--resolution", "12x"], ["--scenes", "0"], ["--seed", "x"], ["--version", "a/b"]):
        proc = subprocess.run([sys.executable, "-m", "polarbevdet_cli.main", "make-synthetic", "--out",
                               str(tmp_path / "o"), *args], capture_output=True, text=True)
        assert proc.returncode == 2, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1 and proc.stderr.startswith("error:"), proc.stderr
        assert not (tmp_path / "o").exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(UserError, match="not written by polarbev"):
        make_synthetic(tmp_path / "mine", TINY)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"
    with pytest.raises(UserError, match="WIDTHxHEIGHT"):
        parse_resolution("800*450")
    assert parse_resolution("800x450") == (800, 450)


def test_failed_generation_leaves_nothing_behind(tmp_path, monkeypatch):
    import polarbevdet.synthetic.generate as gen

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(gen, "keep_seen_tracks", boom)
    with pytest.raises(RuntimeError):
        make_synthetic(tmp_path / "out", TINY.with_overrides(scenes=1, samples_per_scene=1, tables_only=True))
    assert not (tmp_path / "out").exists() and not list(tmp_path.iterdir())

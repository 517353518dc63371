"""scripts/custom_to_nuscenes.py (docs/custom_data.md): own logs -> a dataroot that prepare-data, train and eval take.

The example is made on the fly from data_samples/: five key frames (three of scene synth-0000, two of synth-0002)
as a folder of images, the rig's calibration JSON (data_samples' rig is the real nuScenes one, vehicle n015 of
../shared/nuscenes/camera_calibrations.json, intrinsics scaled to 800 x 450), a poses CSV (the LIDAR_TOP ego pose
of each key frame) and a boxes CSV of every annotation in the ego frame (real categories, tracks, attributes; yaw
on most rows, the quaternion on some). The property that matters: the GT that prepare-data reads back from the
converted dataroot is the CSV's boxes (centre, size, yaw within 1e-6).
"""

from __future__ import annotations

import csv
import hashlib
import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import DATA_SAMPLES, FAST_TRAIN_SET, REPO
from polarbevdet.data.classes import CATEGORY_TO_DETECTION, CLASS_INDEX
from polarbevdet.data.nuscenes.tables import NuScenesTables
from polarbevdet.geometry.transforms import quat_multiply, quat_to_matrix, wrap_angle, yaw_from_quat

SPEC = importlib.util.spec_from_file_location("custom_to_nuscenes", REPO / "scripts" / "custom_to_nuscenes.py")
converter = sys.modules.setdefault(SPEC.name, importlib.util.module_from_spec(SPEC))
SPEC.loader.exec_module(converter)

SCENES = {"synth-0000": 3, "synth-0002": 2}  # scene -> key frames taken
SPLITS = ["--split", "custom_train=synth-0000", "--split", "custom_val=synth-0002"]
QUAT_EVERY = 5  # every 5th box row gives its heading as qw,qx,qy,qz instead of yaw


def make_example(root: Path, *, lidar: bool = True) -> dict[str, Path]:
    """frames/, calib.json, poses.csv, boxes.csv under `root`, from the key frames SCENES of data_samples."""
    t = NuScenesTables(DATA_SAMPLES, "v1.0-synth")
    channel = {cs["token"]: t.follow("calibrated_sensor", cs, "sensor_token", "sensor")["channel"]
               for cs in t.table("calibrated_sensor")}
    key_sd: dict[str, dict[str, dict]] = {}
    for sd in t.table("sample_data"):
        if sd["is_key_frame"]:
            key_sd.setdefault(sd["sample_token"], {})[channel[sd["calibrated_sensor_token"]]] = sd
    anns: dict[str, list[dict]] = {}
    for a in t.table("sample_annotation"):
        anns.setdefault(a["sample_token"], []).append(a)
    cams, calib_done = [], set()
    poses, boxes = [], []
    for scene in t.table("scene"):
        if scene["name"] not in SCENES:
            continue
        tok = scene["first_sample_token"]
        for k in range(SCENES[scene["name"]]):
            sample = t.get("sample", tok)
            fid = f"{scene['name']}-{k:02d}"
            (root / "frames" / fid).mkdir(parents=True)
            for ch, sd in key_sd[tok].items():
                if ch == "LIDAR_TOP" and not lidar:
                    continue
                ext = "pcd.bin" if ch == "LIDAR_TOP" else "jpg"
                shutil.copyfile(DATA_SAMPLES / sd["filename"], root / "frames" / fid / f"{ch}.{ext}")
                if ch not in calib_done:
                    cs = t.get("calibrated_sensor", sd["calibrated_sensor_token"])
                    calib_done.add(ch)
                    cams.append({"channel": ch, "translation": cs["translation"], "rotation_wxyz": cs["rotation"],
                                 "intrinsic": cs["camera_intrinsic"], "image_size": [sd["width"], sd["height"]]})
            pose = t.get("ego_pose", key_sd[tok]["LIDAR_TOP"]["ego_pose_token"])
            poses.append([fid, scene["name"], sample["timestamp"], *pose["translation"], *pose["rotation"]])
            r, q_inv = quat_to_matrix(pose["rotation"]), np.array(pose["rotation"]) * [1, -1, -1, -1]
            for a in anns.get(tok, []):
                inst = t.get("instance", a["instance_token"])
                q_ego = quat_multiply(q_inv, a["rotation"])  # ego_R_box = ego_R_global global_R_box
                quat_row = len(boxes) % QUAT_EVERY == QUAT_EVERY - 1
                heading = ["", *q_ego] if quat_row else [yaw_from_quat(q_ego), "", "", "", ""]
                attr = [t.get("attribute", x)["name"] for x in a["attribute_tokens"]]
                boxes.append([fid, t.get("category", inst["category_token"])["name"],
                              *(r.T @ (np.array(a["translation"]) - pose["translation"])), *a["size"], *heading,
                              inst["token"][:8], attr[0] if attr else ""])
            tok = sample["next"]
    lidar_cal = [c for c in cams if c["channel"] == "LIDAR_TOP"]
    calib = {"vehicle": "n015", "location": "singapore-onenorth",
             "cameras": [{k: v for k, v in c.items()} for c in cams if c["channel"] != "LIDAR_TOP"]}
    if lidar_cal:
        calib["lidar"] = {"translation": lidar_cal[0]["translation"], "rotation_wxyz": lidar_cal[0]["rotation_wxyz"]}
    paths = {"frames": root / "frames", "calibration": root / "calib.json", "poses": root / "poses.csv",
             "boxes": root / "boxes.csv"}
    paths["calibration"].write_text(json.dumps(calib, indent=1))
    write_csv(paths["poses"], converter.POSE_COLUMNS, poses)
    write_csv(paths["boxes"], [*converter.BOX_COLUMNS, "yaw", "qw", "qx", "qy", "qz", "instance_id", "attribute"],
              boxes)
    return paths


def write_csv(path: Path, header, rows) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows([[repr(float(v)) if isinstance(v, (float, np.floating)) else v for v in r] for r in rows])


def convert(paths: dict[str, Path], out: Path, *extra: str) -> int:
    return converter.main(["--frames", str(paths["frames"]), "--calibration", str(paths["calibration"]),
                           "--poses", str(paths["poses"]), "--boxes", str(paths["boxes"]), "--out", str(out),
                           *extra])


def csv_boxes(path: Path) -> dict[str, list[dict]]:
    """frame_id -> its rows of the detection classes (file order), with yaw from the quaternion where given."""
    out: dict[str, list[dict]] = {}
    with open(path) as fh:
        for row in csv.DictReader(fh):
            if row["category"] in CATEGORY_TO_DETECTION:
                q = [float(row[f]) for f in ("qw", "qx", "qy", "qz")] if row["qw"] else None
                row["heading"] = float(yaw_from_quat(q)) if q else float(row["yaw"])
                out.setdefault(row["frame_id"], []).append(row)
    return out


def digest(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def example(tmp_path_factory) -> dict[str, Path]:
    return make_example(tmp_path_factory.mktemp("custom"))


def test_prepare_data_reads_back_the_csv_boxes_then_train_and_eval_run(example, tmp_path, capsys):
    from polarbevdet.data.infofiles.infos import load_infos
    from polarbevdet_cli.main import main

    root = tmp_path / "dataroot"
    assert convert(example, root, *SPLITS) == 0
    assert len(list((root / "samples" / "CAM_FRONT").iterdir())) == 5
    infos = tmp_path / "infos"
    assert main(["prepare-data", "--dataroot", str(root), "--version", "v1.0-custom", "--out", str(infos)]) == 0

    want = csv_boxes(example["boxes"])
    poses = {r["frame_id"]: r for r in csv.DictReader(example["poses"].read_text().splitlines())}
    fid_of = {converter.token("sample", fid): fid for fid in poses}
    n_boxes = 0
    for split, n_samples in (("custom_train", 3), ("custom_val", 2)):
        records = load_infos(infos / f"infos_{split}.npz")
        assert len(records) == n_samples
        for rec in records:
            fid = fid_of[rec.token]
            rows, gt = want.get(fid, []), rec.gt
            assert rec.timestamp == int(poses[fid]["timestamp_us"])
            assert len(gt) == len(rows) > 0
            np.testing.assert_allclose(gt.center_ego, [[float(r[f]) for f in "xyz"] for r in rows], rtol=0, atol=1e-6)
            np.testing.assert_allclose(gt.size_lwh, [[float(r[f]) for f in "lwh"] for r in rows], rtol=0, atol=1e-6)
            assert np.abs(wrap_angle(gt.yaw_ego - [r["heading"] for r in rows])).max() < 1e-6
            assert gt.labels.tolist() == [CLASS_INDEX[CATEGORY_TO_DETECTION[r["category"]]] for r in rows]
            assert gt.attributes == [r["attribute"] for r in rows]
            assert (gt.num_lidar_pts >= 0).all() and gt.num_lidar_pts.sum() > 0  # counted in the copied sweeps
            tracked = np.array([sum(r["instance_id"] == s["instance_id"] for rs in want.values() for s in rs) > 1
                                for r in rows])  # a track of >= 2 frames has a velocity (prev/next linked)
            assert np.isfinite(gt.velocity_ego).all(1).tolist() == tracked.tolist()
            n_boxes += len(gt)
    assert n_boxes == sum(map(len, want.values()))

    run = tmp_path / "run"
    sets = [a for item in FAST_TRAIN_SET for a in ("--set", item)]
    assert main(["train", "--preset", "tiny-polar", "--infos", str(infos), "--split", "custom_train", "--dataroot",
                 str(root), "--run-dir", str(run), "--max-steps", "2", "--batch-size", "2", *sets]) == 0
    report = tmp_path / "report"
    assert main(["eval", "--checkpoint", str(run), "--infos", str(infos), "--dataroot", str(root), "--version",
                 "v1.0-custom", "--split", "custom_val", "--out", str(report)]) == 0
    summary = json.loads((report / "metrics_summary.json").read_text())
    assert 0.0 <= summary["mean_ap"] <= 1.0 and np.isfinite(summary["nd_score"])
    capsys.readouterr()


def test_rerun_is_byte_stable_and_replaces_the_folder(example, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert convert(example, a) == 0 and convert(example, b) == 0
    assert digest(a) == digest(b)
    c = tmp_path / "c"
    assert convert(example, c, "--link") == 0  # the same tables, the sensor files linked
    linked = sorted((c / "samples").rglob("*.*"))
    assert len(linked) == 35 and all(p.is_symlink() for p in linked) and digest(c) == digest(a)
    assert json.loads((a / "v1.0-custom" / "splits.json").read_text()) == {"all": list(SCENES)}
    assert convert(example, a, *SPLITS) == 0  # an earlier output is replaced as a whole
    assert set(json.loads((a / "v1.0-custom" / "splits.json").read_text())) == {"custom_train", "custom_val"}
    before = digest(a)
    assert convert(example, a, "--split", "custom_val=no-such-scene") == 2  # a failed run leaves it untouched
    assert digest(a) == before and not list(tmp_path.glob(".a.*"))


def test_the_script_exits_2_with_one_line(tmp_path):
    import subprocess

    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "custom_to_nuscenes.py"), "--frames", str(tmp_path),
                           "--calibration", str(tmp_path / "calib.json"), "--poses", "p.csv", "--boxes", "b.csv",
                           "--out", str(tmp_path / "out")], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.splitlines() == [
        f"error: --calibration {tmp_path / 'calib.json'}: file not found"], proc.stderr


def perfect_results(paths: dict[str, Path]) -> dict:
    """The CSV's boxes of the detection classes as predictions (score 1), moved to the global frame here."""
    poses = {r["frame_id"]: r for r in csv.DictReader(paths["poses"].read_text().splitlines())}
    results: dict[str, list[dict]] = {converter.token("sample", fid): [] for fid in poses}
    for fid, rows in csv_boxes(paths["boxes"]).items():
        pose = poses[fid]
        q_pose = [float(pose[f]) for f in ("qw", "qx", "qy", "qz")]
        for r in rows:
            q = [float(r[f]) for f in ("qw", "qx", "qy", "qz")] if r["qw"] else [np.cos(r["heading"] / 2), 0, 0,
                                                                                  np.sin(r["heading"] / 2)]
            centre = quat_to_matrix(q_pose) @ [float(r[f]) for f in "xyz"] + [float(pose[f]) for f in "xyz"]
            results[converter.token("sample", fid)].append({
                "sample_token": converter.token("sample", fid), "translation": centre.tolist(),
                "size": [float(r[f]) for f in "wlh"], "rotation": quat_multiply(q_pose, q).tolist(),
                "velocity": [0.0, 0.0], "detection_name": CATEGORY_TO_DETECTION[r["category"]],
                "detection_score": 1.0, "attribute_name": r["attribute"]})
    return {"meta": {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
                     "use_external": False}, "results": results}


def test_without_lidar_every_box_is_kept_and_scores_as_the_csv_says(tmp_path, capsys):
    from polarbevdet.data.infofiles.infos import load_infos
    from polarbevdet.data.loading.dataset import DetectionDataset
    from polarbevdet.model.presets import get_preset
    from polarbevdet_cli.main import main

    paths = make_example(tmp_path / "in", lidar=False)
    root, infos = tmp_path / "dataroot", tmp_path / "infos"
    assert convert(paths, root) == 0
    assert main(["prepare-data", "--dataroot", str(root), "--out", str(infos)]) == 0
    records = load_infos(infos / "infos_all.npz")
    assert len(records) == 5 and all((r.gt.num_lidar_pts == 1).all() for r in records)
    item = DetectionDataset(records, dataroot=root, cfg=get_preset("tiny-polar"), train=True)[0]
    assert item.depth_target is not None and not item.depth_target.any()  # the placeholder sweep projects nowhere

    # the metric's GT path (tables -> global boxes, not the info files): the CSV's boxes score perfectly
    res = tmp_path / "perfect.json"
    res.write_text(json.dumps(perfect_results(paths)))
    assert main(["eval", "--results", str(res), "--dataroot", str(root), "--split", "all", "--out",
                 str(tmp_path / "report")]) == 0
    m = json.loads((tmp_path / "report" / "metrics_summary.json").read_text())
    assert m["mean_ap"] == pytest.approx(1.0, abs=1e-9), m["mean_dist_aps"]
    for err in ("trans_err", "scale_err", "orient_err", "attr_err"):
        assert m["tp_errors"][err] < 1e-6, (err, m["tp_errors"])
    capsys.readouterr()


def _edit(path: Path, line: int, field: str, value: str) -> None:
    rows = list(csv.reader(path.read_text().splitlines()))
    rows[line - 1][rows[0].index(field)] = value
    with open(path, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)


BAD = {
    "missing image": (lambda p: (p["frames"] / "synth-0002-01" / "CAM_BACK.jpg").unlink(),
                      "frames/synth-0002-01/CAM_BACK.jpg: file not found (frame synth-0002-01, channel CAM_BACK)"),
    "negative size": (lambda p: _edit(p["boxes"], 4, "w", "-0.5"),
                      "boxes.csv: line 4: field 'w' = '-0.5': expected a size > 0 (m)"),
    "unknown category": (lambda p: _edit(p["boxes"], 3, "category", "vehicle.spaceship"),
                         "boxes.csv: line 3: field 'category' = 'vehicle.spaceship': expected a nuScenes category"),
    "bad box quaternion": (lambda p: _edit(p["boxes"], QUAT_EVERY + 1, "qw", "3.0"),
                           f"boxes.csv: line {QUAT_EVERY + 1}: fields 'qw,qx,qy,qz' = ["),
    "bad pose quaternion": (lambda p: [_edit(p["poses"], 2, f, "0") for f in ("qw", "qx", "qy", "qz")],
                            "poses.csv: line 2: fields 'qw,qx,qy,qz' = [0.0, 0.0, 0.0, 0.0]: not a unit quaternion"),
    "velocity column": (lambda p: _edit(p["boxes"], 1, "attribute", "vx"),
                        "boxes.csv: line 1: column 'vx': nuScenes stores no velocity"),
    "unknown frame": (lambda p: _edit(p["boxes"], 2, "frame_id", "nope"),
                      "boxes.csv: line 2: field 'frame_id' = 'nope': not a frame of the poses file"),
    "image of another size": (lambda p: shutil.copyfile(DATA_SAMPLES / "maps" / next(
        (DATA_SAMPLES / "maps").iterdir()).name, p["frames"] / "synth-0000-00" / "CAM_FRONT.jpg"),
        "frames/synth-0000-00/CAM_FRONT.jpg: image is 16x16, the calibration of CAM_FRONT says 800x450"),
    "official split name": (lambda p: None, "--split val=synth-0002: 'val' is a predefined nuScenes split"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_naming_the_file_row_and_field(case, tmp_path, capsys):
    paths = make_example(tmp_path / "in", lidar=False)
    spoil, expected = BAD[case]
    spoil(paths)
    out = tmp_path / "dataroot"
    code = convert(paths, out, *(["--split", "val=synth-0002"] if case == "official split name" else []))
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: ") and expected in err[0], err
    assert not out.exists() and not list(tmp_path.glob(".dataroot*"))  # nothing written, no staging left

"""Convert your own camera logs into a nuScenes-format dataroot that `polarbev prepare-data`, `train` and `eval` read.

    python scripts/custom_to_nuscenes.py --frames FRAMES/ --calibration calib.json --poses poses.csv \\
        --boxes boxes.csv --out DATAROOT [--version v1.0-custom] [--split NAME=SCENE,SCENE ...] [--link]

Inputs (reference: docs/custom_data.md; frames and conventions: docs/conventions.md):
- `FRAMES/<frame_id>/<CHANNEL>.jpg`: one image per camera of the calibration and per frame;
  `FRAMES/<frame_id>/LIDAR_TOP.pcd.bin` too when the calibration has a `lidar` (nuScenes sweep format: float32
  x, y, z, intensity, ring per point, in the LiDAR frame).
- `calib.json`: `{"vehicle": str, "location": str, "cameras": [{"channel", "intrinsic" (3x3 pixels),
  "image_size" [width, height], "translation" [m], "rotation_wxyz"}], "lidar": {"translation", "rotation_wxyz"}}`;
  translation and rotation map the sensor frame into the ego frame (ego_T_sensor); `vehicle`, `location` and
  `lidar` are optional.
- `poses.csv`: `frame_id,scene,timestamp_us,x,y,z,qw,qx,qy,qz`: the ego pose in the global frame (global_T_ego) at
  the frame's time; every sensor of a frame shares that time and pose.
- `boxes.csv`: `frame_id,category,x,y,z,w,l,h,yaw` (or `qw,qx,qy,qz` instead of `yaw`), optional `instance_id`,
  `attribute`: the box centre and heading **in the ego frame of its frame**, size w, l, h in metres (the
  nuScenes `size` order); `category` a nuScenes category name or one of the 10 detection class names.

Output (replaced as a whole, written in a staging folder beside it): `DATAROOT/<version>/` with the 13 tables
and `splits.json`, `samples/<CHANNEL>/<frame_id>.jpg` (copies, or symbolic links with --link),
`samples/LIDAR_TOP/<frame_id>.pcd.bin`, `maps/` (a placeholder the devkit needs). Tokens are uuid5 digests of
the records' keys, so the same inputs give the same bytes. Bad input is one line `error: FILE: line N: field
'F' ...` on stderr, exit status 2, nothing written.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import shutil
import sys
import uuid
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from polarbevdet.data.classes import ATTRIBUTES, CATEGORY_TO_DETECTION, DETECTION_CLASSES, LIDAR_CHANNEL, TABLE_NAMES
from polarbevdet.data.loading.sensor_io import read_lidar_points
from polarbevdet.data.nuscenes.splits import OFFICIAL_SPLIT_VERSION_SUFFIX, check_split_name
from polarbevdet.errors import UserError
from polarbevdet.geometry.transforms import (make_transform, quat_from_yaw, quat_multiply, quat_to_matrix,
                                             transform_points, yaw_from_quat)
from polarbevdet.synthetic.catalog import ATTRIBUTE_DESCRIPTIONS, CATEGORIES, VISIBILITY_LEVELS
from polarbevdet.synthetic.frames import count_points_in_boxes
from polarbevdet.synthetic.writer import MAP_PLACEHOLDER_PNG, encode_records, wrap_chunks
from polarbevdet.utils import strict_json
from polarbevdet.utils.outdir import MARKER, OutputFolder

NAMESPACE = uuid.uuid5(uuid.NAMESPACE_URL, "polarbevdet/scripts/custom_to_nuscenes")
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")  # frame ids and channels become file names
CATEGORY_NAMES = [name for name, _ in CATEGORIES]
# A detection class name given as `category` -> the first nuScenes category that maps to it (car -> vehicle.car).
CLASS_CATEGORY = {cls: next(c for c, d in CATEGORY_TO_DETECTION.items() if d == cls) for cls in DETECTION_CLASSES}
POSE_COLUMNS = ("frame_id", "scene", "timestamp_us", "x", "y", "z", "qw", "qx", "qy", "qz")
BOX_COLUMNS = ("frame_id", "category", "x", "y", "z", "w", "l", "h")
BOX_OPTIONAL = ("yaw", "qw", "qx", "qy", "qz", "instance_id", "attribute")
NO_LIDAR_SWEEP = np.full((1, 5), np.nan, dtype=np.float32).tobytes()  # one point that projects nowhere


def token(*key: object) -> str:
    """32 lowercase hex digits (as nuScenes tokens), a uuid5 digest of the record's key."""
    return uuid.uuid5(NAMESPACE, "|".join(map(str, key))).hex


# ------------------------------------------------------------------------------------------------- inputs
@dataclass
class Sensor:
    channel: str
    translation: list[float]  # ego_T_sensor
    rotation: list[float]  # w, x, y, z
    intrinsic: list[list[float]]  # [] for the LiDAR
    width: int = 0
    height: int = 0

    @property
    def is_camera(self) -> bool:
        return self.channel != LIDAR_CHANNEL


@dataclass
class Frame:
    frame_id: str
    scene: str
    timestamp: int  # µs
    translation: list[float]  # global_T_ego
    rotation: list[float]


@dataclass
class Box:
    line: int
    frame_id: str
    category: str  # nuScenes category name
    center: np.ndarray  # 3, ego frame of the frame
    size_wlh: list[float]
    rotation: np.ndarray  # 4, w, x, y, z in the ego frame
    instance: tuple  # key of the instance (per scene)
    attribute: str


def unit_quaternion(values: list[float], where: str) -> list[float]:
    """`values` normalised; a norm more than 1e-3 away from 1 is bad input (not a rotation)."""
    norm = math.sqrt(sum(v * v for v in values))
    if abs(norm - 1.0) > 1e-3:
        raise UserError(f"{where} = {values}: not a unit quaternion (w, x, y, z; norm {norm:.6g})")
    return [v / norm for v in values]


def numbers(value: object, n: int, where: str) -> list[float]:
    ok = isinstance(value, list) and len(value) == n and all(
        type(v) in (int, float) and math.isfinite(v) for v in value)
    if not ok:
        raise UserError(f"{where} = {value!r}: expected {n} finite numbers")
    return [float(v) for v in value]


def read_calibration(path: Path) -> tuple[list[Sensor], dict[str, str]]:
    """The sensors of `calib.json` (cameras in file order, then LIDAR_TOP) and {vehicle, location}."""
    doc = strict_json.load(path, what="calibration file")
    if not isinstance(doc, dict) or not isinstance(doc.get("cameras"), list) or not doc["cameras"]:
        raise UserError(f"{path}: expected an object with a non-empty list 'cameras'")
    sensors = []
    for i, cam in enumerate(doc["cameras"]):
        where = f"{path}: cameras[{i}]"
        if not isinstance(cam, dict):
            raise UserError(f"{where}: expected an object")
        channel = cam.get("channel")
        if not isinstance(channel, str) or not NAME_RE.match(channel) or channel == LIDAR_CHANNEL:
            raise UserError(f"{where} field 'channel' = {channel!r}: expected a camera name such as CAM_FRONT")
        if any(s.channel == channel for s in sensors):
            raise UserError(f"{where} field 'channel': {channel} appears twice")
        rows = cam.get("intrinsic")
        if not (isinstance(rows, list) and len(rows) == 3):
            raise UserError(f"{where} field 'intrinsic' = {rows!r}: expected a 3x3 matrix (pixels)")
        k = [numbers(row, 3, f"{where} field 'intrinsic'[{j}]") for j, row in enumerate(rows)]
        if k[0][0] <= 0 or k[1][1] <= 0 or k[2] != [0.0, 0.0, 1.0]:
            raise UserError(f"{where} field 'intrinsic' = {k}: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
        size = cam.get("image_size")
        if not (isinstance(size, list) and len(size) == 2 and all(type(v) is int and v > 0 for v in size)):
            raise UserError(f"{where} field 'image_size' = {size!r}: expected [width, height] in pixels")
        sensors.append(Sensor(channel, numbers(cam.get("translation"), 3, f"{where} field 'translation'"),
                              unit_quaternion(numbers(cam.get("rotation_wxyz"), 4, f"{where} field 'rotation_wxyz'"),
                                              f"{where} field 'rotation_wxyz'"), k, size[0], size[1]))
    lidar = doc.get("lidar")
    if lidar is not None:
        where = f"{path}: lidar"
        if not isinstance(lidar, dict):
            raise UserError(f"{where}: expected an object with 'translation' and 'rotation_wxyz'")
        sensors.append(Sensor(LIDAR_CHANNEL, numbers(lidar.get("translation"), 3, f"{where} field 'translation'"),
                              unit_quaternion(numbers(lidar.get("rotation_wxyz"), 4, f"{where} field 'rotation_wxyz'"),
                                              f"{where} field 'rotation_wxyz'"), []))
    names = {k: doc.get(k, "custom") for k in ("vehicle", "location")}
    for k, v in names.items():
        if not isinstance(v, str) or not v:
            raise UserError(f"{path}: field '{k}' = {v!r}: expected a non-empty string")
    return sensors, names


def read_csv(path: Path, required: tuple[str, ...], optional: tuple[str, ...]) -> list[tuple[int, dict[str, str]]]:
    """(line number, {column: text}) of every row; missing or unknown columns are one-line errors."""
    with open(path, newline="", encoding="utf-8-sig") as fh:  # -sig: a spreadsheet's byte-order mark
        reader = csv.DictReader(fh, skipinitialspace=True)
        header = [c.strip() for c in reader.fieldnames or []]
        missing = [c for c in required if c not in header]
        if missing:
            raise UserError(f"{path}: line 1: missing column(s) {', '.join(missing)} (need {','.join(required)})")
        for c in header:
            if c in ("vx", "vy"):
                raise UserError(f"{path}: line 1: column '{c}': nuScenes stores no velocity; it is derived from "
                                "each track (instance_id) and the frames' timestamps")
            if c not in required and c not in optional:
                raise UserError(f"{path}: line 1: unknown column '{c}' (known: {', '.join(required + optional)})")
        reader.fieldnames = header
        rows = []
        for row in reader:
            if None in row or any(v is None for v in row.values()):
                raise UserError(f"{path}: line {reader.line_num}: expected {len(header)} fields")
            rows.append((reader.line_num, {k: v.strip() for k, v in row.items()}))
    return rows


def number(path: Path, line: int, row: dict[str, str], field: str) -> float:
    try:
        value = float(row[field])
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise UserError(f"{path}: line {line}: field '{field}' = {row[field]!r}: expected a finite number")
    return value


def read_poses(path: Path) -> dict[str, Frame]:
    frames: dict[str, Frame] = {}
    for line, row in read_csv(path, POSE_COLUMNS, ()):
        fid = row["frame_id"]
        if not NAME_RE.match(fid):
            raise UserError(f"{path}: line {line}: field 'frame_id' = {fid!r}: expected letters, digits, '_', '-', '.'")
        if fid in frames:
            raise UserError(f"{path}: line {line}: field 'frame_id' = {fid!r}: appears twice")
        if not row["scene"] or "," in row["scene"]:
            raise UserError(f"{path}: line {line}: field 'scene' = {row['scene']!r}: expected a name without ','")
        if not re.fullmatch(r"[0-9]+", row["timestamp_us"]):
            raise UserError(f"{path}: line {line}: field 'timestamp_us' = {row['timestamp_us']!r}: expected "
                            "microseconds (a non-negative integer)")
        q = unit_quaternion([number(path, line, row, f) for f in ("qw", "qx", "qy", "qz")],
                            f"{path}: line {line}: fields 'qw,qx,qy,qz'")
        frames[fid] = Frame(fid, row["scene"], int(row["timestamp_us"]),
                            [number(path, line, row, f) for f in "xyz"], q)
    if not frames:
        raise UserError(f"{path}: no frame")
    return frames


def scenes_of(frames: dict[str, Frame], path: Path) -> dict[str, list[Frame]]:
    """scene -> its frames in time order (scenes in order of first appearance); equal timestamps are errors."""
    scenes: dict[str, list[Frame]] = {}
    for f in frames.values():
        scenes.setdefault(f.scene, []).append(f)
    for name, fs in scenes.items():
        fs.sort(key=lambda f: f.timestamp)
        for a, b in zip(fs, fs[1:]):
            if a.timestamp == b.timestamp:
                raise UserError(f"{path}: frames {a.frame_id} and {b.frame_id} of scene {name} have the same "
                                f"timestamp_us {a.timestamp}")
    return scenes


def category_of(path: Path, line: int, text: str) -> str:
    if text in CATEGORY_NAMES:
        return text
    if text in CLASS_CATEGORY:
        return CLASS_CATEGORY[text]
    raise UserError(f"{path}: line {line}: field 'category' = {text!r}: expected a nuScenes category name "
                    f"(vehicle.car, human.pedestrian.adult, ...) or one of {', '.join(DETECTION_CLASSES)}")


def read_boxes(path: Path, frames: dict[str, Frame]) -> list[Box]:
    boxes: list[Box] = []
    seen: dict[tuple, str] = {}  # (scene, instance_id) -> category
    taken: set[tuple] = set()  # (frame_id, instance)
    for line, row in read_csv(path, BOX_COLUMNS, BOX_OPTIONAL):
        fid = row["frame_id"]
        if fid not in frames:
            raise UserError(f"{path}: line {line}: field 'frame_id' = {fid!r}: not a frame of the poses file")
        category = category_of(path, line, row["category"])
        center = np.array([number(path, line, row, f) for f in "xyz"])
        size = [number(path, line, row, f) for f in "wlh"]
        for f, v in zip("wlh", size):
            if v <= 0:
                raise UserError(f"{path}: line {line}: field '{f}' = {row[f]!r}: expected a size > 0 (m)")
        quat = [row.get(f, "") for f in ("qw", "qx", "qy", "qz")]
        if row.get("yaw", "") != "" and not any(quat):
            rotation = quat_from_yaw(number(path, line, row, "yaw"))
        elif row.get("yaw", "") == "" and all(quat):
            rotation = np.array(unit_quaternion([number(path, line, row, f) for f in ("qw", "qx", "qy", "qz")],
                                                f"{path}: line {line}: fields 'qw,qx,qy,qz'"))
        else:
            raise UserError(f"{path}: line {line}: give the heading as field 'yaw' (rad) or as fields "
                            "'qw,qx,qy,qz', one of the two")
        attribute = row.get("attribute", "")
        if attribute and attribute not in ATTRIBUTES:
            raise UserError(f"{path}: line {line}: field 'attribute' = {attribute!r}: expected one of "
                            f"{', '.join(ATTRIBUTES)} or empty")
        iid = row.get("instance_id", "")
        scene = frames[fid].scene
        instance = (scene, iid) if iid else ("row", line)
        if iid:
            if seen.setdefault(instance, category) != category:
                raise UserError(f"{path}: line {line}: field 'category' = {row['category']!r}: instance_id {iid} "
                                f"of scene {scene} was {seen[instance]} before")
            if (fid, instance) in taken:
                raise UserError(f"{path}: line {line}: field 'instance_id' = {iid!r}: appears twice in frame {fid}")
            taken.add((fid, instance))
        boxes.append(Box(line, fid, category, center, size, rotation, instance, attribute))
    return boxes


def check_sensor_files(root: Path, frames: dict[str, Frame], sensors: list[Sensor]) -> dict[tuple[str, str], Path]:
    """(frame_id, channel) -> source file; every image must exist with the calibrated size."""
    from PIL import Image

    files = {}
    for fid in frames:
        for s in sensors:
            src = root / fid / (f"{s.channel}.jpg" if s.is_camera else f"{LIDAR_CHANNEL}.pcd.bin")
            if not src.is_file():
                raise UserError(f"{src}: file not found (frame {fid}, channel {s.channel})")
            if s.is_camera:
                try:
                    with Image.open(src) as im:
                        size = im.size
                except OSError as exc:
                    raise UserError(f"{src}: not a readable image ({exc})") from None
                if size != (s.width, s.height):
                    raise UserError(f"{src}: image is {size[0]}x{size[1]}, the calibration of {s.channel} says "
                                    f"{s.width}x{s.height}")
            files[(fid, s.channel)] = src
    extra = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name not in frames)
    if extra:
        raise UserError(f"{root}: folder(s) {', '.join(extra[:3])} have no row in the poses file")
    return files


# ------------------------------------------------------------------------------------------------- tables
def build_tables(sensors: list[Sensor], names: dict[str, str], scenes: dict[str, list[Frame]], boxes: list[Box],
                 points: dict[str, np.ndarray] | None, log_name: str) -> dict[str, list[dict]]:
    """The 13 tables (module docstring). `points`: frame_id -> its sweep in the ego frame (N, 3), or None."""
    t: dict[str, list[dict]] = {name: [] for name in TABLE_NAMES}
    t["category"] = [{"token": token("category", n), "name": n, "description": d} for n, d in CATEGORIES]
    t["attribute"] = [{"token": token("attribute", n), "name": n, "description": ATTRIBUTE_DESCRIPTIONS[n]}
                      for n in ATTRIBUTES]
    t["visibility"] = [{"token": tok, "level": lvl, "description": f"visibility between {lo:.0%} and {min(hi, 1):.0%}"}
                       for tok, lvl, lo, hi in VISIBILITY_LEVELS]
    if not any(s.channel == LIDAR_CHANNEL for s in sensors):  # every sample needs a LIDAR_TOP record
        sensors = [*sensors, Sensor(LIDAR_CHANNEL, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [])]
    for s in sensors:
        t["sensor"].append({"token": token("sensor", s.channel), "channel": s.channel,
                            "modality": "camera" if s.is_camera else "lidar"})
        t["calibrated_sensor"].append({"token": token("calibrated_sensor", s.channel),
                                       "sensor_token": token("sensor", s.channel), "translation": s.translation,
                                       "rotation": s.rotation, "camera_intrinsic": s.intrinsic})
    first = min(f.timestamp for fs in scenes.values() for f in fs)
    log = token("log", log_name)
    t["log"] = [{"token": log, "logfile": log_name, "vehicle": names["vehicle"], "location": names["location"],
                 "date_captured": datetime.fromtimestamp(first * 1e-6, tz=timezone.utc).date().isoformat()}]
    t["map"] = [{"token": token("map"), "category": "semantic_prior", "filename": f"maps/{token('map')}.png",
                 "log_tokens": [log]}]
    for name, fs in scenes.items():
        sample = [token("sample", f.frame_id) for f in fs]
        t["scene"].append({"token": token("scene", name), "log_token": log, "nbr_samples": len(fs),
                           "first_sample_token": sample[0], "last_sample_token": sample[-1], "name": name,
                           "description": f"converted by scripts/custom_to_nuscenes.py from {log_name}"})
        for k, f in enumerate(fs):
            t["sample"].append({"token": sample[k], "timestamp": f.timestamp, "prev": sample[k - 1] if k else "",
                                "next": sample[k + 1] if k + 1 < len(fs) else "", "scene_token": token("scene", name)})
        for s in sensors:
            sd = [token("sample_data", f.frame_id, s.channel) for f in fs]
            for k, f in enumerate(fs):  # one ego pose per sample_data, sharing its token (as nuScenes)
                t["ego_pose"].append({"token": sd[k], "timestamp": f.timestamp, "rotation": f.rotation,
                                      "translation": f.translation})
                t["sample_data"].append({
                    "token": sd[k], "sample_token": sample[k], "ego_pose_token": sd[k],
                    "calibrated_sensor_token": token("calibrated_sensor", s.channel), "timestamp": f.timestamp,
                    "fileformat": "jpg" if s.is_camera else "pcd", "is_key_frame": True,
                    "height": s.height, "width": s.width, "filename": sensor_filename(f.frame_id, s.channel),
                    "prev": sd[k - 1] if k else "", "next": sd[k + 1] if k + 1 < len(fs) else ""})
    annotation_tables(t, scenes, boxes, points)
    return t


def sensor_filename(frame_id: str, channel: str) -> str:
    return f"samples/{channel}/{frame_id}.{'pcd.bin' if channel == LIDAR_CHANNEL else 'jpg'}"


def annotation_tables(t: dict[str, list[dict]], scenes: dict[str, list[Frame]], boxes: list[Box],
                points: dict[str, np.ndarray] | None) -> None:
    """Tables sample_annotation and instance: boxes to the global frame, tracks linked by prev/next."""
    order = {f.frame_id: (i, k) for i, fs in enumerate(scenes.values()) for k, f in enumerate(fs)}
    frame = {f.frame_id: f for fs in scenes.values() for f in fs}
    boxes = sorted(boxes, key=lambda b: (order[b.frame_id], b.line))  # frame order, then file order
    tracks: dict[tuple, list[dict]] = {}
    for b in boxes:
        f = frame[b.frame_id]
        r_ego = quat_to_matrix(f.rotation)  # global_R_ego
        n_lidar = 1  # no LiDAR: unknown, and 1 keeps the box (0 drops it from training and from the metric)
        if points is not None:
            n_lidar = int(count_points_in_boxes(points[b.frame_id], b.center[None], np.array([b.size_wlh]),
                                                np.array([yaw_from_quat(b.rotation)]))[0])
        rec = {"token": token("sample_annotation", b.frame_id, *b.instance),
               "sample_token": token("sample", f.frame_id), "instance_token": token("instance", *b.instance),
               "visibility_token": "", "attribute_tokens": [token("attribute", b.attribute)] if b.attribute else [],
               "translation": (r_ego @ b.center + f.translation).tolist(), "size": b.size_wlh,
               "rotation": quat_multiply(f.rotation, b.rotation).tolist(), "prev": "", "next": "",
               "num_lidar_pts": n_lidar, "num_radar_pts": 0}
        tracks.setdefault(b.instance, []).append(rec)
        t["sample_annotation"].append(rec)
    category = {b.instance: b.category for b in boxes}
    for key, recs in tracks.items():
        for a, b in zip(recs, recs[1:]):
            a["next"], b["prev"] = b["token"], a["token"]
        t["instance"].append({"token": token("instance", *key), "category_token": token("category", category[key]),
                              "nbr_annotations": len(recs), "first_annotation_token": recs[0]["token"],
                              "last_annotation_token": recs[-1]["token"]})


# ------------------------------------------------------------------------------------------------- output
def parse_splits(specs: list[str], scenes: dict[str, list[Frame]]) -> dict[str, list[str]]:
    """`NAME=SCENE,SCENE` options -> splits.json; none -> {"all": every scene}."""
    if not specs:
        return {"all": list(scenes)}
    out: dict[str, list[str]] = {}
    for spec in specs:
        name, _, listed = spec.partition("=")
        check_split_name(name, f"--split {spec}")
        if name in OFFICIAL_SPLIT_VERSION_SUFFIX:
            raise UserError(f"--split {spec}: {name!r} is a predefined nuScenes split, which `polarbev eval` checks "
                            "against the official versions; choose another name, e.g. custom_" + name)
        wanted = [s.strip() for s in listed.split(",") if s.strip()]
        unknown = [s for s in wanted if s not in scenes]
        if not wanted or unknown or name in out:
            why = "is given twice" if name in out else f"names scene(s) {', '.join(unknown)} that the poses file " \
                  "lacks" if unknown else "lists no scene (expected NAME=SCENE,SCENE)"
            raise UserError(f"--split {spec}: {why}")
        out[name] = wanted
    return out


def write_dataroot(tmp: Path, version: str, tables: dict[str, list[dict]], splits: dict[str, list[str]],
                   files: dict[tuple[str, str], Path], link: bool, no_lidar: list[str]) -> None:
    vdir = tmp / version
    vdir.mkdir()
    for name, records in tables.items():
        (vdir / f"{name}.json").write_text(wrap_chunks([encode_records(records)]), encoding="utf-8")
    (vdir / "splits.json").write_text(json.dumps(splits, indent=1) + "\n", encoding="utf-8")
    (tmp / "maps").mkdir()
    (tmp / tables["map"][0]["filename"]).write_bytes(MAP_PLACEHOLDER_PNG)
    for (fid, channel), src in files.items():
        dst = tmp / sensor_filename(fid, channel)
        dst.parent.mkdir(parents=True, exist_ok=True)
        if link:
            os.symlink(src.resolve(), dst)
        else:
            shutil.copyfile(src, dst)
    for fid in no_lidar:  # the loaders read a sweep for every sample (depth targets): one point, never projected
        dst = tmp / sensor_filename(fid, LIDAR_CHANNEL)
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(NO_LIDAR_SWEEP)
    listed = sorted(p.relative_to(tmp).as_posix() for p in tmp.rglob("*") if not p.is_dir())
    # the marker that lets a re-run replace this folder; deterministic (no time), so re-runs are byte-stable
    (tmp / MARKER).write_text(json.dumps({"command": "scripts/custom_to_nuscenes.py", "files": listed}, indent=1)
                              + "\n", encoding="utf-8")


def convert(*, frames_dir: Path, calibration: Path, poses: Path, boxes: Path, out: Path, version: str,
            splits: list[str], link: bool = False) -> dict[str, int]:
    """Check every input, then write the dataroot (module docstring); returns counts for the summary line."""
    if not version or not NAME_RE.match(version):
        raise UserError(f"--version {version!r}: expected a folder name such as v1.0-custom")
    for p, opt in ((frames_dir, "--frames"), (calibration, "--calibration"), (poses, "--poses"), (boxes, "--boxes")):
        if not (p.is_dir() if opt == "--frames" else p.is_file()):
            raise UserError(f"{opt} {p}: {'folder' if opt == '--frames' else 'file'} not found")
    folder = OutputFolder(out, command="custom_to_nuscenes", inputs=[frames_dir, calibration, poses, boxes],
                          marker=False)
    sensors, names = read_calibration(calibration)
    frames = read_poses(poses)
    scenes = scenes_of(frames, poses)
    split_map = parse_splits(splits, scenes)
    box_list = read_boxes(boxes, frames)
    files = check_sensor_files(frames_dir, frames, sensors)
    lidar = next((s for s in sensors if s.channel == LIDAR_CHANNEL), None)
    points = None
    if lidar is not None:
        ego_T_lidar = make_transform(quat_to_matrix(lidar.rotation), lidar.translation)
        points = {fid: transform_points(ego_T_lidar, read_lidar_points(files[(fid, LIDAR_CHANNEL)])[:, :3])
                  for fid in frames}
    tables = build_tables(sensors, names, scenes, box_list, points, log_name=f"{names['vehicle']}-{version}")
    with folder as tmp:
        write_dataroot(tmp, version, tables, split_map, files, link, [] if lidar else list(frames))
    return {"scenes": len(scenes), "samples": len(frames), "annotations": len(box_list),
            "cameras": sum(s.is_camera for s in sensors)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", required=True, type=Path, help="folder of <frame_id>/<CHANNEL>.jpg")
    ap.add_argument("--calibration", required=True, type=Path, help="calibration JSON (cameras, optional lidar)")
    ap.add_argument("--poses", required=True, type=Path, help="CSV " + ",".join(POSE_COLUMNS))
    ap.add_argument("--boxes", required=True, type=Path, help="CSV " + ",".join(BOX_COLUMNS) + ",yaw|qw,qx,qy,qz"
                                                                 "[,instance_id][,attribute] (ego frame)")
    ap.add_argument("--out", required=True, type=Path, help="the dataroot to write (new, or replaced as a whole)")
    ap.add_argument("--version", default="v1.0-custom", help="version folder name (default v1.0-custom)")
    ap.add_argument("--split", action="append", default=[], metavar="NAME=SCENE,SCENE",
                    help="a split of <version>/splits.json (repeatable; default: 'all' = every scene)")
    ap.add_argument("--link", action="store_true", help="symbolic links to the sensor files instead of copies")
    args = ap.parse_args(argv)
    try:
        n = convert(frames_dir=args.frames, calibration=args.calibration, poses=args.poses, boxes=args.boxes,
                    out=args.out, version=args.version, splits=args.split, link=args.link)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    print(f"wrote {args.out} ({args.version}): {n['scenes']} scene(s), {n['samples']} samples x {n['cameras']} "
          f"cameras, {n['annotations']} boxes; next: polarbev prepare-data --dataroot {args.out} --version "
          f"{args.version} --out INFOS")
    return 0


if __name__ == "__main__":
    sys.exit(main())

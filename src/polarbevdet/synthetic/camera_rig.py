"""Camera rigs of the generator (`make-synthetic --rig NAME|FILE.json`): which cameras, where, with which lens.

A rig file (JSON, `"format": "polarbevdet-rig"`) holds one or more vehicles; scenes of log i use vehicle
i mod (number of vehicles), as the nuScenes rig alternates its two cars. Every vehicle has the same camera
channels in the same order (the order of table sensor and of the image folders):

    {"format": "polarbevdet-rig", "name": "front3", "description": "...", "source": "where the numbers come from",
     "resolution": [800, 450],              # default render size of the first camera (others scaled alike)
     "vehicles": [{"name": "n015",          # the vehicle of the logs (log names, table log)
                   "cameras": [{"channel": "CAM_FRONT",
                                "image_size": [1600, 900],                 # full size, pixels (width, height)
                                "intrinsic": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],   # or {"fx", "fy", "cx", "cy"}
                                "translation": [x, y, z],                  # ego_T_cam, metres (ego: x forward)
                                "rotation": [w, x, y, z],                  # ego_T_cam (camera: x right, z forward)
                                "time_offset_us": -35491}, ...],           # optional: camera minus LiDAR time
                   "lidar": {"translation": [...], "rotation": [...]}}]}   # optional: LIDAR_TOP (default nuScenes')

Instead of "vehicles", a single vehicle may be given as top-level "cameras" (+ "lidar", "vehicle" for its
name, default the rig's name). Intrinsics are those of the full-size image; rendered images are scaled per axis by
`resolution / image_size of the first camera` (the rule of an image resize, `K' = diag(sx, sy, 1) K`), each image
to its own rounded size. Without a time offset a camera fires when the spinning LiDAR (20 Hz) sweeps its
direction, at the phase measured on nuScenes (`default_time_offset_us`). Every problem in a file is a one-line
`UserError` naming the file and the field (`cameras[2].rotation`).

Bundled rigs (package data `synthetic/rigs/*.json`, each says where its numbers come from): `nuscenes` (the
default: the two nuScenes vehicles, bit for bit the calibrations of `resources/camera_calibrations.json`),
`waymo5` (a Waymo-like five-camera front/side rig) and `front3` (the three front cameras of the nuScenes rig).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from polarbevdet.data.classes import LIDAR_CHANNEL
from polarbevdet.errors import UserError
from polarbevdet.synthetic.sensors import SensorCalib
from polarbevdet.utils import strict_json

RIG_FORMAT = "polarbevdet-rig"
BUNDLED_RIGS: tuple[str, ...] = ("nuscenes", "waymo5", "front3")
DEFAULT_RIG = "nuscenes"
MAX_CAMERAS = 32
LIDAR_PERIOD_US = 50_000  # a 20 Hz spinning LiDAR
FRONT_OFFSET_US = -35_491  # nuScenes: CAM_FRONT fires 35.5 ms before the LIDAR_TOP key-frame timestamp
_CHANNEL = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
_TOP_KEYS = {"format", "name", "description", "source", "resolution", "vehicles", "cameras", "lidar", "vehicle"}
_VEHICLE_KEYS = {"name", "calib_log", "cameras", "lidar"}
_CAMERA_KEYS = {"channel", "image_size", "intrinsic", "translation", "rotation", "time_offset_us"}


@dataclass(frozen=True)
class VehicleRig:
    """The calibrated sensors of one vehicle: its cameras in slot order and its LIDAR_TOP."""

    name: str
    cameras: tuple[SensorCalib, ...]
    lidar: SensorCalib
    calib_log: str | None = None  # the real nuScenes log the calibrations come from, if any

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(c.channel for c in self.cameras)

    @property
    def sensors(self) -> dict[str, SensorCalib]:
        """channel -> calibration, the cameras then LIDAR_TOP."""
        return {**{c.channel: c for c in self.cameras}, LIDAR_CHANNEL: self.lidar}

    def __getitem__(self, channel: str) -> SensorCalib:
        return self.sensors[channel]

    def image_sizes(self, resolution: tuple[int, int]) -> dict[str, tuple[int, int]]:
        """channel -> (width, height) rendered when the first camera is rendered at `resolution`: every image
        scaled by the same factors per axis, rounded to whole pixels (at least 1)."""
        ref_w, ref_h = self.cameras[0].image_size
        w, h = resolution
        return {c.channel: (max(1, int(math.floor(c.image_size[0] * w / ref_w + 0.5))),
                            max(1, int(math.floor(c.image_size[1] * h / ref_h + 0.5)))) for c in self.cameras}


@dataclass(frozen=True)
class CameraRig:
    """A rig: one or more vehicles with the same camera channels, a default render size, where it comes from."""

    name: str
    description: str
    source: str
    resolution: tuple[int, int]  # default (width, height) of the first camera's rendered image
    vehicles: tuple[VehicleRig, ...]
    path: str | None = None  # the file it was read from (None: bundled)

    @property
    def channels(self) -> tuple[str, ...]:
        return self.vehicles[0].channels

    def vehicle(self, log_index: int) -> VehicleRig:
        """The vehicle of the scenes of log `log_index`."""
        return self.vehicles[log_index % len(self.vehicles)]

    def image_sizes(self, resolution: tuple[int, int]) -> dict[str, tuple[int, int]]:
        """channel -> (width, height) rendered when the first camera is rendered at `resolution` (the same for
        every vehicle: they share the image sizes)."""
        return self.vehicles[0].image_sizes(resolution)

    def definition(self) -> dict[str, Any]:
        """The rig as plain JSON (what a generated dataroot's synthetic.json records for a rig file)."""
        def sensor(c: SensorCalib) -> dict[str, Any]:
            d: dict[str, Any] = {"translation": list(c.translation), "rotation": list(c.rotation)}
            if c.intrinsic is not None:
                d = {"channel": c.channel, "image_size": list(c.image_size), "intrinsic": [list(r) for r in c.intrinsic],
                     **d, "time_offset_us": c.time_offset_us}
            return d

        return {"format": RIG_FORMAT, "name": self.name, "description": self.description, "source": self.source,
                "resolution": list(self.resolution),
                "vehicles": [{"name": v.name, **({"calib_log": v.calib_log} if v.calib_log else {}),
                              "cameras": [sensor(c) for c in v.cameras], "lidar": sensor(v.lidar)}
                             for v in self.vehicles]}


def camera_yaw_deg(rotation_wxyz: tuple[float, ...]) -> float:
    """Yaw of a camera's optical axis in the ego frame (degrees, counter-clockwise from +x)."""
    from polarbevdet.geometry.transforms import quat_to_matrix

    axis = quat_to_matrix(np.asarray(rotation_wxyz, dtype=np.float64))[:, 2]
    return math.degrees(math.atan2(axis[1], axis[0]))


def default_time_offset_us(rotation_wxyz: tuple[float, ...]) -> int:
    """Camera minus LiDAR timestamp (µs) of a camera triggered as the LiDAR sweeps its direction: nuScenes' front
    phase (`FRONT_OFFSET_US`) plus the sweep's time to turn clockwise from straight ahead to the camera's yaw, in
    (−50 ms, 0] (it gives the six offsets measured on nuScenes within 0.2 ms, for both vehicles' calibrations)."""
    clockwise = (-camera_yaw_deg(rotation_wxyz)) % 360.0
    t = (FRONT_OFFSET_US + clockwise / 360.0 * LIDAR_PERIOD_US) % LIDAR_PERIOD_US
    return int(round(t)) - LIDAR_PERIOD_US if t > 0 else 0


# -- reading -----------------------------------------------------------------------------------------------
class _Reader:
    """Field checks with one-line errors `rig FILE: FIELD: expected ..., got ...`."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, field: str, expected: str, value: Any) -> UserError:
        return UserError(f"rig {self.source}: {field}: expected {expected}, got {strict_json.describe(value)}")

    def keys(self, doc: Any, field: str, allowed: set[str], required: tuple[str, ...]) -> dict:
        if not isinstance(doc, dict):
            raise self.fail(field or "the document", "an object", doc)
        unknown = sorted(set(doc) - allowed)
        if unknown:
            raise UserError(f"rig {self.source}: {field + '.' if field else ''}{unknown[0]}: unknown field (expected "
                            f"{', '.join(sorted(allowed))})")
        for key in required:
            if key not in doc:
                raise UserError(f"rig {self.source}: {field + '.' if field else ''}{key}: missing")
        return doc

    def text(self, value: Any, field: str) -> str:
        if not isinstance(value, str):
            raise self.fail(field, "a string", value)
        return value

    def numbers(self, value: Any, field: str, n: int, what: str) -> tuple[float, ...]:
        ok = isinstance(value, list) and len(value) == n and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
        if not ok:
            raise self.fail(field, what, value)
        return tuple(float(v) for v in value)

    def size(self, value: Any, field: str) -> tuple[int, int]:
        ok = isinstance(value, list) and len(value) == 2 and all(
            type(v) is int and 16 <= v <= 8192 for v in value)
        if not ok:
            raise self.fail(field, "[width, height], whole pixels in [16, 8192]", value)
        return int(value[0]), int(value[1])

    def rotation(self, value: Any, field: str) -> tuple[float, float, float, float]:
        q = np.asarray(self.numbers(value, field, 4, "4 numbers w, x, y, z (a unit quaternion)"))
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > 1e-3:
            raise self.fail(field, f"a unit quaternion w, x, y, z (its norm is {norm:.6g})", value)
        if abs(norm - 1.0) > 1e-9:
            q = q / norm
        return tuple(float(v) for v in q)  # type: ignore[return-value]

    def intrinsic(self, value: Any, field: str) -> tuple[tuple[float, float, float], ...]:
        if isinstance(value, dict):
            self.keys(value, field, {"fx", "fy", "cx", "cy"}, ("fx", "fy", "cx", "cy"))
            fx, fy, cx, cy = (self.numbers([value[k]], f"{field}.{k}", 1, "a finite number")[0]
                              for k in ("fx", "fy", "cx", "cy"))
            k = ((fx, 0.0, cx), (0.0, fy, cy), (0.0, 0.0, 1.0))
        else:
            if not isinstance(value, list) or len(value) != 3:
                raise self.fail(field, "a 3x3 matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] or {fx, fy, cx, cy}",
                                value)
            k = tuple(self.numbers(r, f"{field}[{i}]", 3, "3 numbers") for i, r in enumerate(value))
        if not (k[0][0] > 0 and k[1][1] > 0 and k[1][0] == 0 and k[2] == (0.0, 0.0, 1.0)):
            raise self.fail(field, "a pinhole matrix with fx, fy > 0, K[1][0] = 0 and last row [0, 0, 1]",
                            [list(r) for r in k])
        return k  # type: ignore[return-value]

    def camera(self, doc: Any, field: str) -> SensorCalib:
        self.keys(doc, field, _CAMERA_KEYS, ("channel", "image_size", "intrinsic", "translation", "rotation"))
        channel = self.text(doc["channel"], f"{field}.channel")
        if not _CHANNEL.fullmatch(channel) or channel == LIDAR_CHANNEL:
            raise self.fail(f"{field}.channel", "a channel name of letters, digits, '_' or '-' (a folder name; "
                                                f"not {LIDAR_CHANNEL})", channel)
        rotation = self.rotation(doc["rotation"], f"{field}.rotation")
        offset = doc.get("time_offset_us")
        if offset is None:
            offset = default_time_offset_us(rotation)
        elif type(offset) is not int or not -LIDAR_PERIOD_US <= offset <= LIDAR_PERIOD_US:
            raise self.fail(f"{field}.time_offset_us", f"whole microseconds in [-{LIDAR_PERIOD_US}, "
                                                       f"{LIDAR_PERIOD_US}]", offset)
        return SensorCalib(channel, self.numbers(doc["translation"], f"{field}.translation", 3, "3 numbers x, y, z"),
                           rotation, self.intrinsic(doc["intrinsic"], f"{field}.intrinsic"),
                           image_size=self.size(doc["image_size"], f"{field}.image_size"), time_offset_us=int(offset))

    def lidar(self, doc: Any, field: str) -> SensorCalib:
        if doc is None:
            from polarbevdet.synthetic.sensors import rig as nuscenes_rig

            return nuscenes_rig("n015-2018-07-24-11-22-45+0800")[LIDAR_CHANNEL]
        self.keys(doc, field, {"translation", "rotation"}, ("translation", "rotation"))
        return SensorCalib(LIDAR_CHANNEL, self.numbers(doc["translation"], f"{field}.translation", 3,
                                                       "3 numbers x, y, z"),
                           self.rotation(doc["rotation"], f"{field}.rotation"), None)

    def vehicle(self, doc: dict, field: str, default_name: str) -> VehicleRig:
        cams = doc.get("cameras")
        if not isinstance(cams, list) or not 1 <= len(cams) <= MAX_CAMERAS:
            raise self.fail(f"{field}cameras", f"a list of 1 to {MAX_CAMERAS} cameras", cams)
        cameras = tuple(self.camera(c, f"{field}cameras[{i}]") for i, c in enumerate(cams))
        seen: set[str] = set()
        for i, c in enumerate(cameras):
            if c.channel in seen:
                raise UserError(f"rig {self.source}: {field}cameras[{i}].channel: {c.channel!r} is repeated")
            seen.add(c.channel)
        name = self.text(doc.get("name", default_name), f"{field}name")
        if not _CHANNEL.fullmatch(name):
            raise self.fail(f"{field}name", "a vehicle name of letters, digits, '_' or '-'", name)
        log = doc.get("calib_log")
        return VehicleRig(name, cameras, self.lidar(doc.get("lidar"), f"{field}lidar"),
                          None if log is None else self.text(log, f"{field}calib_log"))


def parse_rig(doc: Any, *, source: str, path: str | None = None) -> CameraRig:
    """A `CameraRig` from a parsed rig document; `source` names it in messages."""
    r = _Reader(source)
    r.keys(doc, "", _TOP_KEYS, ("format", "name"))
    if doc["format"] != RIG_FORMAT:
        raise r.fail("format", repr(RIG_FORMAT), doc["format"])
    name = r.text(doc["name"], "name")
    if not _CHANNEL.fullmatch(name):
        raise r.fail("name", "a rig name of letters, digits, '_' or '-'", name)
    if ("vehicles" in doc) == ("cameras" in doc):
        raise UserError(f"rig {source}: give either 'vehicles' (a list) or 'cameras' (one vehicle), not both or neither")
    if "vehicles" in doc:
        if {"lidar", "vehicle"} & set(doc):
            raise UserError(f"rig {source}: 'lidar' and 'vehicle' belong inside each of 'vehicles'")
        vs = doc["vehicles"]
        if not isinstance(vs, list) or not 1 <= len(vs) <= 16:
            raise r.fail("vehicles", "a list of 1 to 16 vehicles", vs)
        vehicles = tuple(r.vehicle(r.keys(v, f"vehicles[{i}]", _VEHICLE_KEYS, ("name", "cameras")),
                                   f"vehicles[{i}].", name) for i, v in enumerate(vs))
    else:
        one = {"name": doc.get("vehicle", name), "cameras": doc["cameras"], "lidar": doc.get("lidar")}
        vehicles = (r.vehicle(one, "", name),)
    for i, v in enumerate(vehicles[1:], start=1):
        if v.channels != vehicles[0].channels:
            raise UserError(f"rig {source}: vehicles[{i}] has cameras {', '.join(v.channels)}; every vehicle needs "
                            f"those of vehicles[0] ({', '.join(vehicles[0].channels)}) in that order")
        if any(a.image_size != b.image_size for a, b in zip(v.cameras, vehicles[0].cameras)):
            raise UserError(f"rig {source}: vehicles[{i}]: every vehicle needs the image sizes of vehicles[0]")
    names = [v.name for v in vehicles]
    if len(set(names)) != len(names):
        raise UserError(f"rig {source}: vehicle name {next(n for i, n in enumerate(names) if n in names[:i])!r} "
                        "is repeated")
    resolution = r.size(doc["resolution"], "resolution") if "resolution" in doc else vehicles[0].cameras[0].image_size
    return CameraRig(name=name, description=r.text(doc.get("description", ""), "description"),
                     source=r.text(doc.get("source", ""), "source"), resolution=resolution, vehicles=vehicles,
                     path=path)


@lru_cache(maxsize=None)
def _bundled(name: str) -> CameraRig:
    text = resources.files("polarbevdet.synthetic").joinpath("rigs", f"{name}.json").read_text(encoding="utf-8")
    return parse_rig(strict_json.loads(text, source=f"rig {name}"), source=f"{name} (bundled)")


@lru_cache(maxsize=64)
def _from_file(path: str, stamp: tuple[int, int]) -> CameraRig:
    try:
        doc = strict_json.load(path, what="rig file")
    except UserError as exc:  # unreadable, not JSON, a repeated key: the message names the file
        raise UserError(f"rig {exc}") from None
    return parse_rig(doc, source=path, path=path)


def load_rig(spec: str) -> CameraRig:
    """A bundled rig by name (`BUNDLED_RIGS`) or a rig file (a path ending in .json)."""
    if not isinstance(spec, str) or not spec:
        raise UserError(f"rig {spec!r}: expected a bundled rig ({', '.join(BUNDLED_RIGS)}) or a rig file FILE.json")
    if spec in BUNDLED_RIGS:
        return _bundled(spec)
    path = Path(spec)
    if not spec.endswith(".json") or not path.exists():
        raise UserError(f"rig {spec!r}: not a bundled rig ({', '.join(BUNDLED_RIGS)}) nor a rig file FILE.json "
                        f"that exists")
    if not path.is_file():
        raise UserError(f"rig {spec}: is a folder; expected a rig file FILE.json")
    st = path.stat()
    return _from_file(str(path.resolve()), (st.st_mtime_ns, st.st_size))


def rig_json(rig: CameraRig) -> str:
    """`CameraRig.definition()` as JSON text (round trip: `parse_rig(json.loads(rig_json(r)))` equals `r`)."""
    return json.dumps(rig.definition(), indent=1) + "\n"


__all__ = ["BUNDLED_RIGS", "CameraRig", "DEFAULT_RIG", "RIG_FORMAT", "VehicleRig", "camera_yaw_deg",
           "default_time_offset_us", "load_rig", "parse_rig", "rig_json"]

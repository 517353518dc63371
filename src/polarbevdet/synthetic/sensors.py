"""Calibrated sensors, the real nuScenes rig, sensor timing and the ego / sensor poses of a synthetic scene.

`SensorCalib` is one calibrated sensor of a rig (`synthetic.camera_rig`: the bundled rigs and rig files). The
nuScenes calibrations come from `resources/camera_calibrations.json` (real calibrated_sensor records of the two
vehicles n015 and n008; `rig(calib_log)`). Intrinsics are given for the full-size image (nuScenes: 1600x900)
and scaled to the rendered size: `K' = diag(W / 1600, H / 900, 1) K`, the rule an image resize applies to
pixel coordinates.

Timing follows real nuScenes key frames: the sample timestamp is the LIDAR_TOP timestamp, and the six
cameras fire 0.5-43 ms before it as the spinning LiDAR sweeps past their direction (offsets measured on the
real key frame of fixture nuscenes-real-a), each with its own ego pose.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from polarbevdet.data.classes import CAMERA_CHANNELS, LIDAR_CHANNEL
from polarbevdet.geometry.transforms import make_transform
from polarbevdet.resources import load_resource_json

# Full-size nuScenes camera images; the real intrinsics are given for this size.
NUSCENES_IMAGE_SIZE: tuple[int, int] = (1600, 900)
# Camera timestamp minus LiDAR timestamp (µs) on a real nuScenes key frame (scene-0061, first sample).
CAMERA_OFFSETS_US: dict[str, int] = {
    "CAM_FRONT": -35491, "CAM_FRONT_RIGHT": -27612, "CAM_BACK_RIGHT": -20058, "CAM_BACK": -10426,
    "CAM_BACK_LEFT": -528, "CAM_FRONT_LEFT": -43107,
}
# Velodyne HDL-32E: 32 beams from -30.67 deg to +10.67 deg (ring 0 is the lowest, as in nuScenes sweeps).
LIDAR_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)
SENSOR_CHANNELS: tuple[str, ...] = (*CAMERA_CHANNELS, LIDAR_CHANNEL)


@dataclass(frozen=True)
class SensorCalib:
    channel: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # w, x, y, z
    intrinsic: tuple[tuple[float, ...], ...] | None  # 3x3 of the full-size image, None for the LiDAR
    image_size: tuple[int, int] = NUSCENES_IMAGE_SIZE  # (width, height) of the full-size image (cameras)
    time_offset_us: int | None = None  # camera minus LiDAR timestamp (None: CAMERA_OFFSETS_US of the channel)

    @property
    def ego_T_sensor(self) -> np.ndarray:
        return make_transform(np.array(self.rotation), np.array(self.translation))

    @property
    def offset_us(self) -> int:
        """Camera minus LiDAR timestamp of a key frame (µs)."""
        return self.time_offset_us if self.time_offset_us is not None else CAMERA_OFFSETS_US[self.channel]

    def scaled_intrinsic(self, width: int, height: int) -> np.ndarray:
        """pix_T_cam of the image rendered at width x height: K scaled by the resize of the full-size image."""
        k = np.array(self.intrinsic, dtype=np.float64)
        s = np.diag([width / self.image_size[0], height / self.image_size[1], 1.0])
        return s @ k


@lru_cache(maxsize=None)
def rig(calib_log: str) -> dict[str, SensorCalib]:
    """The 7 calibrated sensors (6 cameras + LIDAR_TOP) of the real log `calib_log`."""
    out = {}
    for rec in load_resource_json("camera_calibrations.json"):
        if rec["log"] == calib_log and rec["channel"] in SENSOR_CHANNELS:
            k = rec.get("camera_intrinsic")
            out[rec["channel"]] = SensorCalib(rec["channel"], tuple(rec["translation"]), tuple(rec["rotation_wxyz"]),
                                              None if not k else tuple(tuple(r) for r in k))
    missing = [c for c in SENSOR_CHANNELS if c not in out]
    if missing:  # pragma: no cover - package data error
        raise RuntimeError(f"camera_calibrations.json: log {calib_log} lacks {missing}")
    return out


def ego_matrix(x: float, y: float, yaw: float, pitch: float, roll: float) -> np.ndarray:
    """global_T_ego for a pose with z = 0: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    t = np.eye(4)
    t[:3, :3] = rz @ ry @ rx
    t[:3, 3] = (x, y, 0.0)
    return t


def ego_quaternion(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(w, x, y, z) with w >= 0 of R = Rz(yaw) Ry(pitch) Rx(roll), the rotation of `ego_matrix`. (...) -> (..., 4)."""
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    q = np.stack([cy * cp * cr + sy * sp * sr, cy * cp * sr - sy * sp * cr, cy * sp * cr + sy * cp * sr,
                  sy * cp * cr - cy * sp * sr], axis=-1)
    return np.where(q[..., :1] < 0, -q, q)


def lidar_directions(azimuth_steps: int) -> np.ndarray:
    """Unit ray directions in the LiDAR frame, (32 beams, azimuth_steps, 3); beam 0 is the lowest."""
    el = np.radians(LIDAR_ELEVATIONS_DEG)[:, None]
    az = (np.arange(azimuth_steps) + 0.5) * (2 * np.pi / azimuth_steps) - np.pi
    az = az[None, :]
    return np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1)


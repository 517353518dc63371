"""Key frames of a scene: timestamps, sensor poses, the rendered sensors and the annotations they imply.

A key frame k has its LiDAR at `start + k * 0.5 s` (plus a few ms of jitter, as real nuScenes) and the rig's
cameras a few ms earlier (each camera's `SensorCalib.offset_us`), each with its own ego pose. Annotations are the objects within
`annotation_range` of the ego at the LiDAR time, with boxes rounded as stored (translation and size to the
millimetre), `num_lidar_pts` counted from the sweep with exactly those boxes, and visibility from the
rendered images.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polarbevdet.data.nuscenes.attributes import MOVING_SPEED
from polarbevdet.synthetic.catalog import visibility_token
from polarbevdet.synthetic.config import SyntheticConfig
from polarbevdet.synthetic.sensors import ego_matrix
from polarbevdet.synthetic.world import SceneWorld, scene_rng
from polarbevdet.geometry.transforms import quat_from_yaw

KEYFRAME_US = 500_000
@dataclass
class FrameTiming:
    lidar_us: int
    camera_us: dict[str, int]


@dataclass
class FrameAnnotations:
    """The annotations of one key frame as arrays (N objects), in actor order."""

    actor: np.ndarray  # N int   actor index (instance)
    translation: np.ndarray  # N, 3  global box centre, rounded to mm as stored
    size_wlh: np.ndarray  # N, 3  rounded to mm
    yaw: np.ndarray  # N
    rotation: np.ndarray  # N, 4  w, x, y, z
    velocity: np.ndarray  # N, 2  exact global vx, vy (m/s) at the LiDAR time
    attribute: list[str]  # N     '' for classes without attributes
    num_lidar_pts: np.ndarray  # N int
    num_radar_pts: np.ndarray  # N int
    visibility: list[str]  # N     '1'..'4'
    visible_fraction: np.ndarray  # N

    def __len__(self) -> int:
        return int(self.actor.shape[0])

    def subset(self, keep: np.ndarray) -> "FrameAnnotations":
        idx = np.flatnonzero(keep)
        pick = lambda v: [v[i] for i in idx] if isinstance(v, list) else v[idx]  # noqa: E731
        return FrameAnnotations(*(pick(getattr(self, f)) for f in self.__dataclass_fields__))


def scene_timing(world: SceneWorld, n_samples: int, seed: int) -> list[FrameTiming]:
    rng = scene_rng(seed, world.index, 5)
    out = []
    for k in range(n_samples):
        jitter = 0 if k == 0 else int(rng.integers(-4000, 4001))
        lidar = world.start_us + k * KEYFRAME_US + jitter
        cams = {c.channel: lidar + c.offset_us + int(rng.integers(-300, 301)) for c in world.sensors.cameras}
        out.append(FrameTiming(lidar, cams))
    return out


def scene_time(world: SceneWorld, us: int) -> float:
    return (us - world.start_us) * 1e-6


def global_T_ego(world: SceneWorld, us: int) -> np.ndarray:
    x, y, yaw, pitch, roll = world.ego_pose(scene_time(world, us))
    return ego_matrix(float(x), float(y), float(yaw), float(pitch), float(roll))


def global_T_sensor(world: SceneWorld, us: int, channel: str) -> np.ndarray:
    return global_T_ego(world, us) @ world.sensors[channel].ego_T_sensor


def box_points_inside(points_global: np.ndarray, center: np.ndarray, wlh: np.ndarray, yaw: float) -> np.ndarray:
    """Mask of the points inside the closed box (devkit `points_in_box` semantics)."""
    w, l, h = wlh
    rel = points_global - center
    c, s = np.cos(yaw), np.sin(yaw)
    x = c * rel[:, 0] + s * rel[:, 1]
    y = -s * rel[:, 0] + c * rel[:, 1]
    return (np.abs(x) <= l / 2) & (np.abs(y) <= w / 2) & (np.abs(rel[:, 2]) <= h / 2)


def count_points_in_boxes(points_global: np.ndarray, center: np.ndarray, wlh: np.ndarray,
                          yaw: np.ndarray) -> np.ndarray:
    """Points inside each closed box (N,); a square around each box preselects the points to test."""
    out = np.zeros(center.shape[0], np.int64)
    px, py = points_global[:, 0], points_global[:, 1]
    radius = 0.5 * np.hypot(wlh[:, 0], wlh[:, 1]) + 1e-3
    for j in range(center.shape[0]):
        cand = np.flatnonzero((np.abs(px - center[j, 0]) <= radius[j]) & (np.abs(py - center[j, 1]) <= radius[j]))
        if cand.size:
            out[j] = int(box_points_inside(points_global[cand], center[j], wlh[j], float(yaw[j])).sum())
    return out


def annotations_at(world: SceneWorld, timing: FrameTiming, config: SyntheticConfig, *,
                   points_global: np.ndarray | None, visible: dict[int, float] | None,
                   estimates: tuple[np.ndarray, np.ndarray] | None = None) -> FrameAnnotations:
    """Annotations of one key frame.

    points_global: the sweep in the global frame (full mode) -> real num_lidar_pts;
    visible: actor -> visible fraction from the rendered images (full mode);
    estimates: (num_lidar_pts, visible fraction) per actor from `estimate.py` (tables-only mode).
    """
    t = scene_time(world, timing.lidar_us)
    ego = global_T_ego(world, timing.lidar_us)[:3, 3]
    x, y, z, yaw = world.actor_poses(t)
    vx, vy = world.actor_velocities(t)
    dist = np.hypot(x - ego[0], y - ego[1])
    idx = np.flatnonzero(dist <= config.annotation_range)
    center = np.round(np.stack([x[idx], y[idx], z[idx]], axis=1), 3)
    wlh = np.round(world.actor_sizes[idx], 3) if idx.size else np.zeros((0, 3))
    yaw_i = yaw[idx]
    if points_global is not None:
        n_lidar = count_points_in_boxes(points_global, center, wlh, yaw_i)
        vis = visible or {}
        frac = np.array([float(vis.get(int(i), 0.0)) for i in idx])
    else:
        n_lidar, frac = estimates[0][idx].astype(np.int64), estimates[1][idx].astype(np.float64)
    speed = np.hypot(vx[idx], vy[idx])
    moving = speed > MOVING_SPEED
    lam = world.radar_rate[idx] * np.exp(-dist[idx] / 45.0) * (0.25 + 0.75 * frac) * np.where(moving, 1.5, 1.0)
    lam = np.where((n_lidar > 0) | (frac > 0), lam, 0.0)
    n_radar = scene_rng(config.seed, world.index, 1000 + int(round(t * 2))).poisson(lam).astype(np.int64)
    attr_moving, attr_still = world.attributes
    attrs = [attr_moving[i] if m else attr_still[i] for i, m in zip(idx.tolist(), moving.tolist())]
    return FrameAnnotations(idx.astype(np.int64), center, wlh, yaw_i, quat_from_yaw(yaw_i).reshape(-1, 4),
                            np.stack([vx[idx], vy[idx]], axis=1), attrs, n_lidar, n_radar,
                            [visibility_token(f) for f in frac.tolist()], frac)


def keep_seen_tracks(frames: list[FrameAnnotations]) -> list[FrameAnnotations]:
    """Keep each object's annotations from the first to the last key frame in which the LiDAR sees it, as
    nuScenes annotators label objects in the point cloud and interpolate through short occlusions (which
    leaves some boxes with 0 points); objects never hit get no annotations (and no instance)."""
    first: dict[int, int] = {}
    last: dict[int, int] = {}
    for k, fa in enumerate(frames):
        seen = fa.actor[fa.num_lidar_pts > 0]
        for a in seen.tolist():
            first.setdefault(a, k)
            last[a] = k
    out = []
    for k, fa in enumerate(frames):
        keep = np.array([first.get(a, k + 1) <= k <= last.get(a, -1) for a in fa.actor.tolist()], bool)
        out.append(fa.subset(keep.reshape(-1)))
    return out

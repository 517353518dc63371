"""One synthetic scene: road cross-section, static background, lighting, the ego's drive and the objects.

`build_scene(config, scene_index)` is a pure function of (config.seed, scene_index, objects_per_scene): it
draws everything from its own random stream, so scenes can be built in any order or process. Poses of the
ego and of every object at any time come from closed-form lane motions (`road.LaneMotion`).

Layout across the road (t > 0 is left of the +s direction): traffic lanes, optional bike lane and parking
band, a kerb (0.15 m high), the sidewalk (furniture band near the kerb, walking band, frontage band) and
buildings set back from it. Scenes of vehicle n015 (Singapore) drive on the left, n008 (Boston) on the right.
Logs alternate between those two places; the sensors of a scene are its log's vehicle of the configured rig
(`config.rig`, `synthetic.camera_rig`: for the nuScenes rig the same two vehicles), `SceneWorld.sensors`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from polarbevdet.data.nuscenes.attributes import CYCLES, attribute_of
from polarbevdet.data.classes import CATEGORY_TO_DETECTION
from polarbevdet.synthetic.config import SyntheticConfig
from polarbevdet.synthetic.materials import BANDS, SOLID, WINDOWS, GroundStyle
from polarbevdet.synthetic.parts import CuboidSet, static_box
from polarbevdet.synthetic.placement import Actor, Band, place_actors
from polarbevdet.synthetic.road import LaneMotion, Road, SpeedProfile, batch_motions

if TYPE_CHECKING:
    from polarbevdet.synthetic.camera_rig import VehicleRig

KERB_W, KERB_H = 0.3, 0.15
SCENES_PER_LOG = 10
# Expected radar detections of an unoccluded object at 0 m; they fade with distance and occlusion.
RADAR_RATE = {"car": 4.0, "truck": 6.0, "bus": 8.0, "bendy_bus": 7.0, "trailer": 5.0, "construction_vehicle": 5.0,
              "motorcycle": 1.5, "bicycle": 0.6, "pedestrian": 0.4, "child": 0.3, "worker": 0.5,
              "police_officer": 0.4, "traffic_cone": 0.15, "barrier": 0.6, "bin": 0.3, "debris": 0.1,
              "bicycle_rack": 0.5}
# Vehicles of the real rig (resources/camera_calibrations.json) and where they drove: the places of the logs.
RIGS = (
    {"vehicle": "n015", "calib_log": "n015-2018-07-24-11-22-45+0800", "tz": "+0800", "left_hand": True,
     "locations": ("singapore-onenorth", "singapore-queenstown", "singapore-hollandvillage")},
    {"vehicle": "n008", "calib_log": "n008-2018-08-01-15-16-36-0400", "tz": "-0400", "left_hand": False,
     "locations": ("boston-seaport",)},
)


@dataclass
class Lighting:
    sun: np.ndarray  # 3, unit vector towards the sun (global)
    ambient: float
    diffuse: float
    sky_zenith: np.ndarray
    sky_horizon: np.ndarray
    haze: np.ndarray
    haze_distance: float  # m


@dataclass
class SceneWorld:
    index: int
    name: str
    rig: dict
    location: str
    log_index: int
    start_us: int
    road: Road
    ground: GroundStyle
    lighting: Lighting
    static: CuboidSet
    actors: list[Actor]
    ego: LaneMotion
    ego_tilt: tuple[float, float, float, float]  # pitch amp, pitch phase, roll amp, roll phase
    bands: list[Band]
    duration: float  # s, first to last key frame (nominal)
    seed: int = 0
    furniture: list[tuple[str, float, float]] = field(default_factory=list)  # (kind, s, t) of trees / poles
    info: dict = field(default_factory=dict)
    sensors: "VehicleRig | None" = None  # the calibrated cameras and LiDAR of this scene's vehicle

    def ego_pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Ego (x, y, yaw, pitch, roll) at scene times t; z is 0 (rear axle on the ground)."""
        t = np.asarray(t, dtype=np.float64)
        x, y, yaw = self.ego.pose(self.road, t)
        pa, pp, ra, rp = self.ego_tilt
        return x, y, yaw, pa * np.sin(0.7 * t + pp), ra * np.sin(0.9 * t + rp)

    def finalize(self, geometry: bool = True) -> None:
        """Cache the batched motions and, with `geometry`, build the background and all parts.

        Geometry (colours, textures, building shapes) comes from random streams of its own, so a world built
        without it (tables only) has exactly the same objects, poses and timestamps.
        """
        self._motions = batch_motions([a.motion for a in self.actors]) if self.actors else None
        self._actor_z = np.array([a.z for a in self.actors], np.float64)
        self.actor_sizes = np.array([a.size_wlh for a in self.actors], np.float64).reshape(-1, 3)
        self.radar_rate = np.array([RADAR_RATE.get(a.kind, 0.2) for a in self.actors], np.float64)
        self.attributes = attribute_table(self)
        if not geometry:
            return
        s_end = float(self.ego.profile.distance(self.duration))
        s_lo, s_hi = -160.0, s_end + 220.0
        static = _kerbs(self.road, self.info, s_lo, s_hi)
        static += _buildings(scene_rng(self.seed, self.index, 3), self.road, self.info, s_lo, s_hi)
        static += _furniture_boxes(scene_rng(self.seed, self.index, 4), self.road, self.furniture)
        self.static = CuboidSet.concat(static)
        parts = []
        for a in self.actors:
            p = CuboidSet(a.parts.center, a.parts.size, a.parts.yaw, a.parts.pattern, a.parts.col_a, a.parts.col_b,
                          a.parts.prm, a.parts.reflect, np.full(len(a.parts), a.index, np.int64))
            parts.append(p)
        self._parts = CuboidSet.concat(parts)

    def actor_poses(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Box centres (x, y, z) and yaws of all actors at scene time t (global frame)."""
        if not self.actors:
            z = np.zeros(0)
            return z, z, z, z
        x, y, yaw = self._motions.pose(self.road, t)
        return x, y, self._actor_z, yaw

    def actor_velocities(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if not self.actors:
            return np.zeros(0), np.zeros(0)
        return self._motions.velocity(self.road, t)

    def cuboids_at(self, t: float) -> CuboidSet:
        """Static background plus every actor's parts posed at scene time t (global frame)."""
        if not self.actors:
            return self.static
        x, y, z, yaw = self.actor_poses(t)
        p = self._parts
        o = p.owner
        c, s = np.cos(yaw[o]), np.sin(yaw[o])
        center = np.stack([x[o] + c * p.center[:, 0] - s * p.center[:, 1],
                           y[o] + s * p.center[:, 0] + c * p.center[:, 1], z[o] + p.center[:, 2]], axis=1)
        posed = CuboidSet(center, p.size, p.yaw + yaw[o], p.pattern, p.col_a, p.col_b, p.prm, p.reflect, o)
        return CuboidSet.concat([self.static, posed])


def attribute_table(world: SceneWorld) -> tuple[list[str], list[str]]:
    """Per actor: its attribute when moving and when still (`data.attributes`, knowing whether it is parked and
    whether a cycle has a rider; '' for classes without attributes)."""
    moving, still = [], []
    for a in world.actors:
        det = CATEGORY_TO_DETECTION.get(a.category, "")
        known = {"parked": a.role == "parked", "rider": a.rider if det in CYCLES else None}
        moving.append(attribute_of(det, moving=True, **known))
        still.append(attribute_of(det, moving=False, **known))
    return moving, still


def scene_rng(seed: int, scene_index: int, stream: int = 0) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, scene_index, stream, 0x5EED]))


def _lighting(rng: np.random.Generator) -> Lighting:
    az, el = rng.uniform(-np.pi, np.pi), np.radians(rng.uniform(18, 65))
    overcast = rng.random() < 0.3
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    if overcast:
        zen, hor = np.array([0.62, 0.65, 0.70]), np.array([0.80, 0.81, 0.83])
        ambient = rng.uniform(0.55, 0.7)
    else:
        zen, hor = np.array([0.25, 0.45, 0.80]), np.array([0.70, 0.80, 0.92])
        ambient = rng.uniform(0.35, 0.5)
    warm = rng.uniform(-0.04, 0.04)
    tint = np.array([1 + warm, 1.0, 1 - warm])
    return Lighting(sun, ambient, (1.0 - ambient) * 1.05, zen * tint, hor * tint, hor * tint,
                    rng.uniform(250.0, 600.0))


def _cross_section(rng: np.random.Generator, left_hand: bool) -> tuple[list[Band], dict]:
    lane_w = rng.uniform(3.2, 3.7)
    sigma = 1.0 if left_hand else -1.0  # side of the +s lanes
    n_fwd, n_bwd = int(rng.integers(1, 3)), int(rng.integers(1, 3))
    bands: list[Band] = []
    for k in range(n_fwd):
        lo, hi = sorted((sigma * k * lane_w, sigma * (k + 1) * lane_w))
        bands.append(Band(f"lane_fwd{k}", lo, hi, int(sigma), direction=1.0))
    for k in range(n_bwd):
        lo, hi = sorted((-sigma * k * lane_w, -sigma * (k + 1) * lane_w))
        bands.append(Band(f"lane_bwd{k}", lo, hi, int(-sigma), direction=-1.0))
    info = {"lane_w": lane_w, "lane_lines": [], "solid": [], "parking": [], "bike": [], "edges": {}}
    for side in (1, -1):
        n = n_fwd if side == sigma else n_bwd
        info["lane_lines"] += [side * k * lane_w for k in range(1, n)]
        edge = n * lane_w
        direction = 1.0 if side == sigma else -1.0
        if rng.random() < 0.35:
            bands.append(Band(f"bike{side:+d}", *sorted((side * edge, side * (edge + 1.6))), side, direction))
            info["solid"].append(side * edge)
            info["bike"].append(sorted((side * edge, side * (edge + 1.6))))
            edge += 1.6
        elif rng.random() < 0.6:
            info["solid"].append(side * (edge - 0.25))
        if rng.random() < 0.6:
            width = rng.uniform(2.5, 3.0)
            lo, hi = sorted((side * edge, side * (edge + width)))
            bands.append(Band(f"parking{side:+d}", lo, hi, side, direction))
            info["parking"].append((lo, hi))
            edge += width
        info["edges"][side] = edge
        walk = rng.uniform(3.5, 6.0)
        k0 = edge + KERB_W
        parts = (("furniture", 1.2), ("walk", walk - 3.2), ("frontage", 2.0))
        for name, width in parts:
            lo, hi = sorted((side * k0, side * (k0 + width)))
            bands.append(Band(f"{name}{side:+d}", lo, hi, side))
            k0 += width
        info.setdefault("side_outer", {})[side] = k0
    return bands, info


def _buildings(rng: np.random.Generator, road: Road, info: dict, s_lo: float, s_hi: float) -> list[CuboidSet]:
    facades = [np.array(c) for c in ([0.80, 0.76, 0.66], [0.90, 0.89, 0.86], [0.55, 0.56, 0.58],
                                     [0.60, 0.30, 0.22], [0.62, 0.70, 0.75], [0.78, 0.70, 0.55],
                                     [0.42, 0.45, 0.40])]
    glass = np.array([0.18, 0.24, 0.30])
    out = []
    for side in (1, -1):
        s = s_lo + rng.uniform(0, 10)
        while s < s_hi:
            width = rng.uniform(8, 25)
            if rng.random() < 0.82:
                setback = rng.uniform(0.5, 4.0)
                depth = rng.uniform(8, 18)
                height = rng.uniform(4.0, 28.0) if rng.random() < 0.8 else rng.uniform(28, 60)
                t_mid = side * (info["side_outer"][side] + setback + depth / 2)
                x, y, psi = road.to_global(np.array(s + width / 2), np.array(t_mid))
                col = facades[int(rng.integers(len(facades)))] * rng.uniform(0.85, 1.1)
                pitch = (rng.uniform(2.2, 3.5), rng.uniform(2.8, 3.6), rng.uniform(3.0, 4.5),
                         float(rng.random() < 0.5))
                out.append(static_box((float(x), float(y), height / 2), (width, depth, height), float(psi),
                                      np.clip(col, 0, 1), refl=0.3, pattern=WINDOWS, col_b=glass, prm=pitch,
                                      noise=0.0, faces={4: (SOLID, col * 0.6, None, None)}))
            s += width + (rng.uniform(0.0, 12.0) if rng.random() < 0.6 else 0.3)
    return out


def _street_furniture(rng: np.random.Generator, bands: list[Band], s_lo: float, s_hi: float) -> list[tuple]:
    """Trees and poles along the furniture bands; they reserve their band so that objects keep clear."""
    out = []
    for band in bands:
        if not band.name.startswith("furniture"):
            continue
        s = s_lo + rng.uniform(0, 8)
        while s < s_hi:
            out.append(("tree" if rng.random() < 0.55 else "pole", float(s), band.center))
            band.occupied.append((s - 1.2, s + 1.2))
            s += rng.uniform(12, 30)
    return out


def _furniture_boxes(rng: np.random.Generator, road: Road, items: list[tuple]) -> list[CuboidSet]:
    out = []
    trunk, leaves, grey = np.array([0.35, 0.25, 0.16]), np.array([0.18, 0.38, 0.14]), np.array([0.5, 0.5, 0.52])
    for kind, s, t in items:
        x, y, psi = road.to_global(np.array(s), np.array(t))
        if kind == "tree":
            out.append(static_box((float(x), float(y), 1.4), (0.3, 0.3, 2.8), float(psi), trunk, refl=0.2))
            size = rng.uniform(1.6, 2.0)
            out.append(static_box((float(x), float(y), 2.8 + size / 2), (size, size, size), float(psi),
                                  leaves * rng.uniform(0.8, 1.2), refl=0.25, noise=0.25))
        else:
            out.append(static_box((float(x), float(y), 3.5), (0.2, 0.2, 7.0), float(psi), grey, refl=0.5))
    return out


def _kerbs(road: Road, info: dict, s_lo: float, s_hi: float) -> list[CuboidSet]:
    seg = 60.0 if road.kappa == 0 else float(np.sqrt(8 * 0.03 / abs(road.kappa)))  # chord sagitta <= 3 cm
    out = []
    col = np.array([0.72, 0.71, 0.68])
    for side in (1, -1):
        t_mid = side * (info["edges"][side] + KERB_W / 2)
        s = s_lo
        while s < s_hi:
            x, y, psi = road.to_global(np.array(s + seg / 2), np.array(t_mid))
            out.append(static_box((float(x), float(y), KERB_H / 2), (seg + 0.02, KERB_W, KERB_H), float(psi), col,
                                  refl=0.3, pattern=BANDS, col_b=col * 0.85, prm=(0.0, 0.03)))
            s += seg
    return out


def build_scene(config: SyntheticConfig, scene_index: int, geometry: bool = True) -> SceneWorld:
    """The world of scene `scene_index` (everything but the per-frame rendering); see `finalize`."""
    from polarbevdet.synthetic.camera_rig import load_rig

    rng = scene_rng(config.seed, scene_index)
    log_index = scene_index // SCENES_PER_LOG
    sensors = load_rig(config.rig).vehicle(log_index)
    rig = {**RIGS[log_index % len(RIGS)], "vehicle": sensors.name, "calib_log": sensors.calib_log}
    location = rig["locations"][(log_index // len(RIGS)) % len(rig["locations"])]
    kappa = 0.0 if rng.random() < 0.5 else float(rng.choice([-1, 1]) / rng.uniform(300.0, 900.0))
    road = Road(origin=(float(rng.uniform(300, 2000)), float(rng.uniform(300, 2000))),
                heading0=float(rng.uniform(-np.pi, np.pi)), kappa=kappa)
    bands, info = _cross_section(rng, rig["left_hand"])
    lighting = _lighting(rng)

    duration = 0.5 * max(config.samples_per_scene - 1, 0)
    mode = rng.random()
    if mode < 0.5:
        profile = SpeedProfile.constant(float(rng.uniform(4.0, 13.0)))
    elif mode < 0.65:
        t1 = rng.uniform(0.2, 0.6) * max(duration, 1.0)
        profile = SpeedProfile(float(rng.uniform(5, 11)), 0.0, t1, t1 + rng.uniform(3.0, 6.0))
    elif mode < 0.8:
        t1 = rng.uniform(0.1, 0.5) * max(duration, 1.0)
        profile = SpeedProfile(0.0, float(rng.uniform(5, 10)), t1, t1 + rng.uniform(3.0, 6.0))
    elif mode < 0.9:
        profile = SpeedProfile.constant(0.0)
    else:
        t1 = rng.uniform(0.1, 0.5) * max(duration, 1.0)
        profile = SpeedProfile(float(rng.uniform(3, 7)), float(rng.uniform(9, 14)), t1, t1 + rng.uniform(3, 6))
    fwd = [b for b in bands if b.name.startswith("lane_fwd")]
    ego_lane = fwd[int(rng.integers(len(fwd)))]
    ego = LaneMotion(0.0, ego_lane.center, profile, facing=1.0)
    ego_tilt = (float(rng.uniform(0.001, 0.004)), float(rng.uniform(0, 6.3)), float(rng.uniform(0.001, 0.003)),
                float(rng.uniform(0, 6.3)))

    s_end = float(profile.distance(duration))
    furniture = _street_furniture(rng, bands, -160.0, s_end + 220.0)

    crosswalks = np.array([s for s in rng.uniform(-60, s_end + 120, size=int(rng.integers(0, 3)))])
    asphalt = np.array([0.30, 0.30, 0.31]) * rng.uniform(0.75, 1.2)
    ground = GroundStyle(
        road_edges=(info["edges"][1], -info["edges"][-1]), kerb_width=KERB_W,
        sidewalk_outer=(info["side_outer"][1], -info["side_outer"][-1]),
        lane_lines=np.array(info["lane_lines"]), solid_lines=np.array(info["solid"]),
        centre_yellow=not rig["left_hand"], parking_ticks=np.array(info["parking"]).reshape(-1, 2),
        crosswalks=crosswalks, asphalt=asphalt,
        paving=np.array([0.66, 0.63, 0.58]) * rng.uniform(0.85, 1.1),
        verge=np.array([0.25, 0.42, 0.16]) if rng.random() < 0.6 else np.array([0.55, 0.52, 0.47]),
        bike_bands=np.array(info["bike"]).reshape(-1, 2))

    start_us = int(1533081600_000000 + log_index * 86_400_000_000 + 9 * 3_600_000_000
                   + (scene_index % SCENES_PER_LOG) * 90_000_000)
    world = SceneWorld(index=scene_index, name=f"synth-{scene_index:04d}", rig=rig, location=location,
                       log_index=log_index, start_us=start_us, road=road, ground=ground, lighting=lighting,
                       static=CuboidSet.empty(), actors=[], ego=ego, ego_tilt=ego_tilt, bands=bands,
                       duration=duration, seed=config.seed, furniture=furniture, info=info, sensors=sensors)
    world.actors = place_actors(world, config.objects_per_scene, scene_rng(config.seed, scene_index, 1),
                                ego_lane=ego_lane)
    world.finalize(geometry)
    return world

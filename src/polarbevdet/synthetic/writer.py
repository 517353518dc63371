"""The 13 nuScenes tables of a synthetic dataroot, plus `splits.json`, the map placeholder and provenance.

Records carry every official field (nuScenes schema v1.0; compare the real tables of fixture
nuscenes-real-a). Tokens are 32-hex md5 digests of (seed, table, ids), so the same configuration gives the
same tokens. As in real nuScenes, an `ego_pose` token equals the token of its `sample_data`, sample
timestamps equal their LIDAR_TOP timestamps, and there is one `calibrated_sensor` per log and channel.
Tables are written one record per line (valid JSON, diff-friendly, deterministic).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from polarbevdet.data.classes import ATTRIBUTES, LIDAR_CHANNEL, TABLE_NAMES
from polarbevdet.synthetic.catalog import ATTRIBUTE_DESCRIPTIONS, CATEGORIES, VISIBILITY_LEVELS
from polarbevdet.synthetic.camera_rig import load_rig
from polarbevdet.synthetic.config import SyntheticConfig
from polarbevdet.synthetic.frames import FrameAnnotations, FrameTiming, scene_time
from polarbevdet.synthetic.sensors import ego_quaternion
from polarbevdet.synthetic.world import SceneWorld

Record = dict


def sensor_filename(world: SceneWorld, channel: str, timestamp: int, seed: int) -> str:
    ext = "pcd.bin" if channel == LIDAR_CHANNEL else "jpg"
    return f"samples/{channel}/{log_name(world, seed)}__{channel}__{timestamp}.{ext}"


def log_name(world: SceneWorld, seed: int) -> str:
    day = np.datetime64(world.start_us - (world.start_us % 86_400_000_000), "us").astype("datetime64[D]")
    return f"{world.rig['vehicle']}-{day}-synth-s{seed}-log{world.log_index:04d}"


class TableWriter:
    """Accumulates the records of all scenes; `write(folder)` dumps the version folder."""

    def __init__(self, config: SyntheticConfig) -> None:
        self.config = config = config.validated()
        rig = load_rig(config.rig)
        self.sensor_channels: tuple[str, ...] = (*rig.channels, LIDAR_CHANNEL)  # the cameras, then LIDAR_TOP
        self.image_sizes = rig.image_sizes(config.resolution)  # channel -> (width, height)
        self.tables: dict[str, list[Record]] = {name: [] for name in TABLE_NAMES}
        self._logs: dict[int, Record] = {}
        self._maps: dict[str, Record] = {}
        self._calib: dict[tuple[int, str], str] = {}
        self.category_token = {name: self.token("category", name) for name, _ in CATEGORIES}
        self.attribute_token = {name: self.token("attribute", name) for name in ATTRIBUTES}
        self.sensor_token = {ch: self.token("sensor", ch) for ch in self.sensor_channels}
        self.tables["category"] = [{"token": self.category_token[n], "name": n, "description": d}
                                   for n, d in CATEGORIES]
        self.tables["attribute"] = [{"token": self.attribute_token[n], "name": n,
                                     "description": ATTRIBUTE_DESCRIPTIONS[n]} for n in ATTRIBUTES]
        self.tables["visibility"] = [{"description": f"visibility of whole object is between {int(lo * 100)} and "
                                                     f"{min(int(hi * 100), 100)}%", "token": tok, "level": lvl}
                                     for tok, lvl, lo, hi in VISIBILITY_LEVELS]
        self.tables["sensor"] = [{"token": self.sensor_token[ch], "channel": ch,
                                  "modality": "lidar" if ch == LIDAR_CHANNEL else "camera"}
                                 for ch in self.sensor_channels]

    def token(self, kind: str, *ids: object) -> str:
        key = "|".join([str(self.config.seed), kind, *map(str, ids)])
        return hashlib.md5(key.encode()).hexdigest()

    def tokens(self, kind: str, prefix: tuple, suffixes: list) -> list[str]:
        """`token(kind, *prefix, suffix)` for many suffixes (faster)."""
        base = hashlib.md5("|".join([str(self.config.seed), kind, *map(str, prefix), ""]).encode())
        out = []
        for suf in suffixes:
            h = base.copy()
            h.update(str(suf).encode())
            out.append(h.hexdigest())
        return out

    # -- per scene -----------------------------------------------------------------------------------
    def _log(self, world: SceneWorld) -> str:
        if world.log_index not in self._logs:
            name = log_name(world, self.config.seed)
            rec = {"token": self.token("log", world.log_index), "logfile": name, "vehicle": world.rig["vehicle"],
                   "date_captured": name.split("-synth")[0][len(world.rig["vehicle"]) + 1:],
                   "location": world.location}
            self._logs[world.log_index] = rec
            self.tables["log"].append(rec)
            m = self._maps.get(world.location)
            if m is None:
                tok = self.token("map", world.location)
                m = {"category": "semantic_prior", "token": tok, "filename": f"maps/{tok}.png", "log_tokens": []}
                self._maps[world.location] = m
                self.tables["map"].append(m)
            m["log_tokens"].append(rec["token"])
        return self._logs[world.log_index]["token"]

    def _calibrated(self, world: SceneWorld, channel: str) -> str:
        key = (world.log_index, channel)
        if key not in self._calib:
            cal = world.sensors[channel]
            tok = self.token("calibrated_sensor", world.log_index, channel)
            k = [] if cal.intrinsic is None else [list(map(float, r)) for r in cal.scaled_intrinsic(
                *self.image_sizes[channel])]
            self.tables["calibrated_sensor"].append({
                "token": tok, "sensor_token": self.sensor_token[channel], "translation": list(cal.translation),
                "rotation": list(cal.rotation), "camera_intrinsic": k})
            self._calib[key] = tok
        return self._calib[key]

    def add_scene(self, world: SceneWorld, timings: list[FrameTiming], annotations: list[FrameAnnotations],
                  description: str) -> None:
        log_token = self._log(world)
        scene_token = self.token("scene", world.index)
        sample_tokens = self.tokens("sample", (world.index,), list(range(len(timings))))
        for k, (tok, tim) in enumerate(zip(sample_tokens, timings)):
            self.tables["sample"].append({
                "token": tok, "timestamp": tim.lidar_us, "prev": sample_tokens[k - 1] if k else "",
                "next": sample_tokens[k + 1] if k + 1 < len(timings) else "", "scene_token": scene_token})
        for channel in self.sensor_channels:
            calib = self._calibrated(world, channel)
            width, height = self.image_sizes.get(channel, (0, 0))
            sd_tokens = self.tokens("sample_data", (world.index,), [f"{k}|{channel}" for k in range(len(timings))])
            stamps = [tim.lidar_us if channel == LIDAR_CHANNEL else tim.camera_us[channel] for tim in timings]
            x, y, yaw, pitch, roll = world.ego_pose(np.array([scene_time(world, ts) for ts in stamps]))
            quats = ego_quaternion(yaw, pitch, roll).tolist()
            xs, ys = x.tolist(), y.tolist()
            for k, ts in enumerate(stamps):
                self.tables["ego_pose"].append({"token": sd_tokens[k], "timestamp": ts, "rotation": quats[k],
                                                "translation": [xs[k], ys[k], 0.0]})
                is_cam = channel != LIDAR_CHANNEL
                self.tables["sample_data"].append({
                    "token": sd_tokens[k], "sample_token": sample_tokens[k], "ego_pose_token": sd_tokens[k],
                    "calibrated_sensor_token": calib, "timestamp": ts, "fileformat": "jpg" if is_cam else "pcd",
                    "is_key_frame": True, "height": height if is_cam else 0, "width": width if is_cam else 0,
                    "filename": sensor_filename(world, channel, ts, self.config.seed),
                    "prev": sd_tokens[k - 1] if k else "", "next": sd_tokens[k + 1] if k + 1 < len(timings) else ""})
        self._annotations(world, sample_tokens, annotations)
        self.tables["scene"].append({
            "token": scene_token, "log_token": log_token, "nbr_samples": len(timings),
            "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1], "name": world.name,
            "description": description})

    def _annotations(self, world: SceneWorld, sample_tokens: list[str], frames: list[FrameAnnotations]) -> None:
        chains: dict[int, list[int]] = {}  # actor -> positions of its records, in time order
        records: list[Record] = []
        inst: dict[int, str] = {}
        att = self.attribute_token
        for k, fa in enumerate(frames):
            sample_token = sample_tokens[k]
            actors = fa.actor.tolist()
            ann_tokens = self.tokens("sample_annotation", (world.index, k), actors)
            for actor, tok, tr, size, rot, attr, nl, nr, vis in zip(
                    actors, ann_tokens, fa.translation.tolist(), fa.size_wlh.tolist(), fa.rotation.tolist(),
                    fa.attribute, fa.num_lidar_pts.tolist(), fa.num_radar_pts.tolist(), fa.visibility):
                chains.setdefault(actor, []).append(len(records))
                if actor not in inst:
                    inst[actor] = self.token("instance", world.index, actor)
                records.append({
                    "token": tok, "sample_token": sample_token, "instance_token": inst[actor], "visibility_token": vis,
                    "attribute_tokens": [att[attr]] if attr else [], "translation": tr, "size": size,
                    "rotation": rot, "prev": "", "next": "", "num_lidar_pts": nl, "num_radar_pts": nr})
        for actor in sorted(chains):
            pos = chains[actor]
            for i, p in enumerate(pos):
                if i:
                    records[p]["prev"] = records[pos[i - 1]]["token"]
                if i + 1 < len(pos):
                    records[p]["next"] = records[pos[i + 1]]["token"]
            self.tables["instance"].append({
                "token": inst[actor],
                "category_token": self.category_token[world.actors[actor].category], "nbr_annotations": len(pos),
                "first_annotation_token": records[pos[0]]["token"], "last_annotation_token": records[pos[-1]]["token"]})
        self.tables["sample_annotation"].extend(records)

    # -- output --------------------------------------------------------------------------------------
    def take_scene_chunks(self) -> tuple[dict[str, str], dict[str, list[Record]]]:
        """Encode and clear the per-scene tables; also return the global records made so far (log, map,
        calibrated_sensor) so that another writer can merge them."""
        chunks = {name: encode_records(self.tables[name]) for name in SCENE_TABLES}
        for name in SCENE_TABLES:
            self.tables[name] = []
        return chunks, {name: self.tables[name] for name in ("log", "map", "calibrated_sensor")}

    def merge_globals(self, other: dict[str, list[Record]]) -> None:
        """Add log / map / calibrated_sensor records of another writer (same config) not yet present."""
        for name in ("log", "calibrated_sensor"):
            have = {r["token"] for r in self.tables[name]}
            self.tables[name].extend(r for r in other[name] if r["token"] not in have)
        maps = {m["token"]: m for m in self.tables["map"]}
        for m in other["map"]:
            if m["token"] not in maps:
                maps[m["token"]] = {**m, "log_tokens": list(m["log_tokens"])}
                self.tables["map"].append(maps[m["token"]])
            else:
                maps[m["token"]]["log_tokens"].extend(t for t in m["log_tokens"]
                                                      if t not in maps[m["token"]]["log_tokens"])

    def write_globals(self, root: Path, splits: dict[str, list[str]]) -> None:
        version_dir = root / self.config.version
        version_dir.mkdir(parents=True, exist_ok=True)
        for name in TABLE_NAMES:
            if name not in SCENE_TABLES:
                with open(version_dir / f"{name}.json", "w", encoding="utf-8") as fh:
                    fh.write(wrap_chunks([encode_records(self.tables[name])]))
        (version_dir / "splits.json").write_text(json.dumps(splits, indent=1) + "\n", encoding="utf-8")
        (root / "maps").mkdir(exist_ok=True)
        for m in self.tables["map"]:
            (root / m["filename"]).write_bytes(MAP_PLACEHOLDER_PNG)


SCENE_TABLES = ("scene", "sample", "sample_data", "ego_pose", "sample_annotation", "instance")
def encode_records(records: list[Record]) -> str:
    """Records as JSON objects, one per line, joined by ',\n' (no brackets).

    One C-accelerated `json.dumps` of the whole list, then a line break between records: records are flat
    (no nested objects) and their strings never contain '}, {', so the split is exact.
    """
    if not records:
        return ""
    text = json.dumps(records, ensure_ascii=True, allow_nan=False)
    return text[1:-1].replace("}, {", "},\n{")


def wrap_chunks(chunks: list[str]) -> str:
    body = ",\n".join(c for c in chunks if c)
    return "[\n" + body + "\n]\n" if body else "[]\n"


class TableStream:
    """The per-scene tables written chunk by chunk (scene order), so memory stays flat for any size."""

    def __init__(self, version_dir: Path) -> None:
        version_dir.mkdir(parents=True, exist_ok=True)
        self._files = {name: open(version_dir / f"{name}.json", "w", encoding="utf-8") for name in SCENE_TABLES}
        self._empty = {name: True for name in SCENE_TABLES}
        self.counts = {name: 0 for name in SCENE_TABLES}

    def append(self, chunks: dict[str, str]) -> None:
        for name, text in chunks.items():
            if not text:
                continue
            fh = self._files[name]
            fh.write("[\n" if self._empty[name] else ",\n")
            fh.write(text)
            self._empty[name] = False
            self.counts[name] += text.count("\n") + 1

    def close(self) -> None:
        for name, fh in self._files.items():
            fh.write("[]\n" if self._empty[name] else "\n]\n")
            fh.close()


def _placeholder_png() -> bytes:
    """A 16 x 16 black greyscale PNG (the devkit only checks that the map file exists)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    raw = b"".join(b"\x00" + b"\x00" * 16 for _ in range(16))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 16, 16, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


MAP_PLACEHOLDER_PNG = _placeholder_png()

"""Which records make each key-frame sample: the samples of the chosen scenes and their key-frame sample_data.

`camera_rig` names the cameras of a dataroot in slot order (table sensor, modality camera: the nuScenes six in
`CAMERA_CHANNELS` order, the authors' order; other channels after them in table order), or checks an explicit
list (`prepare-data --cameras`). `select_samples` picks the samples of the chosen scenes (sample-table order)
and knows each calibrated sensor's slot (slot 0 = LIDAR_TOP, slots 1..N = the rig's cameras); `KeyFrames` holds,
for every selected sample and sensor slot, the key-frame sample_data record (the devkit's `sample['data']`: if a
channel has several, the last in table order) with its calibration row and the ego pose at its own timestamp,
as columns. `reference_key_frames` builds them from the dict tables with a one-line error for every malformed
record (the reference); `key_frames.KeyFrameTables.key_frames` is the fast path, which equals it or declines.
`samples.sample_arrays` turns them into the info columns.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import chain, repeat
from operator import itemgetter
from typing import Any, Sequence

import numpy as np

from polarbevdet.data.classes import CAMERA_CHANNELS, LIDAR_CHANNEL
from polarbevdet.data.infofiles.info_columns import bytes_array
from polarbevdet.data.nuscenes.tables import NuScenesTables, all_plain_relative, check_relative_name
from polarbevdet.errors import UserError

MAX_MISSING_LISTED = 5


def float_rows(values: list[Any], width: int, what: list[str], field: str) -> np.ndarray:
    """Stack lists of `width` numbers into (n, width) float64; a one-line error names the first bad one."""
    if not values:
        return np.zeros((0, width))
    try:
        if set(map(type, values)) == {list} and set(map(len, values)) == {width}:  # one C-level pass
            arr = np.fromiter(chain.from_iterable(values), dtype=np.float64, count=width * len(values))
            arr = arr.reshape(-1, width)
        else:
            arr = np.array(values, dtype=np.float64)
        if arr.shape == (len(values), width) and np.isfinite(arr).all():
            return arr
    except (TypeError, ValueError, OverflowError):
        pass
    for v, w in zip(values, what):
        try:
            ok = np.asarray(v, dtype=np.float64).shape == (width,) and np.isfinite(np.asarray(v, np.float64)).all()
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise UserError(f"{w} field '{field}' = {v!r}: expected {width} finite numbers")
    raise UserError(f"field '{field}': expected {width} finite numbers")  # pragma: no cover


def default_camera_order(channels: Sequence[str]) -> tuple[str, ...]:
    """Slot order of a rig's camera channels (given in table order): the nuScenes cameras first, in
    `CAMERA_CHANNELS` order (the authors' order, so a nuScenes rig gives exactly the six slots it always had),
    then any other channel in the order given."""
    names = list(dict.fromkeys(channels))
    return tuple([c for c in CAMERA_CHANNELS if c in names] + [c for c in names if c not in CAMERA_CHANNELS])


def camera_rig(tables: NuScenesTables, cameras: Sequence[str] | None = None) -> tuple[str, ...]:
    """The camera channels of the dataroot in slot order: the channels of table sensor with modality "camera"
    that a calibrated_sensor record names (`default_camera_order`), or `cameras` (that order, each one such a
    channel; the others are then ignored, as radars are)."""
    for name in ("sensor", "calibrated_sensor"):
        tables.index(name)  # every record a dict with a unique token
    channel = {s["token"]: tables.field("sensor", s, "channel") for s in tables.table("sensor")}
    used = {tables.field("calibrated_sensor", c, "sensor_token") for c in tables.table("calibrated_sensor")}
    found = [channel[s["token"]] for s in tables.table("sensor")
             if s["token"] in used and tables.field("sensor", s, "modality") == "camera"
             and type(channel[s["token"]]) is str]
    if cameras is None:
        return default_camera_order(found)
    cameras = list(cameras)
    available = ", ".join(default_camera_order(found)) or "none"
    if not cameras:
        raise UserError(f"camera list is empty: name at least one camera of {tables.table_dir} ({available})")
    for ch in cameras:
        if ch not in found:
            raise UserError(f"camera {ch!r} is not a camera channel of table sensor in {tables.table_dir} "
                            f"(its cameras: {available})")
    repeated = [ch for i, ch in enumerate(cameras) if ch in cameras[:i]]
    if repeated:
        raise UserError(f"camera list names {repeated[0]!r} twice")
    return tuple(cameras)


@dataclass
class Selection:
    """The samples of the chosen scenes, and what picking their key frames needs."""

    sample_recs: list[dict]  # S sample records in table order
    scene_names: list[str]  # S
    row_of: dict[str, int]  # sample token -> row among sample_recs
    sample_index: dict[str, int]  # every sample token -> its position in table sample
    cs_slot: dict[str, int | None]  # calibrated_sensor token -> slot (None: radar and other channels)
    camera_channels: tuple[str, ...] = CAMERA_CHANNELS  # the rig: the cameras of slots 1..N

    @property
    def slot_names(self) -> tuple[str, ...]:
        """Slot 0 = LIDAR_TOP, slots 1..N = the rig's cameras."""
        return (LIDAR_CHANNEL, *self.camera_channels)

    @property
    def num_slots(self) -> int:
        return 1 + len(self.camera_channels)


def select_samples(tables: NuScenesTables, scenes: Sequence[str] | None,
                   cameras: Sequence[str] | None = None) -> Selection:
    """The samples of `scenes` (all if None) and the slots of the rig (`camera_rig(tables, cameras)`)."""
    rig = camera_rig(tables, cameras)
    slot_of = {ch: i for i, ch in enumerate((LIDAR_CHANNEL, *rig))}
    for name in ("scene", "sample", "sensor", "calibrated_sensor"):
        tables.index(name)  # every record a dict with a unique token (free when prepare-data indexed them)
    scene_tab = tables.table("scene")
    name_of: dict[str, str] = {s["token"]: tables.field("scene", s, "name") for s in scene_tab}
    if scenes is None:
        wanted = set(name_of)
    else:
        scenes = list(scenes)
        known = set(name_of.values())
        missing = [s for s in scenes if s not in known]
        if missing:
            raise UserError(f"scene(s) {', '.join(map(repr, missing[:MAX_MISSING_LISTED]))} not in table scene "
                            f"of {tables.table_dir}")
        keep = set(scenes)
        wanted = {tok for tok, name in name_of.items() if name in keep}

    sample_index = tables.index("sample")
    sample_recs, scene_names = [], []
    for rec in tables.table("sample"):
        stok = tables.field("sample", rec, "scene_token")
        if type(stok) is not str or stok not in name_of:
            tables.follow("sample", rec, "scene_token", "scene")  # dangling -> one-line error
        if stok in wanted:
            for f in ("prev", "next"):
                ref = tables.field("sample", rec, f)
                if ref != "" and (type(ref) is not str or ref not in sample_index):
                    tables.follow("sample", rec, f, "sample")
            ts = tables.field("sample", rec, "timestamp")
            if not isinstance(ts, int) or isinstance(ts, bool):
                raise UserError(f"table sample: record {rec['token']} field 'timestamp' = {ts!r}: expected µs (int)")
            sample_recs.append(rec)
            scene_names.append(name_of[stok])

    # calibrated_sensor token -> slot (None for radar and other channels).
    sensor_channel = {s["token"]: tables.field("sensor", s, "channel") for s in tables.table("sensor")}
    cs_slot: dict[str, int | None] = {}
    for cs in tables.table("calibrated_sensor"):
        st = tables.field("calibrated_sensor", cs, "sensor_token")
        if type(st) is not str or st not in sensor_channel:
            tables.follow("calibrated_sensor", cs, "sensor_token", "sensor")
        channel = sensor_channel[st]
        cs_slot[cs["token"]] = slot_of.get(channel) if type(channel) is str else None

    row_of = {rec["token"]: i for i, rec in enumerate(sample_recs)}
    return Selection(sample_recs, scene_names, row_of, sample_index, cs_slot, rig)


def _picked(tables: NuScenesTables, sel: Selection) -> list[dict | None]:
    """The S * (1 + N) key-frame sample_data records of the selected samples (slot order of `sel.slot_names`)."""
    for name in ("sample_data", "ego_pose"):
        tables.index(name)  # every record a dict with a unique token
    row_of, sample_index, cs_slot, num_slots = sel.row_of, sel.sample_index, sel.cs_slot, sel.num_slots
    picked: list[dict | None] = [None] * (len(sel.sample_recs) * num_slots)
    for sd in tables.table("sample_data"):
        try:
            if not sd["is_key_frame"]:
                continue
            st = sd["sample_token"]
            cst = sd["calibrated_sensor_token"]
        except (KeyError, TypeError):
            for f in ("is_key_frame", "sample_token", "calibrated_sensor_token"):
                tables.field("sample_data", sd, f)
            raise
        if type(st) is not str or type(cst) is not str:
            tables.follow("sample_data", sd, "sample_token" if type(st) is not str else "calibrated_sensor_token",
                          "sample" if type(st) is not str else "calibrated_sensor")
        row = row_of.get(st)
        if row is None:
            if st not in sample_index:
                tables.follow("sample_data", sd, "sample_token", "sample")
            continue
        slot = cs_slot.get(cst, -1)
        if slot == -1:
            tables.follow("sample_data", sd, "calibrated_sensor_token", "calibrated_sensor")
        if slot is not None:
            picked[row * num_slots + slot] = sd  # last key frame of a channel wins, as in the devkit
    return picked


@dataclass
class KeyFrames:
    """The key-frame sample_data records of the selected samples (one per sample and sensor slot, row-major) with
    their calibration and the ego pose at their own timestamp, as columns; `key_frames.KeyFrameTables.key_frames`
    builds the same from the text of the tables."""

    slots: np.ndarray  # K  int64  row * (1 + N) + slot (`Selection.slot_names`), increasing
    tokens: np.ndarray  # K  'S' sample_data tokens
    filenames: np.ndarray  # K  'S' (UTF-8) normalised by `tables.check_relative_name`
    timestamps: np.ndarray  # K  int64 µs
    widths: np.ndarray  # K  int64 pixels (0 when absent)
    heights: np.ndarray  # K  int64
    calibrated_sensor_rows: np.ndarray  # K  int64 rows of table calibrated_sensor
    ego_rotation: np.ndarray  # K, 4  w, x, y, z (finite)
    ego_translation: np.ndarray  # K, 3
    what: Any  # what[k]: 'table sample_data: record TOKEN' (for messages)
    ego_what: Any  # the same for the ego poses


def reference_key_frames(tables: NuScenesTables, sel: Selection, check_files: bool) -> KeyFrames:
    """`KeyFrames` from the dict tables, with a one-line error for every malformed record."""
    picked = _picked(tables, sel)
    flat: list[dict] = []
    slots: list[int] = []
    num_slots, names = sel.num_slots, sel.slot_names
    for row, rec in enumerate(sel.sample_recs):
        base = row * num_slots
        if picked[base] is None:
            raise UserError(f"table sample_data: sample {rec['token']} has no key-frame {LIDAR_CHANNEL} record")
        for slot in range(num_slots):
            sd = picked[base + slot]
            if sd is None:
                if check_files:
                    raise UserError(f"table sample_data: sample {rec['token']} has no key-frame {names[slot]} record "
                                    f"(needed for images; --tables-only skips cameras, --cameras chooses them)")
                continue
            flat.append(sd)
            slots.append(base + slot)
    cs_rows = _follow_all(tables, flat, "calibrated_sensor_token", "calibrated_sensor")
    ep_table = tables.table("ego_pose")
    ep_recs = [ep_table[i] for i in _follow_all(tables, flat, "ego_pose_token", "ego_pose")]
    what, ep_what = RecordNames("sample_data", flat), RecordNames("ego_pose", ep_recs)
    stamps = _values(tables, "sample_data", flat, "timestamp")
    widths = [w or 0 for w in map(dict.get, flat, repeat("width"))]
    heights = [h or 0 for h in map(dict.get, flat, repeat("height"))]
    if not set(map(type, stamps)) <= {int}:
        k = next(k for k, t in enumerate(stamps) if type(t) is not int)
        raise UserError(f"{what[k]} field 'timestamp' = {stamps[k]!r}: expected µs (int)")
    if not (set(map(type, widths)) | set(map(type, heights)) <= {int} and min(widths, default=0) >= 0
            and min(heights, default=0) >= 0):
        k = next(k for k, (w, h) in enumerate(zip(widths, heights))
                 if not (type(w) is int and type(h) is int and w >= 0 and h >= 0))
        raise UserError(f"{what[k]} fields 'width'/'height' = {(widths[k], heights[k])!r}: expected pixels (int)")
    names = _values(tables, "sample_data", flat, "filename")
    if not all_plain_relative(names):  # normalise the others (or name the bad one)
        names = [check_relative_name(nm, lambda k=k: f"{what[k]} field 'filename'", dataroot=tables.dataroot)
                 for k, nm in enumerate(names)]
    return KeyFrames(
        slots=np.asarray(slots, dtype=np.int64).reshape(-1), tokens=bytes_array([sd["token"] for sd in flat]),
        filenames=bytes_array(names), timestamps=np.asarray(stamps, dtype=np.int64).reshape(-1),
        widths=np.asarray(widths, dtype=np.int64).reshape(-1), heights=np.asarray(heights, dtype=np.int64).reshape(-1),
        calibrated_sensor_rows=np.asarray(cs_rows, dtype=np.int64).reshape(-1),
        ego_rotation=float_rows(_values(tables, "ego_pose", ep_recs, "rotation"), 4, ep_what, "rotation"),
        ego_translation=float_rows(_values(tables, "ego_pose", ep_recs, "translation"), 3, ep_what, "translation"),
        what=what, ego_what=ep_what)


class RecordNames:
    """Lazy 'table T: record TOKEN' labels for error messages (built only when one is needed)."""

    def __init__(self, table: str, records: list[dict]) -> None:
        self.table, self.records = table, records

    def __getitem__(self, i: int) -> str:
        return f"table {self.table}: record {self.records[i].get('token', '?')}"

    def __iter__(self):
        return (self[i] for i in range(len(self.records)))


def _values(tables: NuScenesTables, table: str, records: list[dict], field: str) -> list[Any]:
    """`tables.field(table, r, field)` of many records (one C-level pass; the slow path names a missing one)."""
    try:
        return list(map(itemgetter(field), records))
    except KeyError:
        return [tables.field(table, r, field) for r in records]


def _follow_all(tables: NuScenesTables, records: list[dict], field: str, target: str) -> list[int]:
    """`tables.follow` for many records at once: the rows of table `target` they name (one dict lookup each; the
    slow path names the bad one)."""
    index = tables.index(target)
    try:  # a C-level pass
        return list(map(index.__getitem__, map(itemgetter(field), records)))
    except (KeyError, TypeError):
        for r in records:
            tables.follow("sample_data", r, field, target)
        raise

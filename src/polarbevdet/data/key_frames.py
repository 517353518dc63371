"""Fast path of the key frames for `prepare-data`: tables `sample_data` and `ego_pose` as typed records, no dicts.

`samples._key_frames` is the reference (dict tables, a one-line error for every malformed record). Here the two
largest tables after `sample_annotation` (a third of a million records each on trainval) are decoded by msgspec
into slotted structs under the schema of `table_schema` (every field present, of its JSON type; no other field;
the ':' count proves no key repeats) — a third of the memory of dicts and no per-record Python code — and the
key frames of the selected samples are picked and joined with C-level passes. The rule is the same: the last
key-frame record of each (sample, channel) in table order, its calibration and the ego pose at its own timestamp.
Whenever anything is unusual (a table the strict decode refuses, a repeated token, a dangling reference, a sample
without its LIDAR_TOP key frame, a missing camera when files are checked, a negative image size, a non-finite pose)
the result is None and the caller takes the reference path, which gives the same result or names the problem
(tests/data/test_key_frames.py).
"""

from __future__ import annotations

import mmap
from dataclasses import dataclass
from itertools import chain, compress, repeat
from operator import attrgetter
from pathlib import Path
import msgspec
import numpy as np

from polarbevdet.data.samples import NUM_SLOTS, KeyFrames, Selection
from polarbevdet.data.tables import NuScenesTables
from polarbevdet.utils.strict_json import count_colons


class _SampleData(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    token: str
    sample_token: str
    ego_pose_token: str
    calibrated_sensor_token: str
    timestamp: int
    fileformat: str
    is_key_frame: bool
    height: int
    width: int
    filename: str
    prev: str
    next: str


class _EgoPose(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    token: str
    timestamp: int
    rotation: tuple[float, float, float, float]
    translation: tuple[float, float, float]


class _Labels:
    """Lazy 'table T: record TOKEN' labels for messages."""

    def __init__(self, table: str, tokens: list[str]) -> None:
        self.table, self.tokens = table, tokens

    def __getitem__(self, k: int) -> str:
        return f"table {self.table}: record {self.tokens[k]}"


def _decode(path: Path, record: type) -> list | None:
    """The records of one table under `record`, or None (unreadable, refused, a repeated key or token). The text
    is memory-mapped (the page cache's own pages, no copy of a 100 MB file)."""
    try:
        with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            recs = msgspec.json.decode(data, type=list[record])
            colons = count_colons(data)
    except (OSError, ValueError, msgspec.DecodeError, msgspec.ValidationError, RecursionError):
        return None  # unreadable or empty (cannot be mapped), refused: the strict reader names it
    if colons != len(record.__struct_fields__) * len(recs):
        return None  # a repeated key, or a ':' inside a string: the strict reader decides
    if len(set(map(attrgetter("token"), recs))) != len(recs):
        return None
    return recs


@dataclass
class KeyFrameTables:
    """Tables sample_data and ego_pose as typed records (`read`), and the key frames of a selection from them."""

    sample_data: list[_SampleData]
    ego_pose: list[_EgoPose]

    @classmethod
    def read(cls, table_dir: str | Path) -> "KeyFrameTables | None":
        """Both tables of `table_dir`, or None when either is not as the module docstring says."""
        sample_data = _decode(Path(table_dir) / "sample_data.json", _SampleData)
        ego_pose = _decode(Path(table_dir) / "ego_pose.json", _EgoPose) if sample_data is not None else None
        return cls(sample_data, ego_pose) if ego_pose is not None else None

    def key_frames(self, tables: NuScenesTables, sel: Selection, check_files: bool) -> KeyFrames | None:
        """`samples._key_frames(tables, sel, check_files)` from the typed records, or None (module docstring)."""
        n = len(sel.sample_recs)
        key = list(compress(self.sample_data, map(attrgetter("is_key_frame"), self.sample_data)))
        sample_tokens = list(map(attrgetter("sample_token"), key))
        rows = np.fromiter(map(sel.row_of.get, sample_tokens, repeat(-1)), dtype=np.int64, count=len(key))
        if not all(map(sel.sample_index.__contains__, (sample_tokens[i] for i in np.flatnonzero(rows < 0)))):
            return None  # a dangling sample token
        slot_code = {t: (-1 if s is None else s) for t, s in sel.cs_slot.items()}  # -1: not a key-frame sensor
        cs_tokens = list(map(attrgetter("calibrated_sensor_token"), key))
        slots = np.fromiter(map(slot_code.get, cs_tokens, repeat(-2)), dtype=np.int64, count=len(key))
        if (slots == -2).any():
            return None  # a dangling calibrated_sensor token
        use = np.flatnonzero((rows >= 0) & (slots >= 0))
        picked = np.full(n * NUM_SLOTS, -1, dtype=np.int64)
        np.maximum.at(picked, rows[use] * NUM_SLOTS + slots[use], use)  # the last key frame of a channel wins
        if n and (picked[0::NUM_SLOTS] < 0).any():
            return None  # a sample without its LIDAR_TOP key frame: the reference names it
        if check_files and (picked < 0).any():
            return None  # a camera is missing
        flat = np.flatnonzero(picked >= 0)  # row-major, slot order
        recs = list(map(key.__getitem__, picked[flat].tolist()))
        widths = list(map(attrgetter("width"), recs))
        heights = list(map(attrgetter("height"), recs))
        if min(widths, default=0) < 0 or min(heights, default=0) < 0:
            return None
        ep_pos = dict(zip(map(attrgetter("token"), self.ego_pose), range(len(self.ego_pose))))
        ep_rows = list(map(ep_pos.get, map(attrgetter("ego_pose_token"), recs)))
        if None in ep_rows:
            return None  # a dangling ego_pose token
        poses = list(map(self.ego_pose.__getitem__, ep_rows))
        k = len(recs)
        rotation = np.fromiter(chain.from_iterable(map(attrgetter("rotation"), poses)), np.float64, 4 * k).reshape(k, 4)
        translation = np.fromiter(chain.from_iterable(map(attrgetter("translation"), poses)), np.float64,
                                  3 * k).reshape(k, 3)
        if not (np.isfinite(rotation).all() and np.isfinite(translation).all()):
            return None
        cs_index = tables.index("calibrated_sensor")
        tokens = list(map(attrgetter("token"), recs))
        return KeyFrames(
            slots=flat.tolist(), tokens=tokens, filenames=list(map(attrgetter("filename"), recs)),
            timestamps=list(map(attrgetter("timestamp"), recs)), widths=widths, heights=heights,
            calibrated_sensor_rows=np.fromiter(map(cs_index.__getitem__, map(attrgetter("calibrated_sensor_token"), recs)),
                                               dtype=np.int64, count=k),
            ego_rotation=rotation, ego_translation=translation, what=_Labels("sample_data", tokens),
            ego_what=_Labels("ego_pose", [p.token for p in poses]))


"""Fast path of the key frames for `prepare-data`: tables `sample_data` and `ego_pose` as columns, no dicts.

`selection.reference_key_frames` is the reference (dict tables, a one-line error for every malformed record). Here the two
largest tables after `sample_annotation` (a third of a million records each on the bench, ten times that on
trainval) are read at the text level (`table_text`), in chunks of whole records: msgspec checks every record
under the schema of `table_schema` (every field present, of its JSON type; no other field) and gives the numbers,
numpy reads the tokens (32 lowercase hex digits, as numeric keys) and the file names from the text. Only the key
frames keep their columns; no Python object is made per record. The key frames of the selected samples are then
picked and joined with sorted keys (`annotation_join.KeyIndex`). The rule is the reference's: the last key-frame
record of each (sample, channel) in table order, its calibration and the ego pose at its own timestamp.
Whenever anything is unusual (a table the strict decode refuses, a token that is not hex, a repeated token, a
dangling reference, a sample without its LIDAR_TOP key frame, a missing camera when files are checked, a negative
image size, a non-finite pose, a file name that is not plain) the result is None and the caller takes the
reference path, which gives the same result or names the problem (tests/data/test_key_frames.py).
"""

from __future__ import annotations

import mmap
from dataclasses import dataclass
from itertools import chain
from operator import attrgetter
from pathlib import Path
from typing import Callable

import msgspec
import numpy as np

from polarbevdet.data.nuscenes.fast.annotation_join import KeyIndex, hex_tokens, unique_upper
from polarbevdet.data.nuscenes.selection import KeyFrames, Selection
from polarbevdet.data.nuscenes.fast.table_text import TableText, chunk, chunk_bounds, hex_keys
from polarbevdet.data.nuscenes.tables import NuScenesTables, all_plain_relative

SAMPLE_DATA_FIELDS = ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp", "fileformat",
                      "is_key_frame", "height", "width", "filename", "prev", "next")
_SAMPLE_DATA_TEXT = ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "fileformat", "filename",
                     "prev", "next")
EGO_POSE_FIELDS = ("token", "timestamp", "rotation", "translation")
CHUNK_BYTES = 16 << 20  # text per scan: its numpy temporaries stay small


class _SampleData(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    token: msgspec.Raw
    sample_token: msgspec.Raw
    ego_pose_token: msgspec.Raw
    calibrated_sensor_token: msgspec.Raw
    timestamp: int
    fileformat: msgspec.Raw
    is_key_frame: bool
    height: int
    width: int
    filename: msgspec.Raw
    prev: msgspec.Raw
    next: msgspec.Raw


class _EgoPose(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    token: msgspec.Raw
    timestamp: int
    rotation: tuple[float, float, float, float]
    translation: tuple[float, float, float]


class _Labels:
    """Lazy 'table T: record TOKEN' labels for messages, of 'S' tokens or of their (K, 2) `hex_keys`."""

    def __init__(self, table: str, tokens: np.ndarray) -> None:
        self.table, self.tokens = table, tokens

    def __getitem__(self, k: int) -> str:
        t = self.tokens[k]
        token = t.decode() if isinstance(t, bytes) else "".join(f"{int(half):016x}" for half in t)
        return f"table {self.table}: record {token}"


def _chunks(path: Path, read: Callable[[TableText], dict | None], fields: tuple[str, ...],
            text_fields: tuple[str, ...]) -> dict[str, np.ndarray] | None:
    """`read` of each chunk of whole records of the table at `path`, its columns concatenated; None when the file
    cannot be mapped or any chunk is refused. The text is a private memory map (the page cache's pages; patched
    in place where the chunks are cut)."""
    try:
        with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_COPY) as data:
            bounds = chunk_bounds(data, max(1, len(data) // CHUNK_BYTES))
            if bounds is None:
                return None
            parts = []
            for j in range(len(bounds) - 1):
                text = TableText.scan(chunk(data, bounds, j), fields, text_fields)
                parts.append(read(text) if text is not None else None)
                del text
                if parts[-1] is None:
                    return None
    except (OSError, ValueError):
        return None  # unreadable or empty (cannot be mapped): the strict reader names it
    return {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}


def _sample_data_chunk(text: TableText) -> dict[str, np.ndarray] | None:
    """The columns of one chunk of sample_data: every token's key (uniqueness), the key frames' fields."""
    numbers = np.empty((text.n, 4), dtype=np.int64)  # timestamp, is_key_frame, height, width

    def take(recs: list, rows: slice) -> None:
        numbers[rows] = np.fromiter(chain.from_iterable(map(attrgetter("timestamp", "is_key_frame", "height", "width"),
                                                            recs)), dtype=np.int64, count=4 * len(recs)).reshape(-1, 4)

    if not text.decode(_SampleData, take):
        return None
    if any(text.strings(f) is None for f in ("fileformat", "prev", "next")):
        return None  # strings, as the schema says (their values are not used)
    key = numbers[:, 1] != 0
    tokens = {"token": text.tokens("token")}  # every record's (tokens are unique); the references of key frames only
    tokens.update({f: text.tokens(f, rows=key) for f in ("sample_token", "ego_pose_token", "calibrated_sensor_token")})
    names = text.strings("filename")
    if names is None or any(t is None for t in tokens.values()):
        return None
    first, size = names[0][key], names[1][key]
    return {"token_key": tokens["token"][0], "key_digits": tokens["token"][1][key],
            **{f"{f}_key": tokens[f][0] for f in ("sample_token", "ego_pose_token", "calibrated_sensor_token")},
            "timestamp": numbers[key, 0], "height": numbers[key, 2], "width": numbers[key, 3],
            "filename": _string_array(text, first, size)}


def _string_array(text: TableText, first: np.ndarray, size: np.ndarray) -> np.ndarray:
    """The strings at `first` of lengths `size` (UTF-8, no NUL: JSON has none raw) as one 'S' array."""
    width = max(1, int(size.max(initial=0)))
    out = np.zeros(len(first), dtype=f"S{width}")
    near_end = first + width > text.a.size  # whose window would leave the text
    inside = np.flatnonzero(~near_end)
    if inside.size:
        chars = text.window(width)[first[inside]]  # K, width
        chars[np.arange(width) >= size[inside, None]] = 0
        out[inside] = chars.view(f"S{width}").reshape(-1)
    for k in np.flatnonzero(near_end).tolist():
        out[k] = text.a[first[k]:first[k] + size[k]].tobytes()
    return out


def _ego_pose_chunk(text: TableText) -> dict[str, np.ndarray] | None:
    poses = np.empty((text.n, 7))  # rotation w, x, y, z; translation

    def take(recs: list, rows: slice) -> None:
        nested = chain.from_iterable(map(attrgetter("rotation", "translation"), recs))
        poses[rows] = np.fromiter(chain.from_iterable(nested), dtype=np.float64, count=7 * len(recs)).reshape(-1, 7)

    if not text.decode(_EgoPose, take):
        return None
    tokens = text.tokens("token")
    if tokens is None:
        return None
    return {"token_key": tokens[0], "rotation": poses[:, :4], "translation": poses[:, 4:]}


def ego_pose_columns(table_dir: str | Path) -> dict[str, np.ndarray] | None:
    """Table ego_pose of `table_dir` as columns: `token_key` (E, 2) `hex_keys`, `rotation` (E, 4) w, x, y, z,
    `translation` (E, 3); None when it is not as the module docstring says."""
    return _chunks(Path(table_dir) / "ego_pose.json", _ego_pose_chunk, EGO_POSE_FIELDS, ("token",))


@dataclass
class KeyFrameTables:
    """Tables sample_data (its key-frame records) and ego_pose as columns (`read`), and the key frames of a
    selection from them."""

    sample_data: dict[str, np.ndarray]  # token_key (all records); the key frames' key_digits, *_key, numbers, filename
    ego_pose: KeyIndex  # by token
    ego_rotation: np.ndarray  # E, 4
    ego_translation: np.ndarray  # E, 3

    @classmethod
    def read(cls, table_dir: str | Path, *,
             ego_pose: Callable[[], dict[str, np.ndarray] | None] | None = None) -> "KeyFrameTables | None":
        """Both tables of `table_dir`, or None when either is not as the module docstring says. `ego_pose`: gives
        `ego_pose_columns(table_dir)` computed elsewhere (`prepare-data`'s forked child reads that table while
        this process reads sample_data)."""
        sample_data = _chunks(Path(table_dir) / "sample_data.json", _sample_data_chunk, SAMPLE_DATA_FIELDS,
                              _SAMPLE_DATA_TEXT)
        if sample_data is None or not unique_upper(sample_data.pop("token_key")):
            return None  # a repeated sample_data token
        ego = ego_pose() if ego_pose is not None else ego_pose_columns(table_dir)
        if ego is None:
            return None
        ego_pose = KeyIndex(ego["token_key"])
        if not ego_pose.unique:
            return None
        return cls(sample_data, ego_pose, ego["rotation"], ego["translation"])

    def key_frames(self, tables: NuScenesTables, sel: Selection, check_files: bool) -> KeyFrames | None:
        """`selection.reference_key_frames(tables, sel, check_files)` from the columns, or None (module docstring)."""
        n, sd, num_slots = len(sel.sample_recs), self.sample_data, sel.num_slots
        sample_table = tables.table("sample")
        sample_tokens = hex_tokens([s["token"] for s in sample_table])
        cs_table = tables.table("calibrated_sensor")
        cs_tokens = hex_tokens([c["token"] for c in cs_table])
        if sample_tokens is None or cs_tokens is None:
            return None
        samples, sensors = KeyIndex(hex_keys(sample_tokens)), KeyIndex(hex_keys(cs_tokens))
        at = samples.find(sd["sample_token_key"])  # K  position in table sample
        cs_row = sensors.find(sd["calibrated_sensor_token_key"])  # K  row of table calibrated_sensor
        if not (samples.unique and sensors.unique) or (at < 0).any() or (cs_row < 0).any():
            return None  # a dangling sample or calibrated_sensor token
        row_of = np.full(len(sample_table), -1, dtype=np.int64)  # table position -> selected row
        row_of[[sel.sample_index[t] for t in sel.row_of]] = list(sel.row_of.values())
        slot_of = np.array([-1 if sel.cs_slot[c["token"]] is None else sel.cs_slot[c["token"]] for c in cs_table],
                           dtype=np.int64).reshape(-1)  # -1: not a key-frame sensor
        rows, slots = row_of[at], slot_of[cs_row]
        use = np.flatnonzero((rows >= 0) & (slots >= 0))
        picked = np.full(n * num_slots, -1, dtype=np.int64)
        np.maximum.at(picked, rows[use] * num_slots + slots[use], use)  # the last key frame of a channel wins
        if n and (picked[0::num_slots] < 0).any():
            return None  # a sample without its LIDAR_TOP key frame: the reference names it
        if check_files and (picked < 0).any():
            return None  # a camera is missing
        flat = np.flatnonzero(picked >= 0)  # row-major, slot order
        k = picked[flat]
        if (sd["width"][k] < 0).any() or (sd["height"][k] < 0).any():
            return None
        pose_keys = sd["ego_pose_token_key"][k]
        pose = self.ego_pose.find(pose_keys)
        if (pose < 0).any():
            return None  # a dangling ego_pose token
        rotation, translation = self.ego_rotation[pose], self.ego_translation[pose]
        if not (np.isfinite(rotation).all() and np.isfinite(translation).all()):
            return None
        filenames = sd["filename"][k]
        if not all_plain_relative(filenames):
            return None  # the reference normalises it (or names it)
        tokens = sd["key_digits"][k].view("S32").reshape(-1)
        return KeyFrames(
            slots=flat, tokens=tokens, filenames=filenames, timestamps=sd["timestamp"][k], widths=sd["width"][k],
            heights=sd["height"][k], calibrated_sensor_rows=cs_row[k], ego_rotation=rotation,
            ego_translation=translation, what=_Labels("sample_data", tokens),
            ego_what=_Labels("ego_pose", pose_keys))

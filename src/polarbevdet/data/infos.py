"""Info files: the sample records of one split in one versioned, pickle-free `.npz` (docs/info_format.md).

One uncompressed `.npz` holds a JSON index (member `__index__`: format name, schema version, vocabularies,
provenance) and columnar arrays: per sample (`S`), per camera slot (`S, 6`) and per GT box (`M`, grouped
by sample through `box_offsets`). Strings are fixed-width UTF-8 bytes (`S<n>`) or codes into a vocabulary.

`load_infos` memory-maps the members in place (the members are stored, not compressed), so opening the
28k-sample trainval split takes milliseconds, pages are read on demand and shared between data-loader
workers, and nothing is unpickled (`allow_pickle=False` throughout). `InfoSet[i]` rebuilds one
`SampleRecord` on demand, with its own writable copies of the arrays.
"""

from __future__ import annotations

import json
import os
import zipfile
from itertools import chain
from pathlib import Path
from typing import Any, Iterator, Sequence, overload

import numpy as np

from polarbevdet.data.classes import CAMERA_CHANNELS, DETECTION_CLASSES
from polarbevdet.data.records import CameraRecord, GTBoxes, LidarRecord, SampleRecord
from polarbevdet.data.tables import gc_paused
from polarbevdet.errors import UserError
from polarbevdet.utils.atomic import atomic_path

INFO_FORMAT = "polarbevdet-infos"
SCHEMA_VERSION = 1
INDEX_MEMBER = "__index__"
_CAM_SLOT = {ch: i for i, ch in enumerate(CAMERA_CHANNELS)}
_NC = len(CAMERA_CHANNELS)

# name -> (dtype kind, trailing shape); leading axis S (per sample), S+1, or M (per box).
SCHEMA: dict[str, tuple[str, str, tuple[int, ...]]] = {
    "sample_token": ("S", "S", ()), "scene_token": ("S", "S", ()), "scene_name": ("S", "S", ()),
    "timestamp": ("S", "i8", ()), "prev": ("S", "S", ()), "next": ("S", "S", ()),
    "lidar_path": ("S", "S", ()), "lidar_timestamp": ("S", "i8", ()), "lidar_sd_token": ("S", "S", ()),
    "ego_T_lidar": ("S", "f8", (4, 4)), "global_T_ego": ("S", "f8", (4, 4)),
    "cam_present": ("S", "?", (_NC,)), "cam_path": ("S", "S", (_NC,)), "cam_timestamp": ("S", "i8", (_NC,)),
    "cam_intrinsics": ("S", "f8", (_NC, 3, 3)), "cam_ego_T_cam": ("S", "f8", (_NC, 4, 4)),
    "cam_global_T_ego": ("S", "f8", (_NC, 4, 4)), "cam_width": ("S", "i4", (_NC,)),
    "cam_height": ("S", "i4", (_NC,)), "cam_sd_token": ("S", "S", (_NC,)),
    "box_offsets": ("S+1", "i8", ()),
    "box_center_ego": ("M", "f8", (3,)), "box_size_lwh": ("M", "f8", (3,)), "box_yaw_ego": ("M", "f8", ()),
    "box_velocity_ego": ("M", "f8", (2,)), "box_center_global": ("M", "f8", (3,)),
    "box_rotation_global": ("M", "f8", (4,)), "box_velocity_global": ("M", "f8", (2,)),
    "box_label": ("M", "i2", ()), "box_attribute": ("M", "i2", ()), "box_num_lidar_pts": ("M", "i4", ()),
    "box_num_radar_pts": ("M", "i4", ()), "box_visibility": ("M", "i2", ()),
    "box_instance_token": ("M", "S", ()), "box_token": ("M", "S", ()),
}


def info_path(out_dir: str | os.PathLike, split: str) -> Path:
    """Where `prepare-data` writes the info file of `split`."""
    return Path(out_dir) / f"infos_{split}.npz"


# -- writing ---------------------------------------------------------------------------------------------
def _bytes_array(strings: Sequence[str], shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Strings -> fixed-width UTF-8 bytes (numpy 'S'). Trailing NULs would not survive, so they are refused."""
    strings = list(strings)
    try:
        n_chars = sum(map(len, strings))
        arr = np.array(strings, dtype="S") if strings else np.zeros(0, dtype="S1")
        n_bytes = n_chars
    except (TypeError, UnicodeEncodeError):
        bad = next((s for s in strings if not isinstance(s, str)), None)
        if bad is not None:
            raise UserError(f"info file: {bad!r} is not storable (expected a string)") from None
        encoded = [s.encode("utf-8") for s in strings]
        n_bytes = sum(map(len, encoded))
        arr = np.array(encoded, dtype="S")
    if arr.ndim != 1 or int(np.char.str_len(arr).sum()) != n_bytes:  # a trailing NUL was dropped
        bad = next(s for s in strings if not isinstance(s, str) or s.endswith("\x00"))
        raise UserError(f"info file: {bad!r} is not storable (expected a string not ending with NUL)")
    return arr.reshape(shape) if shape is not None else arr


def _columns(samples: Sequence[SampleRecord]) -> tuple[dict[str, np.ndarray], dict[str, list[str]]]:
    s = len(samples)
    a: dict[str, np.ndarray] = {}
    a["sample_token"] = _bytes_array([r.token for r in samples])
    a["scene_token"] = _bytes_array([r.scene_token for r in samples])
    a["scene_name"] = _bytes_array([r.scene_name for r in samples])
    a["timestamp"] = np.array([r.timestamp for r in samples], dtype=np.int64).reshape(s)
    a["prev"] = _bytes_array([r.prev for r in samples])
    a["next"] = _bytes_array([r.next for r in samples])
    a["lidar_path"] = _bytes_array([r.lidar.path for r in samples])
    a["lidar_timestamp"] = np.array([r.lidar.timestamp for r in samples], dtype=np.int64).reshape(s)
    a["lidar_sd_token"] = _bytes_array([r.lidar.sample_data_token for r in samples])
    a["ego_T_lidar"] = np.array([r.lidar.ego_T_lidar for r in samples], dtype=np.float64).reshape(s, 4, 4)
    a["global_T_ego"] = np.array([r.lidar.global_T_ego for r in samples], dtype=np.float64).reshape(s, 4, 4)

    # cameras: gathered into flat lists, then scattered into the (S, 6) slots in one go
    cams = [(i, c) for i, r in enumerate(samples) for c in r.cameras]
    try:
        flat_idx = [i * _NC + _CAM_SLOT[c.channel] for i, c in cams]
    except KeyError as exc:
        raise ValueError(f"unknown camera channel {exc.args[0]!r}") from None
    paths = [c.image_path for _, c in cams]
    sd_tokens = [c.sample_data_token for _, c in cams]
    stamps = [c.timestamp for _, c in cams]
    intr = [c.intrinsics for _, c in cams]
    ego_T_cam = [c.ego_T_cam for _, c in cams]
    cam_pose = [c.global_T_ego for _, c in cams]
    width = [c.width for _, c in cams]
    height = [c.height for _, c in cams]
    idx = np.asarray(flat_idx, dtype=np.int64)
    if np.unique(idx).size != idx.size:
        raise ValueError("a sample lists the same camera channel twice")

    def scatter(values: list, tail: tuple[int, ...], dtype, fill) -> np.ndarray:
        out = np.empty((s * _NC, *tail), dtype=dtype)
        out[...] = fill
        if values:
            out[idx] = np.asarray(values, dtype=dtype).reshape(len(values), *tail)
        return out.reshape(s, _NC, *tail)

    present = np.zeros(s * _NC, dtype=bool)
    present[idx] = True
    a["cam_present"] = present.reshape(s, _NC)
    a["cam_timestamp"] = scatter(stamps, (), np.int64, 0)
    a["cam_intrinsics"] = scatter(intr, (3, 3), np.float64, 0.0)
    a["cam_ego_T_cam"] = scatter(ego_T_cam, (4, 4), np.float64, np.eye(4))
    a["cam_global_T_ego"] = scatter(cam_pose, (4, 4), np.float64, np.eye(4))
    a["cam_width"] = scatter(width, (), np.int32, 0)
    a["cam_height"] = scatter(height, (), np.int32, 0)
    all_paths, all_tokens = [""] * (s * _NC), [""] * (s * _NC)
    for k, p, t in zip(flat_idx, paths, sd_tokens):
        all_paths[k], all_tokens[k] = p, t
    a["cam_path"] = _bytes_array(all_paths, (s, _NC))
    a["cam_sd_token"] = _bytes_array(all_tokens, (s, _NC))

    gts = [r.gt for r in samples]
    counts = np.array([len(g) for g in gts], dtype=np.int64)
    a["box_offsets"] = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    def cat(name: str, tail: tuple[int, ...], dtype: str) -> np.ndarray:
        parts = [getattr(g, name) for g in gts]
        if not parts:
            return np.zeros((0, *tail), dtype=dtype)
        try:
            out = np.concatenate(parts)
        except ValueError:  # e.g. an empty (0,) array among (n, 3) ones
            out = np.concatenate([np.asarray(p).reshape(-1, *tail) for p in parts])
        return out.reshape(-1, *tail).astype(dtype, copy=False)

    a["box_center_ego"], a["box_size_lwh"] = cat("center_ego", (3,), "f8"), cat("size_lwh", (3,), "f8")
    a["box_yaw_ego"], a["box_velocity_ego"] = cat("yaw_ego", (), "f8"), cat("velocity_ego", (2,), "f8")
    a["box_center_global"] = cat("center_global", (3,), "f8")
    a["box_rotation_global"] = cat("rotation_global", (4,), "f8")
    a["box_velocity_global"], a["box_label"] = cat("velocity_global", (2,), "f8"), cat("labels", (), "i2")
    a["box_num_lidar_pts"], a["box_num_radar_pts"] = cat("num_lidar_pts", (), "i4"), cat("num_radar_pts", (), "i4")
    flat = lambda name: list(chain.from_iterable(getattr(g, name) for g in gts))  # noqa: E731
    attrs, vis = flat("attributes"), flat("visibility")
    vocab_attr = {v: i for i, v in enumerate(dict.fromkeys(attrs))}
    vocab_vis = {v: i for i, v in enumerate(dict.fromkeys(vis))}
    a["box_attribute"] = np.fromiter(map(vocab_attr.__getitem__, attrs), dtype=np.int16, count=len(attrs))
    a["box_visibility"] = np.fromiter(map(vocab_vis.__getitem__, vis), dtype=np.int16, count=len(vis))
    a["box_instance_token"] = _bytes_array(flat("instance_tokens"))
    a["box_token"] = _bytes_array(flat("annotation_tokens"))
    m = int(a["box_offsets"][-1])
    if any(len(a[k]) != m for k in ("box_center_ego", "box_label", "box_attribute", "box_visibility", "box_token",
                                     "box_instance_token", "box_velocity_global", "box_num_radar_pts")):
        raise ValueError("GT boxes: the per-box fields of a sample have different lengths")
    return a, {"attribute": list(vocab_attr), "visibility": list(vocab_vis)}


def save_infos(path: str | os.PathLike, samples: Sequence[SampleRecord], meta: dict[str, Any] | None = None) -> Path:
    """Write `samples` to the info file `path` (atomically). `meta` (JSON-able) is kept in the index."""
    from polarbevdet import __version__

    with gc_paused():
        arrays, vocab = _columns(samples)
    index = {
        "format": INFO_FORMAT, "schema_version": SCHEMA_VERSION, "writer": f"polarbevdet {__version__}",
        "num_samples": len(samples), "num_boxes": int(arrays["box_offsets"][-1]),
        "classes": list(DETECTION_CLASSES), "camera_channels": list(CAMERA_CHANNELS), "vocab": vocab,
        "meta": meta or {},
    }
    arrays[INDEX_MEMBER] = np.frombuffer(json.dumps(index, allow_nan=False).encode("utf-8"), dtype=np.uint8)
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)  # stored (uncompressed) members, memory-mappable
    return path


# -- reading ---------------------------------------------------------------------------------------------
def _mmap_members(path: Path) -> dict[str, np.ndarray] | None:
    """Memory-map every stored member of an uncompressed .npz; None if some member is compressed."""
    out: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(path) as zf, open(path, "rb") as fh:
        infos = zf.infolist()
        if any(zi.compress_type != zipfile.ZIP_STORED for zi in infos):
            return None
        for zi in infos:
            fh.seek(zi.header_offset)
            local = fh.read(30)
            if len(local) != 30 or local[:4] != b"PK\x03\x04":
                raise ValueError(f"bad local header of member {zi.filename}")
            name_len = int.from_bytes(local[26:28], "little")
            extra_len = int.from_bytes(local[28:30], "little")
            fh.seek(zi.header_offset + 30 + name_len + extra_len)
            major, _ = np.lib.format.read_magic(fh)
            if major == 1:
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
            if dtype.hasobject:
                raise ValueError(f"member {zi.filename} holds Python objects")
            name = zi.filename[:-4] if zi.filename.endswith(".npy") else zi.filename
            order = "F" if fortran else "C"
            if int(np.prod(shape)) == 0:
                out[name] = np.zeros(shape, dtype=dtype, order=order)
            else:
                mm = np.memmap(path, dtype=dtype, mode="r", shape=shape, order=order, offset=fh.tell())
                out[name] = mm.view(np.ndarray)  # same pages, without np.memmap's per-index overhead
    return out


def _read_arrays(path: Path, mmap: bool) -> dict[str, np.ndarray]:
    if mmap:
        got = _mmap_members(path)
        if got is not None:
            return got
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


class InfoSet(Sequence[SampleRecord]):
    """The samples of one info file. `infos[i]` builds a `SampleRecord`; columns stay in `arrays`."""

    def __init__(self, path: Path, index: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        self.path = path
        self.index = index
        self.arrays = arrays
        self.meta: dict[str, Any] = index.get("meta", {})
        self._attr = list(index["vocab"]["attribute"])
        self._vis = list(index["vocab"]["visibility"])
        self._tokens: list[str] | None = None
        self._pos: dict[str, int] | None = None

    def __len__(self) -> int:
        return int(self.index["num_samples"])

    @property
    def num_boxes(self) -> int:
        return int(self.index["num_boxes"])

    @property
    def tokens(self) -> list[str]:
        """Sample tokens in file order."""
        if self._tokens is None:
            self._tokens = [t.decode("utf-8") for t in self.arrays["sample_token"].tolist()]
        return self._tokens

    def index_of(self, token: str) -> int:
        if self._pos is None:
            self._pos = {t: i for i, t in enumerate(self.tokens)}
        try:
            return self._pos[token]
        except KeyError:
            raise KeyError(f"sample {token} is not in {self.path}") from None

    @overload
    def __getitem__(self, i: int) -> SampleRecord: ...
    @overload
    def __getitem__(self, i: slice) -> list[SampleRecord]: ...

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        n = len(self)
        i = int(i)
        if i < -n or i >= n:
            raise IndexError(f"sample index {i} out of range for {n} samples")
        return self._record(i % n)

    def __iter__(self) -> Iterator[SampleRecord]:
        for i in range(len(self)):
            yield self._record(i)

    def boxes(self, i: int) -> GTBoxes:
        """The GT boxes of sample `i` (copies)."""
        a = self.arrays
        lo, hi = int(a["box_offsets"][i]), int(a["box_offsets"][i + 1])
        dec = lambda arr: [t.decode("utf-8") for t in arr[lo:hi].tolist()]  # noqa: E731
        f = lambda name: np.array(a[name][lo:hi], dtype=np.float64)  # noqa: E731
        g = lambda name: np.array(a[name][lo:hi], dtype=np.int64)  # noqa: E731
        return GTBoxes(
            center_ego=f("box_center_ego"), size_lwh=f("box_size_lwh"), yaw_ego=f("box_yaw_ego"),
            velocity_ego=f("box_velocity_ego"), center_global=f("box_center_global"),
            rotation_global=f("box_rotation_global"), velocity_global=f("box_velocity_global"),
            labels=g("box_label"), attributes=[self._attr[c] for c in a["box_attribute"][lo:hi].tolist()],
            num_lidar_pts=g("box_num_lidar_pts"), num_radar_pts=g("box_num_radar_pts"),
            visibility=[self._vis[c] for c in a["box_visibility"][lo:hi].tolist()],
            instance_tokens=dec(a["box_instance_token"]), annotation_tokens=dec(a["box_token"]),
        )

    def _record(self, i: int) -> SampleRecord:
        a = self.arrays
        s = lambda name: a[name][i].decode("utf-8")  # noqa: E731
        cams = []
        present = a["cam_present"][i]
        for j, ch in enumerate(CAMERA_CHANNELS):
            if not present[j]:
                continue
            cams.append(CameraRecord(
                channel=ch, image_path=a["cam_path"][i, j].decode("utf-8"), timestamp=int(a["cam_timestamp"][i, j]),
                intrinsics=np.array(a["cam_intrinsics"][i, j]), ego_T_cam=np.array(a["cam_ego_T_cam"][i, j]),
                global_T_ego=np.array(a["cam_global_T_ego"][i, j]), width=int(a["cam_width"][i, j]),
                height=int(a["cam_height"][i, j]), sample_data_token=a["cam_sd_token"][i, j].decode("utf-8")))
        lidar = LidarRecord(path=s("lidar_path"), timestamp=int(a["lidar_timestamp"][i]),
                            ego_T_lidar=np.array(a["ego_T_lidar"][i]), global_T_ego=np.array(a["global_T_ego"][i]),
                            sample_data_token=s("lidar_sd_token"))
        return SampleRecord(token=s("sample_token"), scene_token=s("scene_token"), scene_name=s("scene_name"),
                            timestamp=int(a["timestamp"][i]), prev=s("prev"), next=s("next"), lidar=lidar,
                            cameras=cams, gt=self.boxes(i))


def _check(path: Path, index: Any, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    if not isinstance(index, dict) or index.get("format") != INFO_FORMAT:
        raise UserError(f"{path}: not a polarbevdet info file (index format {getattr(index, 'get', dict)('format')!r})")
    ver = index.get("schema_version")
    if not isinstance(ver, int) or ver > SCHEMA_VERSION or ver < 1:
        raise UserError(f"{path}: info schema version {ver!r}; this polarbevdet reads version {SCHEMA_VERSION} "
                        "(re-run prepare-data, or upgrade polarbevdet for newer files)")
    if index.get("classes") != list(DETECTION_CLASSES) or index.get("camera_channels") != list(CAMERA_CHANNELS):
        raise UserError(f"{path}: class or camera list differs from this polarbevdet's; re-run prepare-data")
    try:
        s, m = int(index["num_samples"]), int(index["num_boxes"])
        for key in ("attribute", "visibility"):
            if not all(isinstance(v, str) for v in index["vocab"][key]):
                raise TypeError(key)
    except (KeyError, TypeError, ValueError):
        raise UserError(f"{path}: info index lacks num_samples/num_boxes/vocab; re-run prepare-data") from None
    lead = {"S": s, "S+1": s + 1, "M": m}
    for name, (axis, kind, tail) in SCHEMA.items():
        arr = arrays.get(name)
        if arr is None:
            raise UserError(f"{path}: info file has no array {name!r}; re-run prepare-data")
        dtype_ok = arr.dtype.kind == "S" if kind == "S" else arr.dtype == np.dtype(kind)
        ok = arr.shape == (lead[axis], *tail) and dtype_ok
        if not ok:
            raise UserError(f"{path}: array {name!r} has shape {arr.shape} dtype {arr.dtype}; expected "
                            f"{(lead[axis], *tail)} {kind}")
    off = np.asarray(arrays["box_offsets"])
    if s >= 0 and (off[0] != 0 or off[-1] != m or np.any(np.diff(off) < 0)):
        raise UserError(f"{path}: box_offsets are not a non-decreasing 0..{m} partition")
    return index


def load_infos(path: str | os.PathLike, mmap: bool = True) -> InfoSet:
    """Open an info file written by `save_infos` (memory-mapped unless `mmap=False`)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: info file not found (make it with `polarbev prepare-data`)")
    try:
        arrays = _read_arrays(path, mmap)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise UserError(f"{path}: not a readable info file ({exc})") from None
    raw = arrays.pop(INDEX_MEMBER, None)
    if raw is None:
        raise UserError(f"{path}: not a polarbevdet info file (no {INDEX_MEMBER} member)")
    try:
        index = json.loads(np.asarray(raw, dtype=np.uint8).tobytes().decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: info index is not valid JSON ({exc})") from None
    return InfoSet(path, _check(path, index, arrays), arrays)

"""Info files: the sample records of one split in one versioned, pickle-free `.npz` (docs/info_format.md).

One uncompressed `.npz` holds a JSON index (member `__index__`: format name, schema version, the rig's camera
channels, vocabularies, provenance) and columnar arrays: per sample (`S`), per camera slot (`S, N`, N = the
number of cameras of the rig) and per GT box (`M`, grouped by sample through `box_offsets`). Strings are
fixed-width UTF-8 bytes (`S<n>`) or codes into a vocabulary. Schema version 2 (any rig) reads version 1 files
as they are: they are the six nuScenes cameras of `CAMERA_CHANNELS`, with the same arrays.

`load_infos` memory-maps the members in place (the members are stored, not compressed), so opening the
28k-sample trainval split takes milliseconds, pages are read on demand and shared between data-loader
workers, and nothing is unpickled (`allow_pickle=False` throughout). `InfoSet[i]` rebuilds one
`SampleRecord` on demand, with its own writable copies of the arrays.
"""

from __future__ import annotations

import contextlib
import json
import os
import zipfile
from pathlib import Path
from typing import Any, Iterator, Sequence, overload

import numpy as np

from polarbevdet.data.classes import CAMERA_CHANNELS, DETECTION_CLASSES
from polarbevdet.data.infofiles.info_columns import (SCHEMA, InfoColumns, RecordBuilder, columns_from_records,
                                                    trailing_shape)
from polarbevdet.data.infofiles.records import GTBoxes, SampleRecord
from polarbevdet.data.nuscenes.tables import gc_paused
from polarbevdet.errors import UserError
from polarbevdet.utils import strict_json
from polarbevdet.utils.atomic import atomic_path

INFO_FORMAT = "polarbevdet-infos"
# 1: the six nuScenes cameras (CAMERA_CHANNELS) only; 2: any rig (`camera_channels`, `cam_*` columns (S, N, ...)).
# Version 1 files are read as they are (the same arrays, the rig CAMERA_CHANNELS).
SCHEMA_VERSION = 2
READS_VERSIONS = (1, 2)
INDEX_MEMBER = "__index__"


def info_path(out_dir: str | os.PathLike, split: str) -> Path:
    """Where `prepare-data` writes the info file of `split`."""
    return Path(out_dir) / f"infos_{split}.npz"


# -- writing ---------------------------------------------------------------------------------------------
def save_infos(path: str | os.PathLike, samples: Sequence[SampleRecord] | InfoColumns, *,
               meta: dict[str, Any] | None = None) -> Path:
    """Write `samples` (records, or their columns: `info_columns.InfoColumns`) to the info file `path`
    (atomically). `meta` (JSON-able) is kept in the index."""
    if isinstance(samples, InfoColumns):
        columns = samples
    else:
        with gc_paused():
            columns = columns_from_records(samples)
    writer = InfoWriter(path, background=False)
    try:
        writer.add(columns.arrays)
    except BaseException:
        writer.abort()
        raise
    return writer.finish(columns, meta=meta)


class InfoWriter:
    """An info file written member by member, by a background thread with `background=True`: file writes release
    the GIL, so `prepare-data` writes the columns it has while it computes the next ones. The file appears (atomic
    rename) at `finish`, with the index member last; `abort` leaves nothing. Members are stored (uncompressed, as
    `np.savez` stores them) in the order they are added; readers find them by name."""

    def __init__(self, path: str | os.PathLike, *, background: bool = True) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self.path = Path(path)
        self._stack = contextlib.ExitStack()
        tmp = self._stack.enter_context(atomic_path(self.path))
        self._zip = self._stack.enter_context(zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED,
                                                              allowZip64=True))
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="info-writer") if background else None
        self._pending: list[Any] = []

    def add(self, arrays: dict[str, np.ndarray]) -> None:
        """Queue these members (written in this order, after the ones queued before)."""
        for name, array in arrays.items():
            if self._pool is None:
                self._write(name, array)
            else:
                self._pending.append(self._pool.submit(self._write, name, array))

    def _write(self, name: str, array: np.ndarray) -> None:
        """One `.npy` member, as `np.lib.format.write_array` writes it (format 1.0 header, C order), from the
        array's own buffer (no copy: the thread holds the GIL only between the writes)."""
        a = np.ascontiguousarray(array)
        if a.dtype.hasobject:
            raise ValueError(f"info column {name}: object arrays are not storable")
        member = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))  # as np.savez: no time stamp
        member.compress_type = zipfile.ZIP_STORED
        with self._zip.open(member, "w", force_zip64=True) as f:
            np.lib.format.write_array_header_1_0(f, np.lib.format.header_data_from_array_1_0(a))
            if a.size:
                f.write(memoryview(a).cast("B"))

    def _drain(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            for job in self._pending:
                job.result()  # re-raises what failed in the thread

    def finish(self, columns: InfoColumns, *, meta: dict[str, Any] | None = None) -> Path:
        """Add the index of `columns` (counts, vocabularies, `meta`) and publish the file."""
        from polarbevdet import __version__

        index = {
            "format": INFO_FORMAT, "schema_version": SCHEMA_VERSION, "writer": f"polarbevdet {__version__}",
            "num_samples": columns.num_samples, "num_boxes": columns.num_boxes,
            "classes": list(DETECTION_CLASSES), "camera_channels": list(columns.camera_channels), "vocab": columns.vocab,
            "meta": meta or {},
        }
        try:
            self._drain()
            self._write(INDEX_MEMBER, np.frombuffer(json.dumps(index, allow_nan=False).encode("utf-8"), dtype=np.uint8))
        except BaseException:
            self.abort()
            raise
        self._stack.close()  # closes the zip, then renames it into place
        return self.path

    def abort(self) -> None:
        """Stop writing and delete the partial file."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        self._stack.__exit__(RuntimeError, RuntimeError("info file aborted"), None)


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
        self.camera_channels: tuple[str, ...] = tuple(index["camera_channels"])  # the rig: channel of each camera slot
        self._builder = RecordBuilder(arrays, index["vocab"], copy=True, camera_channels=self.camera_channels)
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
        return self._builder.boxes(i)

    def _record(self, i: int) -> SampleRecord:
        return self._builder.record(i)


def _check(path: Path, index: Any, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    if not isinstance(index, dict) or index.get("format") != INFO_FORMAT:
        raise UserError(f"{path}: not a polarbevdet info file (index format {getattr(index, 'get', dict)('format')!r})")
    ver = index.get("schema_version")
    if type(ver) is not int or ver not in READS_VERSIONS:
        raise UserError(f"{path}: info schema version {ver!r}; this polarbevdet reads versions "
                        f"{', '.join(map(str, READS_VERSIONS))} (re-run prepare-data, or upgrade polarbevdet for "
                        "newer files)")
    if index.get("classes") != list(DETECTION_CLASSES):
        raise UserError(f"{path}: class list differs from this polarbevdet's; re-run prepare-data")
    rig = index.get("camera_channels")
    if (not isinstance(rig, list) or not all(isinstance(c, str) and c for c in rig) or len(set(rig)) != len(rig)
            or (ver == 1 and rig != list(CAMERA_CHANNELS))):
        raise UserError(f"{path}: camera_channels {rig!r} is not a list of distinct channel names"
                        f"{' (version 1: the six nuScenes cameras)' if ver == 1 else ''}; re-run prepare-data")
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
        shape = (lead[axis], *trailing_shape(tail, len(rig)))
        if not (arr.shape == shape and dtype_ok):
            raise UserError(f"{path}: array {name!r} has shape {arr.shape} dtype {arr.dtype}; expected "
                            f"{shape} {kind}")
    off = np.asarray(arrays["box_offsets"])
    if s >= 0 and (off[0] != 0 or off[-1] != m or np.any(np.diff(off) < 0)):
        raise UserError(f"{path}: box_offsets are not a non-decreasing 0..{m} partition")
    return index


def load_infos(path: str | os.PathLike, *, mmap: bool = True) -> InfoSet:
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
        index = strict_json.loads(np.asarray(raw, dtype=np.uint8).tobytes(), source=f"{path}: info index")
    except UserError as exc:
        raise UserError(f"{exc}; re-run prepare-data") from None
    return InfoSet(path, _check(path, index, arrays), arrays)

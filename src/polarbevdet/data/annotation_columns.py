"""Fast path of the GT annotations for `prepare-data`: the whole `sample_annotation` table as columns.

`polarbevdet.data.annotations` is the reference (general path: any table, one-line errors for every
malformed record). This module is an optional accelerator for well-formed tables: with `msgspec`
installed it decodes `sample_annotation` into compact structs under a strict schema and does everything
else as numpy column operations; `AnnotationColumnsLoader` runs that in a forked child while the parent
reads the other tables (2 cores). Whenever anything is unusual (no msgspec, a bad type, a dangling or
duplicate token, an unknown attribute, no `os.fork`, torch already imported) it returns None and the
caller takes the general path, which yields identical results (tests/test_annotation_columns.py).
Data crosses the process boundary as raw numpy bytes and newline-joined strings, never pickle.
"""

from __future__ import annotations

import json
import os
import struct
import traceback
import operator
from itertools import chain
from dataclasses import dataclass
from operator import attrgetter
from typing import Any

import numpy as np

from polarbevdet.data.annotations import (
    _ATTRIBUTE_SET,
    _RACK,
    VELOCITY_MAX_TIME_DIFF,
    FlatAnnotations,
    _instance_classes,
)
from polarbevdet.data.classes import DETECTION_CLASSES
from polarbevdet.data.tables import NuScenesTables, gc_paused
from polarbevdet.errors import UserError
from polarbevdet.utils.forked import fork_allowed, kill_child, read_exact, spawn


_KEEP_ALIVE: list = []  # what a child parsed: freed by os._exit, not one object at a time


# -- fast path: every annotation of a well-formed table as columns ---------------------------------------
RACK_LABEL = -2  # `AnnotationColumns.label` of a bicycle rack


@dataclass
class AnnotationColumns:
    """The detection-class and bicycle-rack annotations of the whole `sample_annotation` table, in table
    order, as columns (`annotation_columns`); `load_annotations_flat(..., columns=)` selects from them."""

    sample_row: np.ndarray  # N int64  row of the annotation's sample in table `sample`
    label: np.ndarray  # N int64  index into DETECTION_CLASSES, or RACK_LABEL
    tokens: list[str]  # N
    instance_tokens: list[str]  # N
    attribute_names: list[str]  # N
    visibility_tokens: list[str]  # N
    translation: np.ndarray  # N, 3
    size_wlh: np.ndarray  # N, 3
    rotation: np.ndarray  # N, 4
    velocity: np.ndarray  # N, 2  devkit box_velocity rule (as `_velocities`)
    num_lidar_pts: np.ndarray  # N int64
    num_radar_pts: np.ndarray  # N int64


def _records(path, struct_type):
    """The records of a table decoded into `struct_type` (msgspec), or None if msgspec is absent or any
    record does not fit the strict schema (the general path then reads the table and names the problem)."""
    try:
        import msgspec
    except ImportError:
        return None
    try:
        with open(path, "rb") as f:
            return msgspec.json.decode(f.read(), type=list[struct_type])
    except (OSError, msgspec.DecodeError, msgspec.ValidationError):
        return None


def _struct_types():
    import msgspec

    class Ann(msgspec.Struct, gc=False):
        token: str
        sample_token: str
        instance_token: str
        visibility_token: str
        attribute_tokens: list[str]
        translation: tuple[float, float, float]
        size: tuple[float, float, float]
        rotation: tuple[float, float, float, float]
        prev: str
        next: str
        num_lidar_pts: int
        num_radar_pts: int

    return Ann


def annotation_columns(dataroot, version: str) -> AnnotationColumns | None:
    """`AnnotationColumns` of `<dataroot>/<version>/`, or None when the fast path does not apply.

    The fast path (msgspec, strict schema, vectorised) covers well-formed tables only: every record has
    every field with the right type, every reference resolves, every token is unique, every attribute
    name is one of the 8. For anything else it returns None and the caller uses the general path, which
    gives the same results and the one-line errors. The small tables are read through `NuScenesTables`
    (same checks as the general path). Three stages, so that a caller may run them in two processes
    (`polarbevdet.data.prepare`): `read_annotation_records` -> (`link_annotations` and
    `plain_annotation_columns`) -> `finish_annotation_columns`."""
    with gc_paused():  # millions of acyclic objects: the cyclic collector would only rescan them
        read = read_annotation_records(dataroot, version, [])
        if read is None:
            return None
        links, kept, by_list = read
        plain = plain_annotation_columns(kept, by_list)
        neighbours = link_annotations(links)
        if plain is None or neighbours is None:
            return None
        return finish_annotation_columns(links, neighbours, plain)


def read_annotation_records(dataroot, version: str, keep_alive: list) -> tuple[dict, list, dict] | None:
    """Stage 1: (links, kept records, attribute map) or None. `links` holds what `link_annotations`
    needs, as arrays and string lists: sample row, label, token, prev, next of every record, the kept
    positions and the sample timestamps. `keep_alive` takes the parsed objects (for a process about to
    `os._exit`, so that they are not freed one by one)."""
    try:
        Ann = _struct_types()
    except ImportError:
        return None
    from pathlib import Path

    tables = NuScenesTables(dataroot, version)
    keep_alive.append(tables)
    try:
        samples = tables.table("sample")
        sample_row = tables.index("sample")
        inst_class = _instance_classes(tables)
        attr_names = {a["token"]: a.get("name") for a in tables.table("attribute") if isinstance(a, dict)}
        ts = [s.get("timestamp") for s in samples]
    except UserError:
        return None
    if not set(map(type, ts)) <= {int}:
        return None
    recs = _records(Path(tables.table_dir) / "sample_annotation.json", Ann)
    if recs is None:
        return None
    keep_alive.append(recs)
    n = len(recs)
    try:
        rows = np.fromiter(map(sample_row.__getitem__, map(attrgetter("sample_token"), recs)), np.int64, count=n)
        classes = list(map(inst_class.__getitem__, map(attrgetter("instance_token"), recs)))
    except KeyError:  # a dangling reference
        return None
    code = {c: i for i, c in enumerate(DETECTION_CLASSES)}
    code[_RACK], code[None] = RACK_LABEL, -1
    label = np.fromiter(map(code.__getitem__, classes), dtype=np.int64, count=n)
    keep = np.flatnonzero(label != -1)
    kept = recs if len(keep) == n else list(map(recs.__getitem__, keep.tolist()))
    keep_alive.append(kept)
    by_list = {(): ""}  # attribute_tokens (as a tuple) -> name; >= 2 tokens or an unknown one -> None
    by_list.update({(tok,): name for tok, name in attr_names.items() if name in _ATTRIBUTE_SET})
    g = lambda f: list(map(attrgetter(f), recs))  # noqa: E731
    links = {"sample_row": rows, "label": label, "keep": keep, "timestamp": np.asarray(ts, dtype=np.int64),
             "token": g("token"), "prev": g("prev"), "next": g("next")}
    return links, kept, by_list


_HEX_DIGIT = np.full(256, 255, dtype=np.uint8)
_HEX_DIGIT[np.frombuffer(b"0123456789abcdef", dtype=np.uint8)] = np.arange(16, dtype=np.uint8)


def _hex_keys(strings: list[str]) -> tuple[np.ndarray, np.ndarray] | None:
    """32-digit lowercase-hex strings (every real nuScenes token) -> two uint64 halves; None otherwise.
    The map is one-to-one on such strings, so comparing keys is comparing tokens."""
    n = len(strings)
    try:
        text = ("\n".join(strings) + "\n").encode("ascii")
    except UnicodeEncodeError:
        return None
    if len(text) != 33 * n:
        return None
    raw = np.frombuffer(text, dtype=np.uint8).reshape(n, 33)
    if (raw[:, 32] != 10).any():  # ragged widths that happen to add up
        return None
    nib = _HEX_DIGIT[raw[:, :32]]  # n, 32
    if (nib == 255).any():
        return None
    packed = np.ascontiguousarray((nib[:, 0::2] << 4) | nib[:, 1::2])  # n, 16  the token's 16 bytes
    halves = packed.view(">u8").astype(np.uint64)  # n, 2  big-endian: numeric order = text order
    return halves[:, 0], halves[:, 1]


def _link_hex(tokens: list[str], refs: list[list[str]]) -> list[np.ndarray] | None:
    """`link_annotations` with sorted numeric keys instead of a dict (hex tokens only; else None)."""
    n = len(tokens)
    keys = _hex_keys(tokens)
    if keys is None or n == 0:
        return None
    hi, lo = keys
    order = np.argsort(hi)
    hs, ls = hi[order], lo[order]
    if (hs[1:] == hs[:-1]).any():  # equal upper halves (duplicates, or a 1 in 2^64 coincidence)
        return None
    out = []
    for ref in refs:
        empty = np.fromiter(map(operator.not_, ref), dtype=bool, count=n)
        q = _hex_keys([t or tokens[0] for t in ref])
        if q is None:
            return None
        qo = np.argsort(q[0])  # sorted queries: a much faster search
        j = np.empty(n, dtype=np.int64)
        j[qo] = np.minimum(np.searchsorted(hs, q[0][qo]), n - 1)
        if not ((hs[j] == q[0]) & (ls[j] == q[1])).all():
            return None  # a dangling reference: the dict path finds it
        pos = order[j]
        pos[empty] = -1
        out.append(pos)
    return out


def link_annotations(links: dict) -> dict[str, np.ndarray] | None:
    """Stage 2a: prev/next positions (-1: none); None for a duplicate or dangling token."""
    tokens = links["token"]
    fast = _link_hex(tokens, [links["prev"], links["next"]])
    if fast is not None:
        return {"prev": fast[0], "next": fast[1]}
    n = len(tokens)
    index = dict(zip(tokens, range(n)))
    if len(index) != n or "" in index:
        return None
    index[""] = -1  # no neighbour
    try:
        prev = np.fromiter(map(index.__getitem__, links["prev"]), np.int64, count=n)
        nxt = np.fromiter(map(index.__getitem__, links["next"]), np.int64, count=n)
    except KeyError:  # a dangling reference
        return None
    return {"prev": prev, "next": nxt}


def _floats(recs: list, field: str, width: int) -> np.ndarray:
    flat = np.fromiter(chain.from_iterable(map(attrgetter(field), recs)), dtype=np.float64, count=width * len(recs))
    return flat.reshape(len(recs), width)


def plain_annotation_columns(kept: list, by_list: dict) -> dict[str, Any] | None:
    """Stage 2b: the columns read straight off the kept records; None for an attribute problem."""
    attrs = list(map(by_list.get, map(tuple, map(attrgetter("attribute_tokens"), kept))))
    if None in attrs:
        return None
    ints = lambda f: np.fromiter(map(attrgetter(f), kept), dtype=np.int64, count=len(kept))  # noqa: E731
    return {"attribute_names": attrs, "instance_tokens": list(map(attrgetter("instance_token"), kept)),
            "visibility_tokens": list(map(attrgetter("visibility_token"), kept)),
            "translation": _floats(kept, "translation", 3), "size_wlh": _floats(kept, "size", 3),
            "rotation": _floats(kept, "rotation", 4), "num_lidar_pts": ints("num_lidar_pts"),
            "num_radar_pts": ints("num_radar_pts")}


def finish_annotation_columns(links: dict, neighbours: dict, plain: dict) -> AnnotationColumns | None:
    """Stage 3: velocities (the rule of `_velocities`) and the kept rows; None if a neighbour is dropped."""
    keep, n = links["keep"], len(links["token"])
    rows, trans = links["sample_row"], plain["translation"]
    ts_all = links["timestamp"][rows]  # n  sample timestamp of every annotation
    prev, nxt = neighbours["prev"][keep], neighbours["next"][keep]
    has_prev, has_next = prev >= 0, nxt >= 0
    pos_k = np.full(n, -1, dtype=np.int64)
    pos_k[keep] = np.arange(len(keep))
    if (pos_k[prev[has_prev]] < 0).any() or (pos_k[nxt[has_next]] < 0).any():
        return None  # a neighbour of another category (same instance, so not in real data): general path
    own_ts = ts_all[keep]
    first_t, first_ts = trans.copy(), own_ts.copy()
    last_t, last_ts = trans.copy(), own_ts.copy()
    first_t[has_prev] = trans[pos_k[prev[has_prev]]]
    first_ts[has_prev] = ts_all[prev[has_prev]]
    last_t[has_next] = trans[pos_k[nxt[has_next]]]
    last_ts[has_next] = ts_all[nxt[has_next]]
    pos_diff = last_t - first_t
    time_diff = 1e-6 * last_ts.astype(np.float64) - 1e-6 * first_ts.astype(np.float64)
    limit = np.where(has_prev & has_next, 2.0 * VELOCITY_MAX_TIME_DIFF, VELOCITY_MAX_TIME_DIFF)
    with np.errstate(divide="ignore", invalid="ignore"):
        vel = pos_diff[:, :2] / time_diff[:, None]
    vel[(~has_prev & ~has_next) | (time_diff > limit)] = np.nan
    tokens = links["token"]
    if len(keep) != n:
        tokens = list(map(tokens.__getitem__, keep.tolist()))
    return AnnotationColumns(sample_row=rows[keep], label=links["label"][keep], tokens=tokens, velocity=vel,
                             **plain)


def select_columns(tables: NuScenesTables, c: AnnotationColumns, order_tokens: list[str]) -> FlatAnnotations:
    sample_index = tables.index("sample")
    want_of_row = np.full(len(tables.table("sample")), -1, dtype=np.int64)
    want_of_row[[sample_index[t] for t in order_tokens]] = np.arange(len(order_tokens))
    sel = want_of_row[c.sample_row]  # N  position among the requested samples, -1 if not requested
    det = np.flatnonzero((sel >= 0) & (c.label >= 0))
    d = det[np.argsort(sel[det], kind="stable")]
    rack = np.flatnonzero((sel >= 0) & (c.label == RACK_LABEL))
    k = rack[np.argsort(sel[rack], kind="stable")]
    dl = d.tolist()
    names = [DETECTION_CLASSES[i] for i in c.label[d].tolist()]
    return FlatAnnotations(
        sample_tokens=order_tokens, sample=sel[d], tokens=[c.tokens[i] for i in dl],
        instance_tokens=[c.instance_tokens[i] for i in dl], detection_names=names,
        translation=c.translation[d], size_wlh=c.size_wlh[d], rotation=c.rotation[d], velocity=c.velocity[d],
        attribute_names=[c.attribute_names[i] for i in dl], num_lidar_pts=c.num_lidar_pts[d],
        num_radar_pts=c.num_radar_pts[d], visibility_tokens=[c.visibility_tokens[i] for i in dl],
        rack_sample=sel[k], rack_translation=c.translation[k], rack_size_wlh=c.size_wlh[k],
        rack_rotation=c.rotation[k],
    )


def _fork_enabled() -> bool:
    """As the metric's loader: not without `os.fork`, with POLARBEV_PREPARE_FORK=0, or once torch is imported."""
    return fork_allowed("POLARBEV_PREPARE_FORK")


def _write_columns(f, columns: dict[str, Any] | None, error: str | None = None) -> None:
    """{name: ndarray | list[str]} (or None / an error) on a pipe: an 8-byte length, a JSON header, raw bytes
    (arrays as they are, string lists newline-joined). No pickle. A string with a newline sends None."""
    parts: list[tuple[str, str, Any]] = []
    for name, v in (columns or {}).items():
        if isinstance(v, np.ndarray):
            parts.append((name, "a", np.ascontiguousarray(v)))
        else:
            text = "\n".join(v).encode()
            if text.count(b"\n") != max(len(v) - 1, 0):
                columns, parts = None, []  # the general path
                break
            parts.append((name, "s", (text, len(v))))
    fields = [[n, k, [v.dtype.str, list(v.shape)] if k == "a" else [len(v[0]), v[1]]] for n, k, v in parts]
    header = json.dumps({"error": error, "ok": columns is not None, "fields": fields}).encode()
    f.write(struct.pack("<Q", len(header)) + header)
    for _, k, v in parts:
        f.write((memoryview(v).cast("B") if v.size else b"") if k == "a" else v[0])


def _read_columns(f) -> dict[str, Any] | None:
    (n,) = struct.unpack("<Q", _read_exact(f, 8))
    header = json.loads(_read_exact(f, n))
    if header["error"]:
        raise RuntimeError("annotation columns failed in a child process:\n" + header["error"])
    if not header["ok"]:
        return None
    out: dict[str, Any] = {}
    for name, kind, (a, b) in header["fields"]:
        if kind == "a":
            dt = np.dtype(a)
            out[name] = np.frombuffer(_read_exact(f, int(np.prod(b)) * dt.itemsize), dt).reshape(b)
        else:
            out[name] = _read_exact(f, a).decode().split("\n") if b else []
    return out


def _columns_child(w: int, dataroot, version) -> None:  # pragma: no cover - runs in the child
    """Write the links of `read_annotation_records` first (the parent links them meanwhile), then the
    plain columns; a single None (general path) or error message otherwise."""
    try:
        with os.fdopen(w, "wb") as f:
            try:
                read = read_annotation_records(dataroot, version, _KEEP_ALIVE)
                if read is None:
                    _write_columns(f, None)
                    return
                links, kept, by_list = read
                _write_columns(f, links)
                f.flush()
                _write_columns(f, plain_annotation_columns(kept, by_list))
            except BaseException:
                _write_columns(f, None, traceback.format_exc())
    finally:
        os._exit(0)


class AnnotationColumnsLoader:
    """`annotation_columns(dataroot, version)` started now, delivered by `result()` (None: general path).

    With fork (see `_fork_enabled`), a child parses `sample_annotation` (most of the bytes of the tables)
    while the parent reads the other tables; the child sends the token/prev/next columns as soon as it has
    them (the parent links them while the child extracts the other columns), then the rest: numpy arrays
    and newline-joined strings (`_write_columns`; no pickle). The child leaves with `os._exit`, so its
    millions of records are never freed one by one. Otherwise everything runs in-process, same result."""

    def __init__(self, dataroot: str | os.PathLike, version: str) -> None:
        self._pid: int | None = None
        self._value: AnnotationColumns | None = None
        if not _fork_enabled():
            self._value = annotation_columns(dataroot, version)
            return
        self._pid, self._r = spawn(lambda w: _columns_child(w, dataroot, version))

    def result(self) -> AnnotationColumns | None:
        if self._pid is None:
            return self._value
        pid, self._pid = self._pid, None
        try:
            with os.fdopen(self._r, "rb") as f, gc_paused():
                links = _read_columns(f)
                if links is None:
                    return None
                neighbours = link_annotations(links)
                plain = _read_columns(f)
                if plain is None or neighbours is None:
                    return None
                self._value = finish_annotation_columns(links, neighbours, plain)
        finally:
            os.waitpid(pid, 0)
        return self._value

    def cancel(self) -> None:
        """Stop the child if it is still running (the parent failed, or no longer needs it)."""
        if self._pid is not None:
            kill_child(self._pid, self._r)
            self._pid = None


def _read_exact(f, n: int) -> bytearray:
    return read_exact(f, n, "annotation columns")

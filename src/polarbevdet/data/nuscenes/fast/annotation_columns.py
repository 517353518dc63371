"""Fast path of the GT annotations for `prepare-data`: the whole `sample_annotation` table as columns.

`polarbevdet.data.nuscenes.annotations` is the reference (general path: any table, one-line errors for every malformed
record). This module accelerates well-formed tables: `annotation_parse.decode_part` turns each chunk of the JSON
text into numpy columns (tokens as bytes, no Python string per token) and `annotation_join.AnnotationJoin` joins
it to the small tables (sample rows, instance classes, attribute names: sorted numeric keys of the hex tokens)
where it was decoded; here the chunks are linked (prev/next) and given their velocities by the devkit rule
(`annotations.devkit_velocity`). `AnnotationColumnsLoader` shares the chunks between two processes (a queue).

Whenever anything is unusual (a bad type, a dangling or repeated token, a non-hex token, an unknown attribute,
an annotation whose neighbour is of a dropped category) the result is None and the caller takes the general
path, which yields identical results (tests/data/test_annotation_columns.py) or names the problem. Data crosses
the process boundary in the one wire format of `utils.forked` (a JSON header; arrays in shared memory), never
pickle.
"""

from __future__ import annotations

import mmap
import os
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from polarbevdet.data.nuscenes.fast.annotation_join import RACK_LABEL, AnnotationJoin, KeyIndex, unique_upper
from polarbevdet.data.nuscenes.fast.annotation_parse import decode_part
from polarbevdet.data.nuscenes.annotations import FlatAnnotations, devkit_velocity
from polarbevdet.data.classes import DETECTION_CLASSES
from polarbevdet.data.infofiles.info_columns import decode, trimmed_bytes
from polarbevdet.data.nuscenes.fast.table_text import chunk, chunk_bounds
from polarbevdet.data.nuscenes.tables import NuScenesTables, gc_paused
from polarbevdet.utils.forked import SharedBuffer, fork_allowed, kill_child, receive_message, send_message, spawn


class Chunks:
    """Where the rows of each decoded chunk start among all rows (file order), and the last rows resolved."""

    def __init__(self, lengths: list[int]) -> None:
        self.starts = np.concatenate([[0], np.cumsum(lengths, dtype=np.int64)])
        self._last: tuple[np.ndarray, list] | None = None

    def plan(self, rows: np.ndarray) -> list[tuple[Any, np.ndarray]]:
        """For each chunk: (where in the result, which of its rows) of the global `rows`."""
        if self._last is not None and self._last[0] is rows:
            return self._last[1]
        part = np.searchsorted(self.starts, rows, side="right") - 1
        order = None if (part[1:] >= part[:-1]).all() else np.argsort(part, kind="stable")
        cut = np.searchsorted(part if order is None else part[order], np.arange(len(self.starts)))
        plan = []
        for c in range(len(self.starts) - 1):
            where = slice(cut[c], cut[c + 1]) if order is None else order[cut[c]:cut[c + 1]]
            plan.append((where, rows[where] - self.starts[c]))
        self._last = (rows, plan)
        return plan


class Parted:
    """One column of the decoded chunks, kept as the chunks' arrays: rows are gathered without concatenating."""

    def __init__(self, arrays: list[np.ndarray], chunks: Chunks) -> None:
        self.arrays, self.chunks = arrays, chunks

    def __len__(self) -> int:
        return int(self.chunks.starts[-1])

    def __getitem__(self, rows: np.ndarray) -> np.ndarray:
        first = self.arrays[0]
        out = np.empty((len(rows), *first.shape[1:]), dtype=first.dtype)
        for (where, mine), a in zip(self.chunks.plan(rows), self.arrays):
            out[where] = a[mine]
        return out


@dataclass
class AnnotationColumns:
    """The detection-class and bicycle-rack annotations of the whole `sample_annotation` table, in table order,
    as columns; `load_annotations_flat(..., columns=)` and `samples.load_sample_columns` select from them."""

    sample_row: np.ndarray  # N int64  row of the annotation's sample in table `sample`
    label: np.ndarray  # N int8  index into DETECTION_CLASSES, or RACK_LABEL
    token: np.ndarray | Parted  # N 'S32'
    instance_token: np.ndarray | Parted  # N 'S32'
    attribute: np.ndarray  # N int8  index into attribute_vocab ('' first)
    attribute_vocab: list[str]
    visibility: np.ndarray  # N int16  index into visibility_vocab
    visibility_vocab: list[str]
    translation: np.ndarray  # N, 3
    size_wlh: np.ndarray | Parted  # N, 3
    rotation: np.ndarray | Parted  # N, 4
    velocity: np.ndarray  # N, 2  devkit box_velocity rule (`annotations.devkit_velocity`)
    num_lidar_pts: np.ndarray | Parted  # N int64
    num_radar_pts: np.ndarray | Parted  # N int64

    def _rows(self, tables: NuScenesTables, order_tokens: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position among `order_tokens` of every row, detection rows, rack rows), each sample-major."""
        sample_index = tables.index("sample")
        want_of_row = np.full(len(tables.table("sample")), -1, dtype=np.int64)
        want_of_row[[sample_index[t] for t in order_tokens]] = np.arange(len(order_tokens))
        sel = want_of_row[self.sample_row]  # -1: not requested
        det = np.flatnonzero((sel >= 0) & (self.label >= 0))
        rack = np.flatnonzero((sel >= 0) & (self.label == RACK_LABEL))
        return sel, det[np.argsort(sel[det], kind="stable")], rack[np.argsort(sel[rack], kind="stable")]

    def select(self, tables: NuScenesTables, order_tokens: list[str]) -> FlatAnnotations:
        """The annotations of the samples `order_tokens` (unique, known), as `annotations.load_annotations_flat`."""
        sel, d, k = self._rows(tables, order_tokens)
        return FlatAnnotations(
            sample_tokens=order_tokens, sample=sel[d], tokens=decode(self.token[d]),
            instance_tokens=decode(self.instance_token[d]),
            detection_names=[DETECTION_CLASSES[i] for i in self.label[d].tolist()],
            translation=self.translation[d], size_wlh=self.size_wlh[d], rotation=self.rotation[d],
            velocity=self.velocity[d], attribute_names=[self.attribute_vocab[i] for i in self.attribute[d].tolist()],
            num_lidar_pts=self.num_lidar_pts[d], num_radar_pts=self.num_radar_pts[d],
            visibility_tokens=[self.visibility_vocab[i] for i in self.visibility[d].tolist()],
            rack_sample=sel[k], rack_translation=self.translation[k], rack_size_wlh=self.size_wlh[k],
            rack_rotation=self.rotation[k],
        )

    def select_coded(self, tables: NuScenesTables, order_tokens: list[str]) -> "SelectedAnnotations":
        """`CodedAnnotations.from_flat(self.select(...))`, computed without a string per annotation; its large
        columns are gathered when read (`SelectedAnnotations`)."""
        sel, d, _ = self._rows(tables, order_tokens)
        return SelectedAnnotations(self, sel[d], d)


class SelectedAnnotations:
    """The fields of `CodedAnnotations` for rows `d` of `AnnotationColumns`. The small ones are computed at once; each
    large one is gathered when it is read and not kept, so that a caller reading each once (`samples.gt_arrays`)
    holds only the columns it still uses."""

    def __init__(self, columns: AnnotationColumns, sample: np.ndarray, d: np.ndarray) -> None:
        self._c, self._d = columns, d
        self.sample = sample  # N int64  index into the requested samples (non-decreasing)
        self.attribute, self.attribute_vocab = _first_seen(columns.attribute[d], columns.attribute_vocab)
        self.visibility, self.visibility_vocab = _first_seen(columns.visibility[d], columns.visibility_vocab)

    label = property(lambda self: self._c.label[self._d].astype(np.int16))
    translation = property(lambda self: self._c.translation[self._d])
    size_wlh = property(lambda self: self._c.size_wlh[self._d])
    rotation = property(lambda self: self._c.rotation[self._d])
    velocity = property(lambda self: self._c.velocity[self._d])
    num_lidar_pts = property(lambda self: self._c.num_lidar_pts[self._d])
    num_radar_pts = property(lambda self: self._c.num_radar_pts[self._d])
    instance_token = property(lambda self: trimmed_bytes(self._c.instance_token[self._d]))
    token = property(lambda self: trimmed_bytes(self._c.token[self._d]))


def _first_seen(code: np.ndarray, vocab: list[str]) -> tuple[np.ndarray, list[str]]:
    """Codes and vocabulary renumbered in first-seen order (as `info_columns.codes` numbers them)."""
    present = np.flatnonzero(np.bincount(code, minlength=len(vocab)))  # a few codes: one pass for each
    order = present[np.argsort([int(np.argmax(code == c)) for c in present.tolist()])]
    remap = np.zeros(len(vocab), dtype=np.int16)
    remap[order] = np.arange(order.size, dtype=np.int16)
    return remap[code], [vocab[i] for i in order.tolist()]


# -- linking the joined parts -------------------------------------------------------------------------------------
PARTED = ("token", "instance_token", "size", "rotation", "num_lidar_pts", "num_radar_pts",  # not concatenated
          "prev_key", "next_key")


def _joined(parts_: list[dict[str, Any]]) -> dict[str, Any]:
    """The columns of the parts: those the link needs concatenated, `PARTED` ones as `Parted`."""
    vocab = list(dict.fromkeys(v for p in parts_ for v in p["visibility_vocab"]))
    index = {v: i for i, v in enumerate(vocab)}
    chunks = Chunks([len(p["label"]) for p in parts_])
    out: dict[str, Any] = {"visibility_vocab": vocab}
    out["visibility"] = np.concatenate([np.array([index[v] for v in p["visibility_vocab"]], dtype=np.int16)[
        p["visibility"]] if len(p["visibility"]) else p["visibility"] for p in parts_])
    for name in parts_[0]:
        if name not in out:
            arrays = [p[name] for p in parts_]
            out[name] = Parted(arrays, chunks) if name in PARTED else np.concatenate(arrays)
    return out


def _chain_neighbours(instance: np.ndarray, when: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row of the annotation before and after each one of the same instance in time (-1: none), from one sort
    by (instance, time): the prev / next of every consistent table, which the caller verifies by token."""
    key = instance.astype(np.int64)  # N  instance-major, then time
    key *= int(when.max(initial=0)) + 1
    key += when
    order = np.argsort(key)
    del key
    same = np.flatnonzero(instance[order[1:]] == instance[order[:-1]])  # order[same] precedes order[same + 1]
    before, after = np.full(len(order), -1, dtype=np.int64), np.full(len(order), -1, dtype=np.int64)
    first, second = order[same], order[same + 1]
    before[second], after[first] = first, second
    return before, after


def _linked(guess: np.ndarray, has: np.ndarray, link_key: Parted, token_key: np.ndarray) -> np.ndarray:
    """Where `guess` (row or -1) names the row whose token is the link's (`link_key`), for the rows that `has` one:
    that row; elsewhere -1. Chunk by chunk, one half of the keys at a time (no (N, 2) gathers)."""
    ok = has & (guess >= 0)
    starts = link_key.chunks.starts
    for c, keys in enumerate(link_key.arrays):
        rows = slice(starts[c], starts[c + 1])
        at = np.maximum(guess[rows], 0)
        for half in (0, 1):
            ok[rows] &= token_key[at, half] == keys[:, half]
    return np.where(ok, guess, -1)


def build_columns(join: AnnotationJoin, parts_: list[dict[str, Any]]) -> AnnotationColumns | None:
    """`AnnotationColumns` of the joined parts (`AnnotationJoin.apply` of `annotation_parse.decode_part`, in file
    order): prev/next linked by token, velocities by the devkit rule; None when the fast path does not apply.
    Written for a small peak of memory (about a million rows on trainval): every temporary goes when used."""
    p = _joined(parts_)
    rows, trans = p["sample_row"], p["translation"]
    n = len(rows)
    token_key = p.pop("token_key")
    if not unique_upper(token_key, p["dropped_token_key"]):
        return None
    # A consistent table chains each instance's annotations in time: one sort gives every prev and next, each
    # verified against the token in its field; the rest (if any) are searched among all tokens, dropped ones too.
    time_rank = np.empty(len(join.sample_timestamp), dtype=np.int64)
    time_rank[np.argsort(join.sample_timestamp, kind="stable")] = np.arange(len(time_rank))
    guesses = _chain_neighbours(p.pop("instance_row"), time_rank[rows])
    index: KeyIndex | None = None
    pos, has = {}, {}
    for name, guess in zip(("prev", "next"), guesses):
        has[name], link_key = p[f"has_{name}"], p.pop(f"{name}_key")
        pos[name] = _linked(guess, has[name], link_key, token_key)
        rest = np.flatnonzero(has[name] & (pos[name] < 0))
        if rest.size:
            index = index or KeyIndex(np.concatenate([token_key, p["dropped_token_key"]]))  # rows >= n: dropped
            found = index.find(link_key[rest])
            if ((found < 0) | (found >= n)).any():
                return None  # dangling, or a neighbour of a dropped category (not in real data): general path
            pos[name][rest] = found
        del link_key
    del guesses, token_key, index
    me = np.arange(n)
    first, last = np.where(has["prev"], pos.pop("prev"), me), np.where(has["next"], pos.pop("next"), me)
    del me
    first_ts, last_ts = join.sample_timestamp[rows[first]], join.sample_timestamp[rows[last]]
    xy = trans[:, :2]
    vel = devkit_velocity(xy[first], first_ts, xy[last], last_ts, has_prev=has["prev"], has_next=has["next"])
    return AnnotationColumns(
        sample_row=rows, label=p["label"], token=p["token"], instance_token=p["instance_token"],
        attribute=p["attribute"], attribute_vocab=["", *join.attribute_names],
        visibility=p["visibility"], visibility_vocab=list(p["visibility_vocab"]),
        translation=trans, size_wlh=p["size"], rotation=p["rotation"], velocity=vel,
        num_lidar_pts=p["num_lidar_pts"], num_radar_pts=p["num_radar_pts"])


def _decode_joined(join: AnnotationJoin, buf: Any) -> dict[str, Any] | None:
    part = decode_part(buf)
    return join.apply(part) if part is not None else None


def annotation_columns(dataroot: str | os.PathLike, version: str) -> AnnotationColumns | None:
    """`AnnotationColumns` of `<dataroot>/<version>/`, in-process; None when the fast path does not apply (module
    docstring)."""
    tables = NuScenesTables(dataroot, version)
    with gc_paused():
        return _in_process(tables, _read(tables))


def _read(tables: NuScenesTables) -> Any:
    """The text of `sample_annotation.json` as a private (copy-on-write) memory map: no copy of the file, and
    writable in place for `table_text.chunk`; None if it cannot be mapped (general path)."""
    try:
        with open(Path(tables.table_dir) / "sample_annotation.json", "rb") as f:
            return mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_COPY)
    except (OSError, ValueError):  # unreadable, or empty (cannot be mapped)
        return None


CHUNK_BYTES = 32 << 20  # about 60k annotations: fine enough to balance, coarse enough to be cheap


def _bounds(data: Any) -> list[int] | None:
    """`chunk_bounds` of the whole text in chunks of about CHUNK_BYTES (None: general path)."""
    return chunk_bounds(data, min(255, max(1, len(data) // CHUNK_BYTES)))


def _in_process(tables: NuScenesTables, data: Any, bounds: list[int] | None = None) -> AnnotationColumns | None:
    """All chunks decoded and joined here, one after the other."""
    bounds = bounds or (_bounds(data) if data is not None else None)
    join = AnnotationJoin.from_tables(tables) if bounds is not None else None
    if join is None:
        return None
    parts = []
    for j in range(len(bounds) - 1):
        parts.append(_decode_joined(join, chunk(data, bounds, j)))
        if parts[-1] is None:
            return None
    return build_columns(join, parts)


# -- two processes, one queue of chunks ---------------------------------------------------------------------
def _fork_enabled() -> bool:
    """As the metric's loader: not without `os.fork`, with POLARBEV_PREPARE_FORK=0, or once torch is imported."""
    return fork_allowed("POLARBEV_PREPARE_FORK")


def _take(queue_fd: int) -> int | None:
    """The next chunk of the shared queue (a pipe of chunk numbers, one byte each: a read takes exactly one)."""
    b = os.read(queue_fd, 1)
    return b[0] if b else None


def _child(w: int, tables: NuScenesTables, data: Any, bounds: list[int], queue_fd: int, shared: SharedBuffer,
           first: Callable[[], dict[str, Any] | None] | None) -> None:  # pragma: no cover
    try:
        with os.fdopen(w, "wb") as f:
            try:
                with gc_paused():
                    join = AnnotationJoin.from_tables(tables)  # its own parse of the four small tables
                # first message: the join, for the parent's own chunks (it need not build it again)
                send_message(f, header={"join": join is not None}, columns=join.to_columns() if join else None,
                             shared=shared)
                f.flush()  # the parent may be waiting for it
                if first is not None:  # then the caller's first task (`AnnotationColumnsLoader.first`)
                    with gc_paused():
                        columns = first()
                    send_message(f, header={"first": columns is not None}, columns=columns, shared=shared)
                    f.flush()
                while join is not None and (j := _take(queue_fd)) is not None:
                    with gc_paused():
                        part = _decode_joined(join, chunk(data, bounds, j))
                    send_message(f, header={"chunk": j, "ok": part is not None}, columns=part, shared=shared)
                    if part is None:
                        break
                send_message(f, header={"done": True})
            except BaseException:
                send_message(f, header={"error": traceback.format_exc()})
    finally:
        os._exit(0)


class AnnotationColumnsLoader:
    """`annotation_columns(dataroot, version)` started now, delivered by `result()` (None: general path).

    With fork (`_fork_enabled`), `sample_annotation.json` is cut into chunks of whole records (a queue: a pipe of
    chunk numbers). A child starts decoding chunks at once; the parent reads the other tables and builds the
    sample columns, then `result()` takes the remaining chunks itself, so the work evens out whatever the load
    of the machine. The child's columns come back through anonymous shared memory (`utils.forked.SharedBuffer`:
    no copy through the pipe). Otherwise everything runs in-process at `result()`, same result.

    `first`: a task of the caller (named columns, or None) that the child runs before its chunks, while the
    parent does its own first work; `first()` delivers its result (run in-process when there is no child)."""

    def __init__(self, dataroot: str | os.PathLike, version: str, *,
                 first: Callable[[], dict[str, Any] | None] | None = None) -> None:
        self._tables = NuScenesTables(dataroot, version)
        self._pid: int | None = None
        self._forked = False  # a child was started (it runs the `first` task)
        self._task, self._task_done, self._task_result = first, False, None
        self._file: Any = None  # the child's pipe, opened at its first read
        self._join: tuple[dict, dict] | None = None  # the child's first message, once read
        self._data: Any = _read(self._tables)
        self._bounds = _bounds(self._data) if self._data is not None else None
        if self._bounds is None or len(self._bounds) < 3 or not _fork_enabled():
            return
        n = len(self._bounds) - 1
        qr, qw = os.pipe()
        os.write(qw, bytes(range(n)))
        os.close(qw)
        self._queue = qr
        self._shared = SharedBuffer(len(self._data))  # the columns of a chunk take less than its text
        tables, data, bounds, shared = self._tables, self._data, self._bounds, self._shared
        self._pid, self._r = spawn(lambda w: _child(w, tables, data, bounds, qr, shared, first))
        self._forked = True

    def first(self) -> dict[str, Any] | None:
        """The result of the `first` task (None without one), computed once: by the child, or here."""
        if self._task is None or self._task_done:
            return self._task_result
        self._task_done = True
        if not self._forked:
            with gc_paused():
                self._task_result = self._task()
        else:
            self._join_message()
            header, columns = self._receive(self._pipe())
            self._task_result = columns if header.get("first") else None
        return self._task_result

    def _pipe(self):
        if self._file is None:
            self._file = os.fdopen(self._r, "rb")
        return self._file

    def _join_message(self) -> tuple[dict, dict]:
        if self._join is None:
            self._join = self._receive(self._pipe())
        return self._join

    def result(self, tables: NuScenesTables | None = None) -> AnnotationColumns | None:
        """The columns (None: general path). `tables`: the parent's tables, already parsed (reused)."""
        tables = tables or self._tables
        data, self._data = self._data, None
        if data is None or self._bounds is None:
            self.cancel()
            return None
        with gc_paused():
            if self._pid is None:
                return _in_process(tables, data, self._bounds)
            pid, self._pid = self._pid, None
            return self._together(data, pid)

    def _together(self, data: Any, pid: int) -> AnnotationColumns | None:
        got: dict[int, dict[str, Any] | None] = {}
        ok, finished, join = True, False, None
        try:
            f = self._pipe()
            header, columns = self._join_message()
            self.first()  # its message comes next, if the caller has not taken it
            if header.get("join"):  # the child's join (its first message), for our own chunks
                join = AnnotationJoin.from_columns(columns)
                while ok and (j := _take(self._queue)) is not None:
                    got[j] = _decode_joined(join, chunk(data, self._bounds, j))
                    ok = got[j] is not None
            else:
                ok = False
            while ok:
                header, columns = self._receive(f)
                if header.get("done"):
                    break
                got[header["chunk"]], ok = columns, header["ok"]
            finished = ok  # else the child is not needed any more (and may be blocked on a full pipe)
        finally:
            self._file.close()
            os.close(self._queue)
            if finished:
                os.waitpid(pid, 0)
            else:  # stopped early: the child may be blocked on the pipe (closed above)
                kill_child(pid, None)
        if not ok or join is None or len(got) != len(self._bounds) - 1:
            return None
        columns = build_columns(join, [got[j] for j in range(len(got))])
        self._shared = None  # the columns keep views into it where they hold the child's arrays
        return columns

    def _receive(self, f) -> tuple[dict, dict]:
        header, columns = receive_message(f, "annotation columns", shared=self._shared)
        if "error" in header:
            raise RuntimeError("annotation columns failed in a child process:\n" + header["error"])
        return header, columns

    def cancel(self) -> None:
        """Stop the child if it is still running (the parent failed, or no longer needs it)."""
        self._data = None
        if self._pid is not None:
            os.close(self._queue)
            if self._file is not None:  # it owns the pipe's descriptor
                self._file.close()
                kill_child(self._pid, None)
            else:
                kill_child(self._pid, self._r)
            self._pid = None

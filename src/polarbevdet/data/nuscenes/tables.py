"""Read the 13 JSON tables of a nuScenes version folder and look records up by token.

This is the only place that parses the tables. It does not import torch, so that the metric (which loads GT
from the tables) starts fast. Every reference that callers follow goes through `NuScenesTables.get`, which
turns a dangling token into a one-line `UserError` naming the table, the token and the field it came from.

Tables are parsed lazily, on first use, strictly (`polarbevdet.data.nuscenes.table_schema`: the JSON type of every
schema field at every level, repeated keys, nesting; msgspec under the schema, else orjson / json).
"""

from __future__ import annotations

import contextlib
import gc
import os
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from polarbevdet.data.classes import TABLE_NAMES
from polarbevdet.data.nuscenes.table_schema import decode_table
from polarbevdet.errors import UserError
from polarbevdet.utils import strict_json

Record = dict[str, Any]


@contextlib.contextmanager
def gc_paused(freeze: bool = False) -> Iterator[None]:
    """Pause the cyclic garbage collector while millions of acyclic dicts/lists are built.

    Parsing the trainval tables creates ~10 M containers. With the collector on, allocation triggers
    collections that walk all of them again and again (it more than doubles the load time, and later
    full collections cost seconds each). With `freeze`, the objects that exist at the end are moved to
    the permanent generation (`gc.freeze`), so later collections skip them; they are still freed by
    reference counting as usual. Restores the collector's previous state.
    """
    was = gc.isenabled()
    gc.disable()
    try:
        yield
        if freeze:
            gc.freeze()
    finally:
        if was:
            gc.enable()


def _read_table(path: Path, name: str) -> list[Record]:
    """Table `name` from `path`, strictly (`table_schema.decode_table`: types, repeated keys, nesting)."""
    data = strict_json.read_bytes(path, what=f"table {name}")
    if len(data) < (1 << 20):
        return decode_table(data, name, str(path))
    gc.collect()  # so that no garbage cycle of the caller is frozen with the table (frozen tables are skipped)
    with gc_paused(freeze=True):
        return decode_table(data, name, str(path))


def read_json_file(path: str | os.PathLike, what: str = "JSON file") -> Any:
    """Parse a (small) JSON file strictly (`strict_json.load`), with a one-line error if it is missing or malformed."""
    return strict_json.load(path, what=what)


def is_plain_relative(relative: Any) -> bool:
    """Whether `relative` is a relative file name that is already normal (every real nuScenes name): no '.' or
    '..' component, no empty component, no backslash, NUL or drive; `check_relative_name` returns it unchanged."""
    return (type(relative) is str and relative != "" and relative[0] not in "./\\" and relative[-1] != "/"
            and "/." not in relative and "//" not in relative and "\\" not in relative and "\x00" not in relative
            and relative[1:2] != ":")


def all_plain_relative(names: list[Any] | np.ndarray) -> bool:
    """`all(map(is_plain_relative, names))`, with a few vectorised searches over the joined names when every name
    is a string (a name with a newline takes the one-by-one test). `names` may also be an 'S' array of UTF-8
    names (as the info files store them)."""
    if isinstance(names, np.ndarray):
        if names.dtype.kind != "S":
            return False
        try:
            names = [b.decode("utf-8") for b in names.reshape(-1).tolist()]
        except UnicodeDecodeError:
            return False
    if not names:
        return True
    if set(map(type, names)) != {str}:
        return False
    text = "\n" + "\n".join(names) + "\n"
    if text.count("\n") != len(names) + 1:
        return all(map(is_plain_relative, names))  # a newline inside a name
    try:
        data = text.encode("utf-8")  # bytes below 0x80 are the ASCII characters themselves
    except UnicodeEncodeError:  # a lone surrogate
        return all(map(is_plain_relative, names))
    # empty, '.' or '/' first, '/' last, '/.' or '//' inside: a '\n' or '/' followed by a '\n', '/' or '.'
    if "\\" in text or "\x00" in text or _separator_pair(data):
        return False
    return ":" not in text or all(n[1:2] != ":" for n in names)  # no drive letter


PAIR_BLOCK = 1 << 20  # bytes per step of `_separator_pair` (its temporaries stay in the cache)


def _separator_pair(data: bytes) -> bool:
    """Whether a '\n' or '/' in `data` is followed by a '\n', '/' or '.' (numpy, block by block)."""
    a = np.frombuffer(data, dtype=np.uint8)
    for lo in range(0, max(a.size - 1, 0), PAIR_BLOCK):
        x = a[lo:lo + PAIR_BLOCK + 1]
        sep = (x == 10) | (x == 47)
        if (sep[:-1] & (sep[1:] | (x[1:] == 46))).any():
            return True
    return False


def check_relative_name(relative: Any, what: str | Callable[[], str], *, dataroot: str | os.PathLike = "") -> str:
    """Validate a file name taken from the tables and return it normalised ('a/./b' -> 'a/b').

    The check is lexical (no file-system access, so it is cheap enough for millions of names): the name
    must be a non-empty relative path without NUL bytes whose normalised form does not climb out of the
    dataroot with '..'. Symbolic links that the user placed inside the dataroot (e.g. `samples/` on
    another disk, common for the 300 GB release) are therefore followed, as they should be.
    `what` names the record and field the name came from (for the error message), or is a function
    that returns that name (formatted only when needed).
    """
    if is_plain_relative(relative):
        return relative  # fast path (every real nuScenes name): already normal, no '.'/'..' component
    if callable(what):
        what = what()
    if not isinstance(relative, str) or not relative or "\x00" in relative:
        raise UserError(f"{what}: file name {relative!r} must be a relative path inside the dataroot {dataroot}")
    if os.path.isabs(relative) or relative.startswith(("/", "\\")) or (len(relative) > 1 and relative[1] == ":"):
        raise UserError(f"{what}: file name {relative!r} is absolute; expected a path inside the dataroot {dataroot}")
    norm = os.path.normpath(relative)
    probe = os.path.normpath(relative.replace("\\", "/")) if "\\" in relative else norm  # Windows separators
    if probe in (".", "..") or probe.startswith("../") or norm in (".", "..") or norm.startswith("../"):
        raise UserError(f"{what}: file name {relative!r} escapes the dataroot {dataroot}")
    return norm


def safe_data_path(dataroot: str | os.PathLike, relative: str, what: str) -> Path:
    """The path of a file named by the tables; the name must stay inside the dataroot.

    See `check_relative_name` for the rule (lexical: '..' may not leave the dataroot; absolute names are
    rejected). `what` names the record and field the name came from (for the error message).
    """
    return Path(dataroot) / check_relative_name(relative, what, dataroot=dataroot)


class NuScenesTables:
    """The tables of `<dataroot>/<version>/`, parsed on demand and indexed by token."""

    def __init__(self, dataroot: str | os.PathLike, version: str) -> None:
        self.dataroot = Path(dataroot)
        self.version = version
        if not self.dataroot.is_dir():
            raise UserError(f"dataroot {self.dataroot}: folder not found")
        if not version or "/" in version or "\\" in version or version in (".", ".."):
            raise UserError(f"version {version!r}: expected a folder name such as v1.0-trainval")
        self.table_dir = self.dataroot / version
        if not self.table_dir.is_dir():
            found = sorted(p.name for p in self.dataroot.iterdir() if p.is_dir() and (p / "sample.json").is_file())
            hint = f" (version folders here: {', '.join(found)})" if found else ""
            raise UserError(f"version {version!r}: folder {self.table_dir} not found{hint}")
        missing = [n for n in TABLE_NAMES if not (self.table_dir / f"{n}.json").is_file()]
        if missing:
            raise UserError(f"{self.table_dir}: missing table(s) {', '.join(n + '.json' for n in missing)}")
        self._tables: dict[str, list[Record]] = {}
        self._index: dict[str, dict[str, int]] = {}

    # -- loading -------------------------------------------------------------------------------------
    def table(self, name: str) -> list[Record]:
        """All records of a table, in file order."""
        if name not in self._tables:
            if name not in TABLE_NAMES:
                raise KeyError(name)
            self._tables[name] = _read_table(self.table_dir / f"{name}.json", name)
        return self._tables[name]

    def index(self, name: str) -> dict[str, int]:
        """token -> position in `table(name)`; duplicate or missing tokens are errors."""
        if name not in self._index:
            records = self.table(name)
            try:
                idx = {rec["token"]: i for i, rec in enumerate(records)}
            except (KeyError, TypeError):
                bad = next(i for i, r in enumerate(records) if not isinstance(r, dict) or "token" not in r)
                raise UserError(f"table {name}: record #{bad} has no 'token' field") from None
            if len(idx) != len(records):
                seen: set[str] = set()
                dup = next(r["token"] for r in records if r["token"] in seen or seen.add(r["token"]))
                raise UserError(f"table {name}: token {dup} appears more than once")
            self._index[name] = idx
        return self._index[name]

    def release(self, *names: str) -> None:
        """Drop the parsed records and index of these tables (their memory serves what follows); a later use
        parses them again."""
        for n in names:
            self._tables.pop(n, None)
            self._index.pop(n, None)

    def load(self, names: Iterable[str] = TABLE_NAMES) -> "NuScenesTables":
        """Parse and index the given tables now (all 13 by default)."""
        for n in names:
            self.index(n)
        return self

    # -- lookup --------------------------------------------------------------------------------------
    def get(self, name: str, token: str, source: tuple[str, str, str] | None = None) -> Record:
        """The record of table `name` with `token`.

        `source` = (table, token, field) of the record whose field holds the reference; it makes the
        error for a dangling token name where the reference came from.
        """
        pos = self.index(name).get(token) if isinstance(token, str) else None
        if pos is None:
            if source is None:
                raise UserError(f"table {name}: no record with token {token!r}")
            src_table, src_token, field = source
            raise UserError(
                f"table {src_table}: record {src_token} field '{field}' refers to {token!r}, "
                f"which is not in table {name}"
            )
        return self._tables[name][pos]

    def field(self, name: str, record: Record, field: str) -> Any:
        """`record[field]`, with a one-line error naming the table and token when it is absent."""
        try:
            return record[field]
        except KeyError:
            raise UserError(f"table {name}: record {record.get('token', '?')} has no field '{field}'") from None

    def follow(self, name: str, record: Record, field: str, target: str) -> Record:
        """Follow the reference `record[field]` of table `name` into table `target`."""
        return self.get(target, self.field(name, record, field), source=(name, record.get("token", "?"), field))

    def data_path(self, relative: str, what: str) -> Path:
        return safe_data_path(self.dataroot, relative, what)

"""The JSON types of the 13 nuScenes tables, checked when a table is read (strict input, `utils.strict_json`).

Every table is a JSON list of objects. The fields of the nuScenes schema have fixed JSON types (below); a field of
the wrong type, at any level (`translation[1]` a string, `attribute_tokens` an object), is a one-line error naming
the table, the record and the field. Fields may be absent (the code that needs one names it when it is missing);
fields outside the schema are kept, whatever their JSON value, within the nesting limit. Numbers in tables must be
finite. Repeated keys are errors, as everywhere.

Fast path: msgspec decodes the table straight into dicts under this schema (C-level type checks) and the key count
is compared with the ':' count of the text (`strict_json.check_unique_keys`); msgspec drops unknown fields, so any
difference — a field outside the schema, a repeated key, a ':' inside a string — sends the table to the general
path: orjson / json, the same checks in numpy-free Python passes, and the exact repeated-key search.
"""

from __future__ import annotations

import math
from functools import lru_cache
from itertools import chain
from operator import itemgetter
from typing import Any, TypedDict

import numpy as np

from polarbevdet.errors import UserError
from polarbevdet.utils import strict_json

STR, OPT_STR, INT, BOOL, NUMBERS, STRINGS, MATRIX = "str", "opt_str", "int", "bool", "numbers", "strings", "matrix"
_EXPECTED = {STR: "a string", OPT_STR: "a string", INT: "an integer", BOOL: "true or false",
             NUMBERS: "a list of finite numbers", STRINGS: "a list of strings",
             MATRIX: "a list of rows of finite numbers"}

# table -> field -> JSON type (nuScenes v1.0 schema; `category.index` exists in newer releases)
TABLE_FIELDS: dict[str, dict[str, str]] = {
    "attribute": {"token": STR, "name": STR, "description": STR},
    "calibrated_sensor": {"token": STR, "sensor_token": STR, "translation": NUMBERS, "rotation": NUMBERS,
                          "camera_intrinsic": MATRIX},
    "category": {"token": STR, "name": STR, "description": STR, "index": INT},
    "ego_pose": {"token": STR, "timestamp": INT, "rotation": NUMBERS, "translation": NUMBERS},
    "instance": {"token": STR, "category_token": STR, "nbr_annotations": INT, "first_annotation_token": STR,
                 "last_annotation_token": STR},
    "log": {"token": STR, "logfile": STR, "vehicle": STR, "date_captured": STR, "location": STR},
    "map": {"token": STR, "category": STR, "filename": STR, "log_tokens": STRINGS},
    "sample": {"token": STR, "timestamp": INT, "prev": STR, "next": STR, "scene_token": STR},
    "sample_annotation": {"token": STR, "sample_token": STR, "instance_token": STR, "visibility_token": OPT_STR,
                          "attribute_tokens": STRINGS, "translation": NUMBERS, "size": NUMBERS,
                          "rotation": NUMBERS, "prev": STR, "next": STR, "num_lidar_pts": INT,
                          "num_radar_pts": INT},
    "sample_data": {"token": STR, "sample_token": STR, "ego_pose_token": STR, "calibrated_sensor_token": STR,
                    "timestamp": INT, "fileformat": STR, "is_key_frame": BOOL, "height": INT, "width": INT,
                    "filename": STR, "prev": STR, "next": STR},
    "scene": {"token": STR, "log_token": STR, "nbr_samples": INT, "first_sample_token": STR,
              "last_sample_token": STR, "name": STR, "description": STR},
    "sensor": {"token": STR, "channel": STR, "modality": STR},
    "visibility": {"token": STR, "level": STR, "description": STR},
}
_PY = {STR: str, OPT_STR: "str | None", INT: int, BOOL: bool, NUMBERS: list[float], STRINGS: list[str],
       MATRIX: list[list[float]]}


@lru_cache(maxsize=None)
def _decoder(name: str):
    """msgspec decoder of table `name` into plain dicts typed by the schema (None without msgspec)."""
    try:
        import msgspec
    except ImportError:  # pragma: no cover - msgspec is a declared dependency
        return None
    fields = {f: (str | None if k == OPT_STR else _PY[k]) for f, k in TABLE_FIELDS[name].items()}
    record = TypedDict(f"{name}_record", fields, total=False)  # type: ignore[misc]
    return msgspec.json.Decoder(list[record])


def decode_table(data: bytes, name: str, source: str) -> list[dict[str, Any]]:
    """The records of table `name` from its JSON text, checked (module docstring); `source` names the file."""
    dec = _decoder(name)
    if dec is not None:
        import msgspec

        try:
            recs = dec.decode(data)
        except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
            recs = None
        if recs is not None and strict_json.count_colons(data) == sum(map(len, recs)):
            return recs
    doc = strict_json.parse(data, source=source)
    if not isinstance(doc, list):
        raise UserError(f"{source}: expected a JSON list of records, got {strict_json.describe(doc)}")
    check_records(name, doc)
    extra_pairs = extra_colons = 0
    for i, extra in _extra_fields(name, doc):  # fields outside the schema may nest
        p, c = strict_json.measure(extra, source=source, root=(i,), depth0=1)
        extra_pairs, extra_colons = extra_pairs + p - len(extra), extra_colons + c
    strict_json.check_unique_keys(data, pairs=sum(map(len, doc)) + extra_pairs, source=source,
                                  inner_colons=lambda: _colons(name, doc) + extra_colons)
    return doc


def _extra_fields(name: str, records: list[dict]) -> list[tuple[int, dict]]:
    """(record index, {field: value}) of the fields outside the schema."""
    known = TABLE_FIELDS[name]
    if sum(1 for r in records for k in r if k in known) == sum(map(len, records)):
        return []
    return [(i, {k: v for k, v in r.items() if k not in known}) for i, r in enumerate(records)
            if any(k not in known for k in r)]


def _colons(name: str, records: list[dict]) -> int:
    """':' inside the strings of the schema fields (those of other fields are counted with them)."""
    n = 0
    for field, kind in TABLE_FIELDS[name].items():
        if kind in (STR, OPT_STR):
            n += strict_json.strings_colons(r.get(field) for r in records)
        elif kind == STRINGS:
            n += strict_json.strings_colons(chain.from_iterable(r.get(field) or () for r in records))
    return n


def _token(rec: dict, i: int) -> str:
    tok = rec.get("token")
    return tok if isinstance(tok, str) else f"#{i}"


def check_records(name: str, records: list[Any]) -> None:
    """Every record an object, every schema field of its JSON type (one-line error naming the first bad one)."""
    table = f"table {name}"
    if not all(type(r) is dict for r in records):
        i = next(i for i, r in enumerate(records) if type(r) is not dict)
        raise UserError(f"{table}: record #{i}: expected an object, got {strict_json.describe(records[i])}")
    for field, kind in TABLE_FIELDS[name].items():
        try:
            values = list(map(itemgetter(field), records))
        except KeyError:  # the field is absent from some records: check the others
            values = [r[field] for r in records if field in r]
        if _all_ok(kind, values):
            continue
        for i, rec in enumerate(records):
            bad = _first_bad(kind, rec[field]) if field in rec else None
            if bad is not None:
                at, got = bad
                place = f"field '{field}'" + "".join(f"[{j}]" for j in at)
                raise UserError(f"{table}: record {_token(rec, i)} {place} = {strict_json.describe(got)}: "
                                f"expected {_element_expected(kind, at)}")
        raise UserError(f"{table}: field '{field}': expected {_EXPECTED[kind]}")  # pragma: no cover


def _finite(x: Any) -> bool:
    try:
        return math.isfinite(x)
    except OverflowError:  # an integer beyond float range
        return False


def _all_ok(kind: str, values: list[Any]) -> bool:
    types = set(map(type, values))
    if kind in (STR, INT, BOOL):
        return types <= {{STR: str, INT: int, BOOL: bool}[kind]}
    if kind == OPT_STR:
        return types <= {str, type(None)}
    if not types <= {list}:
        return False
    items = list(chain.from_iterable(values))
    if kind == STRINGS:
        return set(map(type, items)) <= {str}
    if kind == MATRIX:
        if not set(map(type, items)) <= {list}:
            return False
        items = list(chain.from_iterable(items))
    if not set(map(type, items)) <= {int, float}:
        return False
    try:
        return bool(np.isfinite(np.fromiter(items, dtype=np.float64, count=len(items))).all())
    except OverflowError:  # an integer beyond float range
        return False


def _first_bad(kind: str, v: Any) -> tuple[tuple[int, ...], Any] | None:
    """(index path, value) of the first part of `v` that breaks `kind`, or None."""
    if kind in (STR, INT, BOOL, OPT_STR):
        want = {STR: (str,), INT: (int,), BOOL: (bool,), OPT_STR: (str, type(None))}[kind]
        return None if type(v) in want else ((), v)
    if type(v) is not list:
        return (), v
    for i, x in enumerate(v):
        if kind == STRINGS:
            if type(x) is not str:
                return (i,), x
        elif kind == MATRIX:
            if type(x) is not list:
                return (i,), x
            for j, y in enumerate(x):
                if type(y) not in (int, float) or not _finite(y):
                    return (i, j), y
        elif type(x) not in (int, float) or not _finite(x):
            return (i,), x
    return None


def _element_expected(kind: str, at: tuple[int, ...]) -> str:
    if not at:
        return _EXPECTED[kind]
    if kind == STRINGS:
        return "a string"
    if kind == MATRIX and len(at) == 1:
        return "a row (a list of finite numbers)"
    return "a finite number"

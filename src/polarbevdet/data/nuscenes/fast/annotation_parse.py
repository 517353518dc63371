"""Decode (a range of the records of) `sample_annotation.json` straight into numpy columns.

The fast path of `annotation_columns`: msgspec decodes the records under the strict schema (every one of the 12
fields present, no other) and makes Python objects only for the numbers; every token field is left as raw JSON
(`msgspec.Raw`, never looked at) and read from the text itself with numpy: the position of every string (its
quotes), which strings are keys (followed by ':'), and the string that each token key's value is. No Python
string is made for the ~8 million tokens of trainval.

It applies to well-formed tables only: no backslash in the text (then quotes alone delimit the strings), exactly
12 keys per record (no repeated key), every token a string of 32 lowercase hex digits, `prev` / `next` such a
token or "", `attribute_tokens` a list of at most one. Anything else returns None and the caller takes the general
path, which names the problem. Processes share the work by chunks of whole records (`table_text.chunk_bounds`,
`table_text.chunk`: patched in place, no copy of the text). The text-level reading is `table_text`'s.
"""

from __future__ import annotations

from itertools import chain
from operator import attrgetter
from typing import Any

import msgspec
import numpy as np

from polarbevdet.data.nuscenes.fast.table_text import LBRACKET, NIBBLE, RBRACKET, TableText, packed_keys, skip_space

FIELDS = ("token", "sample_token", "instance_token", "visibility_token", "attribute_tokens", "translation", "size",
          "rotation", "prev", "next", "num_lidar_pts", "num_radar_pts")
TOKEN_FIELDS = ("token", "sample_token", "instance_token", "prev", "next")
_TEXT_FIELDS = (*TOKEN_FIELDS, "attribute_tokens")  # read from the text


class _Ann(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    token: msgspec.Raw
    sample_token: msgspec.Raw
    instance_token: msgspec.Raw
    visibility_token: str | None
    attribute_tokens: msgspec.Raw
    translation: tuple[float, float, float]
    size: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    prev: msgspec.Raw
    next: msgspec.Raw
    num_lidar_pts: int
    num_radar_pts: int


def decode_part(buf: Any) -> dict[str, Any] | None:
    """Columns of the records of the JSON array `buf` (table order), or None when the fast path does not apply.

    `token` and `instance_token` as 'S32' arrays (the info files store them); the `hex_keys` of every token field
    as `<name>_key` and of the attribute as `attribute_key` (the joins sort and search numbers; computed here so
    that processes share the work), `has_prev` / `has_next` / `has_attribute`; `visibility` int16 codes into
    `visibility_vocab` (None -> ""); `translation`, `size` (N, 3), `rotation` (N, 4), the two point counts (N,)."""
    text = TableText.scan(buf, FIELDS, _TEXT_FIELDS)
    if text is None:
        return None
    n = text.n
    floats, counts = np.empty((n, 10)), np.empty((n, 2), dtype=np.int64)
    vis: list[str] = []

    def take(recs: list, rows: slice) -> None:  # the numbers of a run of records
        nested = chain.from_iterable(map(attrgetter("translation", "size", "rotation"), recs))
        floats[rows] = np.fromiter(chain.from_iterable(nested), dtype=np.float64, count=10 * len(recs)).reshape(-1, 10)
        counts[rows] = np.fromiter(chain.from_iterable(map(attrgetter("num_lidar_pts", "num_radar_pts"), recs)),
                                   dtype=np.int64, count=2 * len(recs)).reshape(-1, 2)
        vis.extend(v or "" for v in map(attrgetter("visibility_token"), recs))

    if not text.decode(_Ann, take):
        return None
    out: dict[str, Any] = {}
    for name in TOKEN_FIELDS:
        got = text.tokens(name, may_be_empty=name in ("prev", "next"))
        if got is None:
            return None
        keys, digits, has = got
        out[f"{name}_key"] = keys if has.all() else _spread(keys, has)
        if name in ("token", "instance_token"):
            out[name] = digits.view("S32").reshape(n)
        elif name in ("prev", "next"):
            out[f"has_{name}"] = has
    attribute = _attribute(text)
    if attribute is None:
        return None
    out["attribute_key"], out["has_attribute"] = attribute
    vocab = list(dict.fromkeys(vis))
    index = {v: i for i, v in enumerate(vocab)}
    out["visibility"] = np.fromiter(map(index.__getitem__, vis), dtype=np.int16, count=n)
    out["visibility_vocab"] = vocab
    out["translation"], out["size"], out["rotation"] = floats[:, :3], floats[:, 3:6], floats[:, 6:]
    out["num_lidar_pts"], out["num_radar_pts"] = counts[:, 0], counts[:, 1]
    return out


def _spread(keys: np.ndarray, has: np.ndarray) -> np.ndarray:
    """(K, 2) keys of the records `has` marks -> (n, 2), zeros elsewhere."""
    out = np.zeros((has.size, 2), dtype=np.uint64)
    out[has] = keys
    return out


def _attribute(text: TableText) -> tuple[np.ndarray, np.ndarray] | None:
    """(n, 2) `hex_keys` of each record's attribute (zeros: none) and (n,) whether it has one; None unless every
    `attribute_tokens` is a list of no token or one."""
    a, start, end = text.a, text.start, text.end
    value = text.value_start("attribute_tokens")
    if not (a[value] == LBRACKET).all():
        return None
    value = skip_space(a, value + 1)
    has = a[value] != RBRACKET
    string = text.key_of["attribute_tokens"][has] + 1  # the string after the key: the one token, if any
    if has.any() and string[-1] >= start.size:
        return None
    value = value[has]
    if not ((start[string] == value).all() and (end[string] - value - 1 == 32).all()
            and (a[skip_space(a, end[string] + 1)] == RBRACKET).all()):
        return None  # not a token, or more than one attribute
    nib = NIBBLE[text.window(32)[value + 1]]
    if not (nib < 16).all():
        return None
    return _spread(packed_keys(nib), has), has

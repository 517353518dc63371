"""Decode (a range of the records of) `sample_annotation.json` straight into numpy columns.

The fast path of `annotation_columns`: msgspec decodes the records under the strict schema (every one of the 12
fields present, no other) and makes Python objects only for the numbers; every token field is left as raw JSON
(`msgspec.Raw`, never looked at) and read from the text itself with numpy: the position of every string (its
quotes), which strings are keys (followed by ':'), and the string that each token key's value is. No Python
string is made for the ~8 million tokens of trainval.

It applies to well-formed tables only: no backslash in the text (then quotes alone delimit the strings), exactly
12 keys per record (no repeated key), every token a string of 32 lowercase hex digits, `prev` / `next` such a
token or "", `attribute_tokens` a list of at most one. Anything else returns None and the caller takes the general
path, which names the problem. Processes share the work by chunks of whole records (`chunk_bounds`, `chunk`:
patched in place, no copy of the text).
"""

from __future__ import annotations

from functools import lru_cache
from itertools import chain
from operator import attrgetter
from typing import Any

import msgspec
import numpy as np
from numpy.lib.stride_tricks import as_strided

_FIELDS = 12
_QUOTE, _COLON, _LBRACKET, _RBRACKET, _BACKSLASH = 34, 58, 91, 93, 92
_HEX = np.zeros(256, dtype=bool)
_HEX[np.frombuffer(b"0123456789abcdef", dtype=np.uint8)] = True
_SPACE = np.zeros(256, dtype=bool)
_SPACE[[9, 10, 13, 32]] = True
_NIBBLE = np.full(256, 255, dtype=np.uint8)  # 255: not a lowercase hex digit
_NIBBLE[np.frombuffer(b"0123456789abcdef", dtype=np.uint8)] = np.arange(16, dtype=np.uint8)

# The keys with string values, told apart by (length, first letter) among the 12 field names.
TOKEN_FIELDS = ("token", "sample_token", "instance_token", "prev", "next")
_ATTRIBUTE = len(TOKEN_FIELDS) + 1
_KEY_CODE = np.zeros((17, 256), dtype=np.int8)  # 0: a numeric field, k + 1: TOKEN_FIELDS[k], _ATTRIBUTE
for _k, _name in enumerate((*TOKEN_FIELDS, "attribute_tokens")):
    _KEY_CODE[len(_name), ord(_name[0])] = _k + 1


def hex_keys(tokens: np.ndarray) -> np.ndarray:
    """'S32' lowercase-hex tokens -> (N, 2) uint64, one-to-one (numeric order = text order); b"" -> 0, 0."""
    digits = np.ascontiguousarray(tokens, dtype="S32").view(np.uint8).reshape(-1, 32)
    nib = _NIBBLE[digits]
    nib[digits == 0] = 0  # the padding of b""
    return _packed(nib)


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


@lru_cache(maxsize=None)
def _decoder() -> msgspec.json.Decoder:
    return msgspec.json.Decoder(list[_Ann])


def chunk_bounds(data: Any, chunks: int) -> list[int] | None:
    """Positions that cut the JSON array `data` into about `chunks` runs of whole records: the opening '[', the
    ',' between two records near each k/chunks of the text (outside any string), the closing ']'. None when the
    text is not a plain array or holds a backslash (then quote parity would not tell strings apart)."""
    a = np.frombuffer(data, dtype=np.uint8)
    head, tail = np.flatnonzero(~_SPACE[a[:64]]), np.flatnonzero(~_SPACE[a[-64:]])
    if not head.size or not tail.size:
        return None
    first, last = int(head[0]), int(a.size - min(a.size, 64) + tail[-1])
    if a[first] != _LBRACKET or a[last] != _RBRACKET or last <= first:
        return None
    if data.find(b"\\") >= 0:
        return None
    bounds, quotes, counted = [first], 0, 0
    for k in range(1, max(int(chunks), 1)):
        start = max(first + 1, int(len(data) * k / chunks), bounds[-1] + 1)
        for _ in range(64):
            pos = data.find(b"}", start)
            if pos < 0 or pos >= last:
                break
            j = pos + 1
            while data[j] in b" \t\r\n":
                j += 1
            if data[j] == ord(","):
                quotes += sum(int(np.count_nonzero(a[i:min(i + (1 << 24), pos)] == _QUOTE))
                              for i in range(counted, pos, 1 << 24))
                counted = pos
                if quotes % 2 == 0:  # outside strings
                    bounds.append(j)
                    break
            start = pos + 1
    return [*bounds, last]


def chunk(buf: Any, bounds: list[int], j: int) -> memoryview:
    """Records `bounds[j]`..`bounds[j + 1]` as a JSON array, patched in place: the ',' before them becomes '[',
    the one after ']'. `buf` must be writable (a private copy-on-write mapping or a bytearray); decode each chunk
    before patching the next one."""
    lo, hi = bounds[j], bounds[j + 1]
    buf[lo], buf[hi] = _LBRACKET, _RBRACKET
    return memoryview(buf)[lo:hi + 1]


RECORDS_PER_DECODE = 1024  # msgspec decodes this many records at a time: their Python objects (about 1 KB each)
# fit in the one empty arena CPython's allocator keeps, so no chunk maps fresh memory for them


def decode_part(buf: Any) -> dict[str, Any] | None:
    """Columns of the records of the JSON array `buf` (table order), or None when the fast path does not apply.

    `token` and `instance_token` as 'S32' arrays (the info files store them); the `hex_keys` of every token field
    as `<name>_key` and of the attribute as `attribute_key` (the joins sort and search numbers; computed here so
    that processes share the work), `has_prev` / `has_next` / `has_attribute`; `visibility` int16 codes into
    `visibility_vocab` (None -> ""); `translation`, `size` (N, 3), `rotation` (N, 4), the two point counts (N,)."""
    a = np.frombuffer(buf, dtype=np.uint8)
    if (a == _BACKSLASH).any():
        return None  # an escape: quotes alone no longer delimit the strings
    strings = _strings(a)
    if strings is None:
        return None
    n = strings.keys.size // _FIELDS  # every record has the 12 keys once (checked below)
    numbers = _numbers(a, strings, n)
    if numbers is None:
        return None
    values = _token_values(a, n, strings)
    if values is None:
        return None
    out: dict[str, Any] = {}
    for name, (keys, digits, has) in values.items():
        if has.all():
            out[f"{name}_key"] = keys
        else:
            out[f"{name}_key"] = np.zeros((n, 2), dtype=np.uint64)
            out[f"{name}_key"][has] = keys
        if name in ("token", "instance_token"):
            out[name] = digits.view("S32").reshape(n)
        elif name in ("prev", "next", "attribute"):
            out[f"has_{name}"] = has
    floats, counts, out["visibility"], out["visibility_vocab"] = numbers
    out["translation"], out["size"], out["rotation"] = floats[:, :3], floats[:, 3:6], floats[:, 6:]
    out["num_lidar_pts"], out["num_radar_pts"] = counts[:, 0], counts[:, 1]
    return out


class _Strings:
    """Where the strings of a text are (no backslash: quotes pair up) and which of them are keys."""

    def __init__(self, start: np.ndarray, end: np.ndarray, after: np.ndarray, keys: np.ndarray) -> None:
        self.start, self.end = start, end  # opening and closing quote of each string
        self.after = after  # the first non-space after each string: ':' for a key, else ',', ']' or '}'
        self.keys = keys  # string numbers of the keys, in text order


def _strings(a: np.ndarray) -> _Strings | None:
    q = np.flatnonzero(a == _QUOTE)
    start, end = q[0::2], q[1::2]
    if start.size != end.size:
        return None
    after = _skip_space(a, end + 1)
    keys = np.flatnonzero(a[after] == _COLON)
    if keys.size % _FIELDS:
        return None  # a repeated or missing key
    return _Strings(start, end, after, keys)


def _numbers(a: np.ndarray, strings: _Strings, n: int):
    """msgspec's decode of the `n` records under the strict schema, RECORDS_PER_DECODE at a time (each run cut at
    the ',' between two records: the one before the '{' that opens a record's first key): (N, 10) translation,
    size, rotation; (N, 2) point counts; visibility codes and vocabulary. None when anything is refused."""
    first, last = _text_ends(a)
    if n == 0 or first < 0 or a[first] != _LBRACKET or a[last] != _RBRACKET:
        return _empty_numbers(a, n)
    floats, counts = np.empty((n, 10)), np.empty((n, 2), dtype=np.int64)
    vis: list[str] = []
    lo, piece = first, bytearray(1 << 20)  # from the opening '['
    done, decoder = 0, _decoder()
    while done < n:
        upto = min(n, done + RECORDS_PER_DECODE)
        hi = last if upto == n else _before_record(a, strings, upto)  # the ']', or the ',' after record upto-1
        if hi is None:
            return None
        size = hi - lo + 1
        if size > len(piece):
            piece = bytearray(size)
        piece[:size] = a[lo:hi + 1].data
        piece[0], piece[size - 1] = _LBRACKET, _RBRACKET
        try:
            recs = decoder.decode(memoryview(piece)[:size])
        except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
            return None
        if len(recs) != upto - done:
            return None
        nested = chain.from_iterable(map(attrgetter("translation", "size", "rotation"), recs))
        floats[done:upto] = np.fromiter(chain.from_iterable(nested), dtype=np.float64,
                                        count=10 * len(recs)).reshape(-1, 10)
        counts[done:upto] = np.fromiter(chain.from_iterable(map(attrgetter("num_lidar_pts", "num_radar_pts"), recs)),
                                        dtype=np.int64, count=2 * len(recs)).reshape(-1, 2)
        vis.extend(v or "" for v in map(attrgetter("visibility_token"), recs))
        del recs
        done, lo = upto, hi
    vocab = list(dict.fromkeys(vis))
    index = {v: i for i, v in enumerate(vocab)}
    return floats, counts, np.fromiter(map(index.__getitem__, vis), dtype=np.int16, count=n), vocab


def _text_ends(a: np.ndarray) -> tuple[int, int]:
    """Positions of the first and the last character that is not JSON whitespace ((-1, -1): none)."""
    ends = []
    for view, flip in ((a, False), (a[::-1], True)):
        for width in (64, view.size):
            found = np.flatnonzero(~_SPACE[view[:width]])
            if found.size:
                ends.append(a.size - 1 - int(found[0]) if flip else int(found[0]))
                break
        else:
            return -1, -1
    return ends[0], ends[1]


def _empty_numbers(a: np.ndarray, n: int):
    """`_numbers` of a text that is no array of records: None, unless it is a valid empty array."""
    try:
        recs = _decoder().decode(a.data)
    except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
        return None
    if recs or n:
        return None
    return np.zeros((0, 10)), np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int16), []


def _before_record(a: np.ndarray, strings: _Strings, r: int) -> int | None:
    """Position of the ',' that precedes record `r` (whose first key is key 12 r), or None if the text there is
    not `, {"key"`."""
    p = int(strings.start[strings.keys[_FIELDS * r]]) - 1
    while p > 0 and _SPACE[a[p]]:
        p -= 1
    if a[p] != ord("{"):
        return None
    p -= 1
    while p > 0 and _SPACE[a[p]]:
        p -= 1
    return p if a[p] == ord(",") else None


def _skip_space(a: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """The first position >= each of `pos` that holds no JSON whitespace (the text ends with ']': no overrun)."""
    pos = pos.copy()
    todo = np.flatnonzero(_SPACE[a[pos]])
    while todo.size:
        pos[todo] += 1
        todo = todo[_SPACE[a[pos[todo]]]]
    return pos


def _token_values(a: np.ndarray, n: int, strings: _Strings) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
    """From the text `a` of `n` records that msgspec accepted (the 12 fields, each at least once): for each
    `TOKEN_FIELDS` name and "attribute", (the (K, 2) `hex_keys` and (K, 32) uint8 digits of the K records that have
    one, which records: (n,) bool); None unless every value is as the module docstring says."""
    if n == 0:
        return {name: (np.zeros((0, 2), np.uint64), np.zeros((0, 32), np.uint8), np.zeros(0, bool))
                for name in (*TOKEN_FIELDS, "attribute")}
    start, end, after, keys = strings.start, strings.end, strings.after, strings.keys
    if keys.size != _FIELDS * n:
        return None  # a repeated key (the 12 names are all there)
    code = _KEY_CODE.ravel()[np.minimum(end[keys] - start[keys] - 1, 16) * 256 + a[start[keys] + 1]]
    by_record = code.reshape(n, _FIELDS)
    if (by_record == by_record[0]).all():  # one key order in every record (as every writer has it): columns
        of_code = {c: keys.reshape(n, _FIELDS)[:, o] for o, c in enumerate(by_record[0].tolist())}
    else:
        of_code = {c: keys[code == c] for c in range(1, _ATTRIBUTE + 1)}
    window = as_strided(a, shape=(max(a.size - 32, 0), 32), strides=(1, 1))  # window[p] = a[p:p + 32]
    out: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for k, name in enumerate((*TOKEN_FIELDS, "attribute")):
        mine = of_code.get(k + 1)
        if mine is None or mine.size != n or mine[-1] + 1 >= start.size:
            return None
        value = _skip_space(a, after[mine] + 1)  # where the value begins
        if name == "attribute":  # '[' then ']' (none) or the one token's string
            if not (a[value] == _LBRACKET).all():
                return None
            value = _skip_space(a, value + 1)
            has = a[value] != _RBRACKET
            mine, value = mine[has], value[has]
        string = mine + 1  # the string after the key: its value, if the value is a string
        if not (start[string] == value).all():
            return None
        size = end[string] - value - 1
        if name != "attribute":
            has = size == 32
            if not (has | ((size == 0) & (name in ("prev", "next")))).all():
                return None
            value = value[has]
        elif not (size == 32).all() or not (a[_skip_space(a, end[string] + 1)] == _RBRACKET).all():
            return None  # not a token, or more than one attribute
        digits = window[value + 1]  # K, 32
        nib = _NIBBLE[digits]
        if not (nib < 16).all():
            return None
        out[name] = (_packed(nib), digits, has)
    return out


def _packed(nib: np.ndarray) -> np.ndarray:
    """(K, 32) nibbles -> the (K, 2) uint64 `hex_keys`."""
    packed = np.ascontiguousarray((nib[:, 0::2] << 4) | nib[:, 1::2])  # K, 16: the token's 16 bytes
    return packed.view(">u8").astype(np.uint64).reshape(-1, 2)

"""nuScenes tables read at the text level: a JSON array of flat records, its strings located with numpy.

Shared by the fast paths of `prepare-data` (`annotation_parse` for sample_annotation, `key_frames` for sample_data
and ego_pose). It applies to well-formed tables only: no backslash anywhere (then quotes alone delimit the
strings), every record the same `fields` once each. `TableText.scan` finds every string (its quotes), which strings
are keys (followed by ':') and, for the fields whose values are strings (`text_fields`), the key of each record;
`decode` lets msgspec check the records under a strict struct (string fields left as `msgspec.Raw`) a run of
RECORDS_PER_DECODE records at a time, handing each run to the caller for its numbers; `tokens` and `strings` read
the string values from the text (tokens of 32 lowercase hex digits become numeric keys, `hex_keys`). Anything
unusual returns None; the callers then take the general path, which names the problem.

`chunk_bounds` / `chunk` cut a large table into runs of whole records (processes share them; memory stays small).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, Callable

import msgspec
import numpy as np
from numpy.lib.stride_tricks import as_strided

QUOTE, COLON, LBRACKET, RBRACKET, LBRACE, COMMA, BACKSLASH = 34, 58, 91, 93, 123, 44, 92
SPACE = np.zeros(256, dtype=bool)
SPACE[[9, 10, 13, 32]] = True
NIBBLE = np.full(256, 255, dtype=np.uint8)  # 255: not a lowercase hex digit
NIBBLE[np.frombuffer(b"0123456789abcdef", dtype=np.uint8)] = np.arange(16, dtype=np.uint8)
RECORDS_PER_DECODE = 1024  # msgspec decodes this many records at a time: their Python objects (about 1 KB each)
# fit in the one empty arena CPython's allocator keeps, so no run maps fresh memory for them


def hex_keys(tokens: np.ndarray) -> np.ndarray:
    """'S32' lowercase-hex tokens -> (N, 2) uint64, one-to-one (numeric order = text order); b"" -> 0, 0."""
    digits = np.ascontiguousarray(tokens, dtype="S32").view(np.uint8).reshape(-1, 32)
    nib = NIBBLE[digits]
    nib[digits == 0] = 0  # the padding of b""
    return packed_keys(nib)


def packed_keys(nib: np.ndarray) -> np.ndarray:
    """(K, 32) nibbles -> the (K, 2) uint64 `hex_keys`."""
    packed = np.ascontiguousarray((nib[:, 0::2] << 4) | nib[:, 1::2])  # K, 16: the token's 16 bytes
    return packed.view(">u8").astype(np.uint64).reshape(-1, 2)


def skip_space(a: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """The first position >= each of `pos` that holds no JSON whitespace (the text ends with ']': no overrun)."""
    pos = pos.copy()
    todo = np.flatnonzero(SPACE[a[pos]])
    while todo.size:
        pos[todo] += 1
        todo = todo[SPACE[a[pos[todo]]]]
    return pos


def text_ends(a: np.ndarray) -> tuple[int, int]:
    """Positions of the first and the last character that is not JSON whitespace ((-1, -1): none)."""
    ends = []
    for view, flip in ((a, False), (a[::-1], True)):
        for width in (64, view.size):
            found = np.flatnonzero(~SPACE[view[:width]])
            if found.size:
                ends.append(a.size - 1 - int(found[0]) if flip else int(found[0]))
                break
        else:
            return -1, -1
    return ends[0], ends[1]


@lru_cache(maxsize=None)
def _key_codes(fields: tuple[str, ...], text_fields: tuple[str, ...]) -> np.ndarray:
    """(max length + 2, 256) int8: k + 1 for a key of the length and first letter of text_fields[k], else 0."""
    longest = max(map(len, fields))
    codes = np.zeros((longest + 2, 256), dtype=np.int8)
    for k, name in enumerate(text_fields):
        clash = [f for f in fields if f != name and (len(f), f[0]) == (len(name), name[0])]
        assert not clash, f"{name} and {clash} share length and first letter"  # a schema this module cannot read
        codes[len(name), ord(name[0])] = k + 1
    return codes


class TableText:
    """Where the strings of the text of `n` records are, and each text field's key string in every record."""

    def __init__(self, a: np.ndarray, start: np.ndarray, end: np.ndarray, after: np.ndarray, keys: np.ndarray,
                 n: int, key_of: dict[str, np.ndarray]) -> None:
        self.a = a  # the text, uint8
        self.start, self.end = start, end  # opening and closing quote of every string
        self.after = after  # the first non-space after each string: ':' for a key, else ',', ']' or '}'
        self.keys = keys  # string numbers of the keys, in text order
        self.n = n
        self.key_of = key_of  # text field -> (n,) string number of its key in each record

    @classmethod
    def scan(cls, buf: Any, fields: tuple[str, ...], text_fields: tuple[str, ...]) -> "TableText | None":
        """The strings of `buf`, whose records hold `fields` once each (the caller's `decode` checks that);
        `text_fields`: those with string values (their length and first letter tell them from every field)."""
        a = np.frombuffer(buf, dtype=np.uint8)
        if (a == BACKSLASH).any():
            return None  # an escape: quotes alone no longer delimit the strings
        q = np.flatnonzero(a == QUOTE)
        start, end = q[0::2], q[1::2]
        if start.size != end.size:
            return None
        after = skip_space(a, end + 1)
        keys = np.flatnonzero(a[after] == COLON)
        width = len(fields)
        if keys.size % width:
            return None  # a repeated or a missing key
        n = keys.size // width
        codes = _key_codes(tuple(fields), tuple(text_fields))
        length = np.minimum(end[keys] - start[keys] - 1, codes.shape[0] - 1)
        code = codes.ravel()[length * 256 + a[start[keys] + 1]]  # the first letter (or the closing quote of "")
        by_record = code.reshape(n, width)
        key_of: dict[str, np.ndarray] = {}
        if n and (by_record == by_record[0]).all():  # one key order in every record (as every writer has it)
            for o, c in enumerate(by_record[0].tolist()):
                if c:
                    key_of[text_fields[c - 1]] = keys.reshape(n, width)[:, o]
        else:
            for c, name in enumerate(text_fields, start=1):
                key_of[name] = keys[code == c]
        if any(key_of.get(name, keys[:0]).size != n for name in text_fields):
            return None
        return cls(a, start, end, after, keys, n, key_of)

    def value_start(self, field: str) -> np.ndarray:
        """(n,) position where each record's value of text field `field` begins."""
        return skip_space(self.a, self.after[self.key_of[field]] + 1)

    def strings(self, field: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(first character, length) of each record's value of `field`, None unless every value is a string."""
        key = self.key_of[field]
        if self.n and key[-1] + 1 >= self.start.size:
            return None
        value = self.value_start(field)
        if not (self.start[key + 1] == value).all():
            return None  # the value is not the string after the key
        return value + 1, self.end[key + 1] - value - 1

    def tokens(self, field: str, *, may_be_empty: bool = False,
               rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The `hex_keys` (K, 2) and the digits (K, 32) uint8 of the K records whose `field` is a token, and which
        records those are ((n,) bool); None unless every value is a token (or "", with `may_be_empty`). `rows`
        (an (n,) bool mask): only those records are read (the others need only hold a string); `has` is then theirs."""
        spans = self.strings(field)
        if spans is None:
            return None
        first, size = spans if rows is None else (spans[0][rows], spans[1][rows])
        has = size == 32
        if not (has | (size == 0)).all() or not (may_be_empty or has.all()):
            return None
        digits = self.window(32)[first[has]]  # K, 32
        nib = NIBBLE[digits]
        if not (nib < 16).all():
            return None
        return packed_keys(nib), digits, has

    def window(self, width: int) -> np.ndarray:
        """A view: window(w)[p] = the text's bytes p .. p + w - 1 (every p up to its length - w)."""
        return as_strided(self.a, shape=(max(self.a.size - width + 1, 0), width), strides=(1, 1))

    def decode(self, record: type, take: Callable[[list, slice], None]) -> bool:
        """msgspec decodes the records under `record` (a strict struct of `fields`) RECORDS_PER_DECODE at a time,
        each run cut at the ',' before the '{' that opens a record's first key; `take(records, rows)` gets each run
        and the rows it holds. False when anything is refused (the whole text is checked, both ends included)."""
        a, n = self.a, self.n
        first, last = text_ends(a)
        if first < 0 or a[first] != LBRACKET or a[last] != RBRACKET:
            return False
        decoder = _decoder(record)
        if n == 0:
            try:
                return decoder.decode(a[first:last + 1].data) == []
            except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
                return False
        width = self.keys.size // n
        piece = bytearray(1 << 20)
        done, lo = 0, first
        while done < n:
            upto = min(n, done + RECORDS_PER_DECODE)
            hi = last if upto == n else self._comma_before(width * upto)  # the ']', or the ',' after record upto-1
            if hi is None:
                return False
            size = hi - lo + 1
            if size > len(piece):
                piece = bytearray(size)
            piece[:size] = a[lo:hi + 1].data
            piece[0], piece[size - 1] = LBRACKET, RBRACKET
            try:
                recs = decoder.decode(memoryview(piece)[:size])
            except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
                return False
            if len(recs) != upto - done:
                return False
            take(recs, slice(done, upto))
            del recs
            done, lo = upto, hi
        return True

    def _comma_before(self, key: int) -> int | None:
        """Position of the ',' that precedes the record opened by key number `key`, or None if the text there is
        not `, {"key"`."""
        a = self.a
        p = int(self.start[self.keys[key]]) - 1
        while p > 0 and SPACE[a[p]]:
            p -= 1
        if a[p] != LBRACE:
            return None
        p -= 1
        while p > 0 and SPACE[a[p]]:
            p -= 1
        return p if a[p] == COMMA else None


@lru_cache(maxsize=None)
def _decoder(record: type) -> msgspec.json.Decoder:
    return msgspec.json.Decoder(list[record])


def chunk_bounds(data: Any, chunks: int) -> list[int] | None:
    """Positions that cut the JSON array `data` into about `chunks` runs of whole records: the opening '[', the
    ',' between two records near each k/chunks of the text (outside any string), the closing ']'. None when the
    text is not a plain array, or when a backslash stands where quote parity must tell strings apart.

    A raw newline is never inside a JSON string, so a cut is sought from the first newline after each k/chunks
    (the parity of the quotes counted from there); a text without newlines there takes the parity of the quotes
    counted from its start. A backslash elsewhere is left to each chunk's `TableText.scan`, which refuses it."""
    a = np.frombuffer(data, dtype=np.uint8)
    first, last = text_ends(a)
    if first < 0 or a[first] != LBRACKET or a[last] != RBRACKET or last <= first:
        return None
    bounds = [first]
    for k in range(1, max(int(chunks), 1)):
        start = max(first + 1, int(len(data) * k / chunks), bounds[-1] + 1)
        newline = data.find(b"\n", start, last)
        cut = _comma_after(data, a, newline, last) if newline >= 0 else None
        if cut is None:
            return _bounds_by_parity(data, a, chunks, first, last)
        if cut > bounds[-1]:
            bounds.append(cut)
    return [*bounds, last]


def _braces_before_commas(data: Any, start: int, last: int):
    """(position of '}', position of ',') of each '}' from `start` on that a ',' follows (whitespace between);
    at most 64 braces are looked at."""
    pos = start
    for _ in range(64):
        brace = data.find(b"}", pos, last)
        if brace < 0:
            return
        j = brace + 1
        while data[j] in b" \t\r\n":
            j += 1
        if data[j] == COMMA:
            yield brace, j
        pos = brace + 1


def _comma_after(data: Any, a: np.ndarray, outside: int, last: int) -> int | None:
    """The first ',' between two records after position `outside` (which is outside any string), or None."""
    for brace, comma in _braces_before_commas(data, outside, last):
        if data.find(b"\\", outside, brace) >= 0:
            return None  # an escape: quotes alone no longer tell strings apart
        if np.count_nonzero(a[outside:brace] == QUOTE) % 2 == 0:  # outside strings
            return comma
    return None


def _bounds_by_parity(data: Any, a: np.ndarray, chunks: int, first: int, last: int) -> list[int] | None:
    """`chunk_bounds` by the parity of all quotes before each cut (texts without newlines)."""
    if data.find(b"\\") >= 0:
        return None
    bounds, quotes, counted = [first], 0, 0
    for k in range(1, max(int(chunks), 1)):
        start = max(first + 1, int(len(data) * k / chunks), bounds[-1] + 1)
        for brace, comma in _braces_before_commas(data, start, last):
            quotes += sum(int(np.count_nonzero(a[i:min(i + (1 << 24), brace)] == QUOTE))
                          for i in range(counted, brace, 1 << 24))
            counted = brace
            if quotes % 2 == 0:  # outside strings
                bounds.append(comma)
                break
    return [*bounds, last]


def chunk(buf: Any, bounds: list[int], j: int) -> memoryview:
    """Records `bounds[j]`..`bounds[j + 1]` as a JSON array, patched in place: the ',' before them becomes '[',
    the one after ']'. `buf` must be writable (a private copy-on-write mapping or a bytearray); decode each chunk
    before patching the next one."""
    lo, hi = bounds[j], bounds[j + 1]
    buf[lo], buf[hi] = LBRACKET, RBRACKET
    return memoryview(buf)[lo:hi + 1]

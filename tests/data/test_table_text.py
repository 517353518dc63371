"""The text-level table reader (`table_text`) on a schema of its own: strings and keys located by quotes, token
values as keys, msgspec runs that see every record once, and refusals (None / False) for what it does not take."""

from __future__ import annotations

import json
import random

import msgspec
import numpy as np
import pytest

from polarbevdet.data.nuscenes.fast.table_text import RECORDS_PER_DECODE, TableText, hex_keys

FIELDS = ("token", "timestamp", "name", "rotation")
TEXT = ("token", "name")


class _Rec(msgspec.Struct, forbid_unknown_fields=True):
    token: msgspec.Raw
    timestamp: int
    name: msgspec.Raw
    rotation: tuple[float, float, float, float]


def _records(n: int, seed: int = 0) -> list[dict]:
    rnd = random.Random(seed)
    return [{"token": "%032x" % rnd.getrandbits(128), "timestamp": rnd.randrange(10**15),
             "name": rnd.choice(["", "a", "é/ü", "x" * 70, "{[,]}: \u00e9"]),
             "rotation": [rnd.uniform(-1, 1) for _ in range(4)]} for _ in range(n)]


def _scan(records: list[dict], **dumps) -> TableText | None:
    return TableText.scan(json.dumps(records, ensure_ascii=False, **dumps).encode(), FIELDS, TEXT)


@pytest.mark.parametrize("layout", ["compact", "indent", "shuffled keys"])
def test_values_and_every_record_once(layout):
    records = _records(2 * RECORDS_PER_DECODE + 17)
    if layout == "shuffled keys":
        rnd = random.Random(1)
        records = [dict(rnd.sample(list(r.items()), len(r))) for r in records]
    text = _scan(records, indent=1 if layout == "indent" else None)
    assert text is not None and text.n == len(records)
    runs, stamps = [], []

    def take(recs, rows):
        runs.append((rows.start, rows.stop))
        stamps.extend(r.timestamp for r in recs)

    assert text.decode(_Rec, take)
    assert runs[0][0] == 0 and runs[-1][1] == len(records) and all(a[1] == b[0] for a, b in zip(runs, runs[1:]))
    assert stamps == [r["timestamp"] for r in records]
    keys, digits, has = text.tokens("token")
    assert has.all() and digits.view("S32").reshape(-1).tolist() == [r["token"].encode() for r in records]
    np.testing.assert_array_equal(keys, hex_keys(np.array([r["token"].encode() for r in records], dtype="S32")))
    first, size = text.strings("name")
    got = [text.a[f:f + s].tobytes().decode() for f, s in zip(first.tolist(), size.tolist())]
    assert got == [r["name"] for r in records]


@pytest.mark.parametrize("damage", ["token not hex", "token too short", "token a number", "name a number",
                                    "unknown key of a text field's shape", "backslash", "key repeated",
                                    "unclosed array"])
def test_what_it_does_not_take_is_refused(damage):
    records = _records(RECORDS_PER_DECODE + 3)
    r = records[RECORDS_PER_DECODE]  # the first record of the second msgspec run
    text = json.dumps(records)
    if damage == "token not hex":
        r["token"] = "g" + r["token"][1:]
    elif damage == "token too short":
        r["token"] = r["token"][:31]
    elif damage == "token a number":
        r["token"] = 5
    elif damage == "name a number":
        r["name"] = 5
    elif damage == "unknown key of a text field's shape":  # (length, first letter) of "token": msgspec decides
        r["tokex"] = r.pop("token")
    elif damage == "backslash":
        r["name"] = "a\\b"
    if damage not in ("key repeated", "unclosed array"):
        text = json.dumps(records)
    elif damage == "key repeated":
        text = text.replace(f'"token": "{r["token"]}"', f'"token": "{r["token"]}", "token": "{r["token"]}"')
    else:
        text = text[:-1]
    scanned = TableText.scan(text.encode(), FIELDS, TEXT)
    if scanned is None:
        return
    ok = scanned.decode(_Rec, lambda recs, rows: None)
    assert not ok or scanned.tokens("token") is None or scanned.strings("name") is None


def test_empty_values_only_where_allowed_and_empty_tables():
    records = _records(5)
    records[2]["token"] = ""
    text = _scan(records)
    assert text.tokens("token") is None
    keys, digits, has = text.tokens("token", may_be_empty=True)
    assert has.tolist() == [True, True, False, True, True] and keys.shape == (4, 2)
    empty = TableText.scan(b" [ ] ", FIELDS, TEXT)
    assert empty is not None and empty.n == 0 and empty.decode(_Rec, lambda recs, rows: None)
    assert not TableText.scan(b"[{}]", FIELDS, TEXT).decode(_Rec, lambda recs, rows: None)


def test_a_schema_whose_text_fields_share_length_and_first_letter_is_a_programming_error():
    with pytest.raises(AssertionError):
        TableText.scan(b"[]", ("name", "nail"), ("name",))


@pytest.mark.parametrize("layout", ["indent", "compact", "braces in strings"])
def test_chunk_bounds_cut_between_whole_records(layout):
    """Cuts found from a newline (never inside a JSON string) or, without newlines, from the parity of all quotes
    before them: every chunk is a run of whole records, together all of them, in order; '}' and ',' inside strings
    do not make cuts."""
    from polarbevdet.data.nuscenes.fast.table_text import chunk, chunk_bounds

    records = _records(400, seed=3)
    if layout == "braces in strings":
        for r in records:
            r["name"] = "},\n{".replace("\n", " ") + r["name"] + "}, {"
    text = json.dumps(records, ensure_ascii=False, indent=None if layout == "compact" else 0)
    data = bytearray(text.encode())
    bounds = chunk_bounds(data, 9)
    assert bounds is not None and len(bounds) > 5 and bounds == sorted(set(bounds))
    stamps = []
    for j in range(len(bounds) - 1):
        part = TableText.scan(chunk(data, bounds, j), FIELDS, TEXT)
        assert part is not None and part.decode(_Rec, lambda recs, rows: stamps.extend(r.timestamp for r in recs))
    assert stamps == [r["timestamp"] for r in records]


def test_chunk_bounds_refuse_escapes_where_parity_decides():
    """An escaped quote breaks quote parity: without newlines the text is not cut at all; with them a cut whose
    quotes hold it is refused (None: the general path decides), else the chunk that holds the escape is refused by
    its scan and every other chunk reads whole."""
    from polarbevdet.data.nuscenes.fast.table_text import chunk, chunk_bounds

    records = _records(50)
    records[10]["name"] = 'a \\" b'  # an escaped quote: parity alone would be wrong
    assert chunk_bounds(bytearray(json.dumps(records, ensure_ascii=False).encode()), 4) is None
    cut = 0
    for chunks in range(2, 13):
        indented = bytearray(json.dumps(records, indent=0, ensure_ascii=False).encode())
        bounds = chunk_bounds(indented, chunks)
        if bounds is None:
            continue
        cut += 1
        stamps, refused = [], 0
        for j in range(len(bounds) - 1):
            piece = chunk(indented, bounds, j)
            scanned = TableText.scan(piece, FIELDS, TEXT)
            assert (scanned is None) == (b"\\" in bytes(piece))
            if scanned is None:
                refused += 1
            else:
                assert scanned.decode(_Rec, lambda recs, rows: stamps.extend(r.timestamp for r in recs))
        assert refused == 1 and set(stamps) < {r["timestamp"] for r in records}
    assert cut  # some cuts were made beside the escape

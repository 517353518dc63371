"""The text-level decoder of `sample_annotation.json` (`annotation_parse.decode_part`) on the real mini_val table:
every layout a JSON writer may produce gives the reference columns (json.loads), and every malformed variant
gives None (the general path then names the problem), never wrong columns."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest

from polarbevdet.data.nuscenes.fast.annotation_parse import decode_part
from polarbevdet.data.nuscenes.fast.table_text import RECORDS_PER_DECODE, chunk, chunk_bounds, hex_keys

pytest.importorskip("msgspec")


@pytest.fixture(scope="module")
def records(realgt_minival) -> list[dict]:
    return json.loads((realgt_minival / "v1.0-mini" / "sample_annotation.json").read_text())


def _reference(records: list[dict]) -> dict[str, np.ndarray]:
    """The columns `decode_part` must give, straight from the parsed records."""
    def keys(tokens):
        return hex_keys(np.array([t.encode() for t in tokens], dtype="S32"))

    attr = [r["attribute_tokens"][0] if r["attribute_tokens"] else "" for r in records]
    vis = [r["visibility_token"] or "" for r in records]
    vocab = list(dict.fromkeys(vis))
    return {
        "token": np.array([r["token"].encode() for r in records], dtype="S32"),
        "instance_token": np.array([r["instance_token"].encode() for r in records], dtype="S32"),
        **{f"{f}_key": keys([r[f] for r in records]) for f in ("token", "sample_token", "instance_token", "prev", "next")},
        "attribute_key": keys(attr), "has_attribute": np.array([a != "" for a in attr]),
        "has_prev": np.array([r["prev"] != "" for r in records]), "has_next": np.array([r["next"] != "" for r in records]),
        "visibility": np.array([vocab.index(v) for v in vis], dtype=np.int16),
        "translation": np.array([r["translation"] for r in records]), "size": np.array([r["size"] for r in records]),
        "rotation": np.array([r["rotation"] for r in records]),
        "num_lidar_pts": np.array([r["num_lidar_pts"] for r in records]),
        "num_radar_pts": np.array([r["num_radar_pts"] for r in records]),
    }, vocab


def _assert_columns(got, records):
    assert got is not None, "the fast path refused a well-formed table"
    ref, vocab = _reference(records)
    assert got["visibility_vocab"] == vocab
    assert set(got) == set(ref) | {"visibility_vocab"}
    for name, want in ref.items():
        np.testing.assert_array_equal(got[name], want, err_msg=name)
        assert got[name].shape == want.shape, name


def _decode(text: str):
    return decode_part(bytearray(text.encode()))


@pytest.mark.parametrize("layout", ["indent0", "compact", "indent2", "sorted_keys", "shuffled_keys", "spaces"])
def test_every_layout_gives_the_reference_columns(records, layout):
    rng = random.Random(7)
    recs = records
    if layout == "indent0":
        text = json.dumps(recs, indent=0)  # the nuScenes layout
    elif layout == "compact":
        text = json.dumps(recs, separators=(",", ":"))
    elif layout == "indent2":
        text = json.dumps(recs, indent=2)
    elif layout == "sorted_keys":
        text = json.dumps(recs, sort_keys=True)  # one key order, another than the devkit's
    elif layout == "shuffled_keys":  # a key order per record
        recs2 = []
        for r in recs:
            items = list(r.items())
            rng.shuffle(items)
            recs2.append(dict(items))
        text = json.dumps(recs2)
    else:  # blanks everywhere JSON allows them
        text = json.dumps(recs, separators=(" ,\n\t", " \r\n: ")).replace("[", "[ \n").replace("]", "\t ]")
    _assert_columns(_decode(text), records)


def test_chunks_give_the_columns_of_the_whole(records):
    data = bytearray(json.dumps(records, indent=0).encode())
    bounds = chunk_bounds(data, 7)
    assert bounds is not None and len(bounds) == 8
    parts = [decode_part(chunk(data, bounds, j)) for j in range(len(bounds) - 1)]
    assert sum(len(p["token"]) for p in parts) == len(records)
    whole = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k not in ("visibility", "visibility_vocab")}
    ref, _ = _reference(records)
    for name, arr in whole.items():
        np.testing.assert_array_equal(arr, ref[name], err_msg=name)


def test_strings_with_json_punctuation_are_still_values(records):
    """':' ',' '{' '[' inside a string do not make keys or records (only quotes delimit strings)."""
    recs = [dict(r) for r in records[:50]]
    recs[3]["visibility_token"] = 'a: "b'.replace('"', "")  # a colon inside a value
    recs[4]["visibility_token"] = "{[,]}: x"
    recs[5]["visibility_token"] = None
    _assert_columns(_decode(json.dumps(recs)), recs)


MUTATIONS = {
    "uppercase token": lambda r: r.update(token=r["token"].upper()),
    "short token": lambda r: r.update(token=r["token"][:31]),
    "token with a non-hex digit": lambda r: r.update(instance_token="g" + r["instance_token"][1:]),
    "token as a number": lambda r: r.update(sample_token=12),
    "token as a list": lambda r: r.update(token=[r["token"]]),
    "prev as null": lambda r: r.update(prev=None),
    "prev of 2 bytes": lambda r: r.update(prev="ab"),
    "next as an object": lambda r: r.update(next={"t": r["next"]}),
    "two attributes": lambda r: r.update(attribute_tokens=["ab83627ff28b465b85c427162dec722f"] * 2),
    "attribute as a string": lambda r: r.update(attribute_tokens="ab83627ff28b465b85c427162dec722f"),
    "attribute as a number in a list": lambda r: r.update(attribute_tokens=[5]),
    "attribute not hex": lambda r: r.update(attribute_tokens=["x" * 32]),
    "missing field": lambda r: r.pop("next"),
    "extra field": lambda r: r.update(extra="0" * 32),
    "escape in a string": lambda r: r.update(visibility_token="\\u0034"),
    "quote in a string": lambda r: r.update(visibility_token='4"'),
    "translation of 2": lambda r: r.update(translation=[1.0, 2.0]),
    "count as a float": lambda r: r.update(num_lidar_pts=1.5),
}


@pytest.mark.parametrize("mutation", sorted(MUTATIONS))
def test_malformed_records_are_refused(records, mutation):
    assert len(records) > RECORDS_PER_DECODE + 1  # msgspec decodes several runs of records
    # first, middle, last record; the last of the first run msgspec decodes, the first of the second
    for at in (0, 17, len(records) - 1, RECORDS_PER_DECODE - 1, RECORDS_PER_DECODE):
        recs = [dict(r) for r in records]
        MUTATIONS[mutation](recs[at])
        assert _decode(json.dumps(recs, indent=0)) is None, (mutation, at)


def test_repeated_key_is_refused(records):
    text = json.dumps(records[:20], indent=0)
    first = records[0]["token"]
    text = text.replace(f'"token": "{first}"', f'"token": "{first}",\n"token": "{first}"', 1)
    assert _decode(text) is None


def test_empty_table_gives_empty_columns():
    got = _decode("[]")
    assert got is not None and len(got["token"]) == 0 and got["translation"].shape == (0, 3)


@pytest.mark.parametrize("damage", ["no comma", "comma doubled", "brace dropped", "record split", "no closing bracket",
                                    "bracket twice", "trailing garbage"])
def test_damaged_text_where_the_runs_are_cut_is_refused(records, damage):
    """msgspec decodes the records RECORDS_PER_DECODE at a time, each run cut at the ',' between two records: JSON
    that is broken there, or at either end of the array, is refused (never patched into a valid array)."""
    recs = records[:RECORDS_PER_DECODE + 5]
    text = json.dumps(recs, indent=0)
    assert _decode(text + "\n  ") is not None  # trailing whitespace is JSON
    cut = text.index('{\n"token": "' + recs[RECORDS_PER_DECODE]["token"])
    comma = text.rindex(",", 0, cut)
    damaged = {
        "no comma": text[:comma] + " " + text[comma + 1:],
        "comma doubled": text[:comma] + ",," + text[comma + 1:],
        "brace dropped": text[:comma - 1] + " " + text[comma:],  # the '}' of the record before the cut
        "record split": text[:comma] + "}, {" + text[comma + 1:],
        "no closing bracket": text.rstrip()[:-1] + "}",
        "bracket twice": text + "]",
        "trailing garbage": text + " x",
    }[damage]
    assert _decode(damaged) is None

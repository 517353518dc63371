"""Token keys and their index (the joins of the prepare-data fast path)."""

from __future__ import annotations

import numpy as np

from polarbevdet.data.nuscenes.fast.annotation_join import KeyIndex, hex_tokens
from polarbevdet.data.nuscenes.fast.table_text import hex_keys


def test_hex_keys_are_one_to_one_and_ordered():
    rng = np.random.default_rng(0)
    tokens = np.array(["%032x" % int(x) for x in rng.integers(0, 2**62, 2000)] + ["0" * 32, "f" * 32], dtype="S32")
    keys = hex_keys(tokens)
    back = np.array(["%016x%016x" % (int(h), int(lo)) for h, lo in keys], dtype="S32")
    np.testing.assert_array_equal(back, tokens)
    order = np.lexsort((keys[:, 1], keys[:, 0]))
    np.testing.assert_array_equal(tokens[order], np.sort(tokens))  # numeric order = text order
    np.testing.assert_array_equal(hex_keys(np.array([b""], dtype="S32")), [[0, 0]])


def test_key_index_finds_every_key_and_nothing_else():
    rng = np.random.default_rng(1)
    keys = rng.integers(0, 2**64, size=(5000, 2), dtype=np.uint64)
    index = KeyIndex(keys)
    assert index.unique
    perm = rng.permutation(len(keys))
    np.testing.assert_array_equal(index.find(keys[perm]), perm)
    absent = keys[:50].copy()
    absent[:, 1] ^= np.uint64(1)  # same upper half, other lower half
    assert (index.find(absent) == -1).all()
    assert (index.find(rng.integers(0, 2**64, size=(50, 2), dtype=np.uint64)) == -1).all()
    runs = np.repeat(keys[:10], 3, axis=0)
    np.testing.assert_array_equal(index.find_runs(runs), np.repeat(np.arange(10), 3))
    assert (KeyIndex(np.zeros((0, 2), np.uint64)).find(keys[:3]) == -1).all()


def test_key_index_refuses_repeats():
    keys = np.random.default_rng(2).integers(0, 2**64, size=(100, 2), dtype=np.uint64)
    keys[70] = keys[3]
    assert not KeyIndex(keys).unique


def test_hex_tokens_refuse_what_is_not_lowercase_hex():
    good = ["%032x" % i for i in range(5)]
    assert hex_tokens(good) is not None
    for bad in (good + ["A" * 32], good + ["0" * 31], good + [5], good + ["g" * 32], good + ["0" * 33]):
        assert hex_tokens(bad) is None, bad[-1]

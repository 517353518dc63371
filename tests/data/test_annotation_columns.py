"""The columnar fast path of the GT annotations equals the general (reference) path, in-process and forked."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import DATA_SAMPLES, REPO
from polarbevdet.data.nuscenes.fast.annotation_columns import annotation_columns
from polarbevdet.data.nuscenes.annotations import load_annotations_flat
from polarbevdet.data.nuscenes.tables import NuScenesTables

pytest.importorskip("msgspec")


def _roots(realgt_minival: Path, real_a: Path) -> list[tuple[Path, str]]:
    return [(realgt_minival, "v1.0-mini"), (real_a, "v1.0-mini"), (DATA_SAMPLES, "v1.0-synth")]


def test_fast_columns_equal_the_general_path(realgt_minival, real_a):
    for root, version in _roots(realgt_minival, real_a):
        tables = NuScenesTables(root, version)
        tokens = [s["token"] for s in tables.table("sample")]
        columns = annotation_columns(root, version)
        assert columns is not None, f"fast path refused the well-formed tables of {root}"
        fast = load_annotations_flat(tables, tokens, columns=columns)
        ref = load_annotations_flat(NuScenesTables(root, version), tokens)
        for name in ref.__dataclass_fields__:
            a, b = getattr(fast, name), getattr(ref, name)
            if isinstance(b, np.ndarray):
                assert a.dtype == b.dtype and a.shape == b.shape, (root, name)
                np.testing.assert_array_equal(a, b, err_msg=f"{root}: {name}")  # NaN == NaN here
            else:
                assert a == b, (root, name)


def test_fast_path_refuses_malformed_tables(tmp_path, realgt_minival):
    import shutil

    root = tmp_path / "bad"
    shutil.copytree(realgt_minival, root)
    path = root / "v1.0-mini" / "sample_annotation.json"
    records = json.loads(path.read_text())
    records[3]["next"] = "0" * 32  # dangling: the general path must produce the one-line error
    path.write_text(json.dumps(records))
    assert annotation_columns(root, "v1.0-mini") is None


def test_forked_prepare_writes_the_same_files(tmp_path, realgt_minival):
    """prepare-data forks a child for sample_annotation when torch is not imported (as in the CLI); with small
    chunks both processes decode some of them. The general path (no fast path at all) writes the same files."""
    code = ("import sys; import polarbevdet.data.nuscenes.fast.annotation_columns as ac; ac.CHUNK_BYTES = 200_000; "
            "from polarbevdet.data.infofiles.prepare import prepare_data; "
            "general = sys.argv[3] == 'general'; ac.decode_part = (lambda *a, **k: None) if general else ac.decode_part; "
            "prepare_data(sys.argv[1], 'v1.0-mini', sys.argv[2], splits='mini_val', tables_only=True); "
            "assert 'torch' not in sys.modules")
    outs = {}
    for fork in ("1", "0", "general"):
        out = tmp_path / f"out{fork}"
        env = {**os.environ, "POLARBEV_PREPARE_FORK": "0" if fork == "0" else "1", "POLARBEV_PROGRESS": "0"}
        subprocess.run([sys.executable, "-c", code, str(realgt_minival), str(out), fork], check=True, env=env, cwd=REPO)
        # the output-folder marker records the time of the run; the outputs themselves must be identical
        outs[fork] = {p.name: p.read_bytes() for p in out.iterdir() if p.name != ".polarbev-output.json"}
    assert outs["1"].keys() == outs["0"].keys() == {"infos_mini_val.npz", "summary.json"}
    assert outs["1"] == outs["0"] == outs["general"]


def _relinked(tmp_path: Path, realgt_minival: Path, edit) -> tuple:
    """The real table with `edit(records, by_token, chains)` applied (chains: annotations that start a chain of at
    least three), read by the fast path and by the general path: (fast, reference) `FlatAnnotations`."""
    import shutil

    root = tmp_path / "relinked"
    shutil.copytree(realgt_minival, root)
    path = root / "v1.0-mini" / "sample_annotation.json"
    records = json.loads(path.read_text())
    by_token = {r["token"]: r for r in records}
    chains = [r for r in records if r["prev"] == "" and r["next"] and by_token[r["next"]]["next"]]
    edit(records, by_token, chains)
    path.write_text(json.dumps(records, indent=0))
    tables = NuScenesTables(root, "v1.0-mini")
    tokens = [s["token"] for s in tables.table("sample")]
    columns = annotation_columns(root, "v1.0-mini")
    assert columns is not None
    return (load_annotations_flat(tables, tokens, columns=columns),
            load_annotations_flat(NuScenesTables(root, "v1.0-mini"), tokens))


def test_inconsistent_links_give_the_general_path_velocities(tmp_path, realgt_minival):
    """`next` is found through the annotation whose `prev` we are only where the table says so: a chain with a
    skipped link (a.next = c while b.prev = a) and a one-sided link (b.prev = "" while a.next = b) give the
    general path's velocities."""
    changed = []

    def edit(records, by_token, chains):
        a, a2 = chains[0], chains[1]
        a["next"] = by_token[a["next"]]["next"]  # skips b; b.prev still names a
        b2 = by_token[a2["next"]]
        b2["prev"] = ""  # a2.next still names b2
        changed.extend([a["token"], b2["token"]])

    fast, ref = _relinked(tmp_path, realgt_minival, edit)
    np.testing.assert_array_equal(fast.velocity, ref.velocity)
    assert np.isfinite(ref.velocity[[ref.tokens.index(t) for t in changed]]).all()


def test_links_outside_the_time_order_of_an_instance_are_found_by_token(tmp_path, realgt_minival):
    """prev / next come from one sort of each instance's annotations in time, checked token by token: links that
    do not follow that order (a chain relinked backwards, a link to another instance, a link to the annotation two
    samples on, a table in shuffled order) are searched for and give the general path's velocities."""
    import random

    changed = []

    def edit(records, by_token, chains):
        a, b = chains[0], by_token[chains[0]["next"]]
        c = by_token[b["next"]]
        a["next"], b["prev"] = "", ""  # backwards: c -> b -> a in the links, a, b, c in time
        c["prev"], c["next"], b["next"] = "", b["token"], a["token"]
        b["prev"], a["prev"] = c["token"], b["token"]
        d, e = chains[1], chains[2]  # d.next names e's successor (another instance)
        d["next"] = e["next"]
        f = chains[3]  # f.next skips one
        f["next"] = by_token[f["next"]]["next"]
        random.Random(0).shuffle(records)
        changed.extend([a["token"], c["token"], d["token"], f["token"]])

    fast, ref = _relinked(tmp_path, realgt_minival, edit)
    assert fast.tokens == ref.tokens
    np.testing.assert_array_equal(fast.velocity, ref.velocity)
    assert np.isfinite(ref.velocity[[ref.tokens.index(t) for t in changed]]).all()


@pytest.mark.parametrize("mode", ["columns", "none", "not asked", "cancel"])
def test_the_childs_first_task(realgt_minival, mode):
    """The forked child runs the caller's first task (prepare-data: table ego_pose) before its chunks: `first()`
    gives its columns (or None), the annotation columns still equal the in-process ones whether or not it was
    asked for, and cancelling after it closes the pipe once (in a subprocess: fork is off once torch is in)."""
    code = f"""
import sys
import numpy as np
import polarbevdet.data.nuscenes.fast.annotation_columns as ac
from polarbevdet.data.nuscenes.fast.key_frames import ego_pose_columns
ac.CHUNK_BYTES = 200_000
root, mode = sys.argv[1], {mode!r}
table_dir = root + "/v1.0-mini"
want, ref = ego_pose_columns(table_dir), ac.annotation_columns(root, "v1.0-mini")
loader = ac.AnnotationColumnsLoader(root, "v1.0-mini",
                                    first=lambda: None if mode == "none" else ego_pose_columns(table_dir))
assert loader._pid is not None, "not forked"
if mode != "not asked":
    got = loader.first()
    if mode == "none":
        assert got is None
    else:
        assert got.keys() == want.keys() and all(np.array_equal(got[k], want[k]) for k in want)
        assert loader.first() is got  # computed once
if mode == "cancel":
    loader.cancel()
else:
    cols = loader.result()
    np.testing.assert_array_equal(cols.velocity, ref.velocity)
    np.testing.assert_array_equal(cols.sample_row, ref.sample_row)
assert "torch" not in sys.modules
"""
    env = {**os.environ, "POLARBEV_PREPARE_FORK": "1"}
    subprocess.run([sys.executable, "-c", code, str(realgt_minival)], check=True, env=env, cwd=REPO)

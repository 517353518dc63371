"""The typed-record fast path of the key frames (`key_frames.KeyFrameTables`) gives the per-sample columns of the
dict-table reference (`samples.sample_arrays` without `fast`), or refuses (None) so that the reference decides."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import DATA_SAMPLES
from polarbevdet.data.nuscenes.fast.key_frames import KeyFrameTables
from polarbevdet.data.nuscenes.samples import sample_arrays
from polarbevdet.data.nuscenes.selection import select_samples
from polarbevdet.data.nuscenes.tables import NuScenesTables

pytest.importorskip("msgspec")


def _both(root: Path, version: str, check_files: bool):
    fast = KeyFrameTables.read(root / version)
    assert fast is not None, f"fast path refused the tables of {root}"
    tables = NuScenesTables(root, version)
    got = sample_arrays(tables, None, check_files=check_files, fast=fast.key_frames)
    ref = sample_arrays(NuScenesTables(root, version), None, check_files=check_files)
    return fast, tables, got, ref


def _assert_same(got, ref):
    assert got.tokens == ref.tokens and got.scene_names == ref.scene_names
    np.testing.assert_array_equal(got.key_pose, ref.key_pose)
    assert got.arrays.keys() == ref.arrays.keys()
    for name in ref.arrays:
        assert got.arrays[name].dtype == ref.arrays[name].dtype, name
        np.testing.assert_array_equal(got.arrays[name], ref.arrays[name], err_msg=name)


@pytest.mark.parametrize("which", ["realgt", "real_a", "data_samples"])
def test_fast_key_frames_equal_the_reference(which, realgt_minival, real_a):
    root, version, check = {"realgt": (realgt_minival, "v1.0-mini", False), "real_a": (real_a, "v1.0-mini", True),
                            "data_samples": (DATA_SAMPLES, "v1.0-synth", True)}[which]
    fast, tables, got, ref = _both(root, version, check)
    assert fast.key_frames(tables, select_samples(tables, None), check) is not None  # it was the fast path
    _assert_same(got, ref)


def _edited(tmp_path: Path, realgt_minival: Path, edit) -> Path:
    root = tmp_path / "edited"
    shutil.copytree(realgt_minival, root)
    path = root / "v1.0-mini" / "sample_data.json"
    records = json.loads(path.read_text())
    edit(records)
    path.write_text(json.dumps(records, indent=0))
    return root


def test_the_last_key_frame_of_a_channel_wins(tmp_path, realgt_minival):
    def duplicate(records):
        key = next(r for r in records if r["is_key_frame"] and "CAM_FRONT/" in r["filename"])
        twin = dict(key, token="f" * 32, filename=key["filename"].replace(".jpg", "_twin.jpg"))
        records.append(twin)  # the same sample and camera again, later in the table

    root = _edited(tmp_path, realgt_minival, duplicate)
    *_, got, ref = _both(root, "v1.0-mini", False)
    _assert_same(got, ref)
    assert any(b"_twin" in p for p in got.arrays["cam_path"].reshape(-1).tolist())


@pytest.mark.parametrize("edit", ["extra field", "dangling ego pose", "dangling sample", "no lidar", "negative width"])
def test_unusual_tables_are_refused(tmp_path, realgt_minival, edit):
    def change(records):
        key = next(r for r in records if r["is_key_frame"] and "LIDAR_TOP" in r["filename"])
        if edit == "extra field":
            key["extra"] = 1
        elif edit == "dangling ego pose":
            key["ego_pose_token"] = "0" * 32
        elif edit == "dangling sample":
            key["sample_token"] = "0" * 32
        elif edit == "no lidar":
            key["is_key_frame"] = False
        else:
            key["width"] = -1

    root = _edited(tmp_path, realgt_minival, change)
    fast = KeyFrameTables.read(root / "v1.0-mini")
    if fast is not None:
        tables = NuScenesTables(root, "v1.0-mini")
        assert fast.key_frames(tables, select_samples(tables, None), False) is None


@pytest.mark.parametrize("edit", ["repeated token", "token not hex", "filename not plain", "filename a number",
                                  "fileformat a number", "ego pose token not hex"])
def test_more_unusual_tables_are_refused_and_the_reference_decides(tmp_path, realgt_minival, edit):
    """What the text-level reader does not take (or must leave to the reference's rules) gives None; the reference
    then gives the result (or names the problem)."""
    def change(records):
        key = next(r for r in records if r["is_key_frame"] and "CAM_FRONT/" in r["filename"])
        if edit == "repeated token":
            records.append(dict(key, is_key_frame=False))
        elif edit == "token not hex":
            key["token"] = "Z" * 32
        elif edit == "filename not plain":
            key["filename"] = "samples/./" + key["filename"][len("samples/"):]
        elif edit == "filename a number":
            key["filename"] = 7
        elif edit == "fileformat a number":
            key["fileformat"] = 1

    root = _edited(tmp_path, realgt_minival, change)
    if edit == "ego pose token not hex":
        path = root / "v1.0-mini" / "ego_pose.json"
        poses = json.loads(path.read_text())
        poses[0]["token"] = "not a hex token"
        path.write_text(json.dumps(poses))
    fast = KeyFrameTables.read(root / "v1.0-mini")
    if fast is not None:
        tables = NuScenesTables(root, "v1.0-mini")
        assert fast.key_frames(tables, select_samples(tables, None), False) is None
    if edit == "filename not plain":  # the reference normalises it
        ref = sample_arrays(NuScenesTables(root, "v1.0-mini"), None, check_files=False)
        assert b"samples/./" not in b"".join(ref.arrays["cam_path"].reshape(-1).tolist())


def test_many_chunks_and_long_names_give_the_reference(tmp_path, realgt_minival, monkeypatch):
    """Read in many chunks of whole records (each a separate text scan), with one key frame's file name much
    longer than the others and a non-key record naming no known sample or sensor (ignored by both paths): the
    per-sample columns equal the reference's."""
    import polarbevdet.data.nuscenes.fast.key_frames as K

    def change(records):
        keys = [r for r in records if r["is_key_frame"] and "CAM_BACK/" in r["filename"]]
        keys[3]["filename"] = "samples/CAM_BACK/" + "long_" * 60 + keys[3]["filename"].rsplit("/", 1)[1]
        sweep = next(r for r in records if not r["is_key_frame"])
        sweep["sample_token"], sweep["calibrated_sensor_token"] = "0" * 32, "1" * 32

    root = _edited(tmp_path, realgt_minival, change)
    monkeypatch.setattr(K, "CHUNK_BYTES", 20_000)
    fast, tables, got, ref = _both(root, "v1.0-mini", False)
    assert fast.key_frames(tables, select_samples(tables, None), False) is not None
    _assert_same(got, ref)
    assert any(b"long_long_" in p for p in got.arrays["cam_path"].reshape(-1).tolist())


def test_names_are_gathered_whole_up_to_the_end_of_the_text():
    """The file names of a chunk are gathered at the width of the longest; one that ends closer to the end of the
    text than that width (the last record's) is copied on its own, whole; UTF-8 bytes are kept as they are."""
    from polarbevdet.data.nuscenes.fast.key_frames import _string_array
    from polarbevdet.data.nuscenes.fast.table_text import TableText

    # the last: its window ends exactly at the end of the text ('ab"}]' is 5 bytes, the width of "abcde")
    for names in (["samples/" + "x" * 90 + ".jpg", "é/ü.jpg", "a", "b/c.pcd.bin"], ["abcde", "ab"]):
        text = TableText.scan(json.dumps([{"f": n} for n in names], ensure_ascii=False).encode(), ("f",), ("f",))
        first, size = text.strings("f")
        got = _string_array(text, first, size)
        assert got.tolist() == [n.encode() for n in names]
        assert got.dtype == np.dtype(f"S{max(len(n.encode()) for n in names)}")


def test_a_zero_ego_rotation_is_named_alike_by_both_paths(tmp_path, realgt_minival):
    """The fast path keeps only the numeric keys of the ego poses; the message still names the pose's token."""
    from polarbevdet.errors import UserError

    root = _edited(tmp_path, realgt_minival, lambda records: None)
    path = root / "v1.0-mini" / "ego_pose.json"
    poses = json.loads(path.read_text())
    sd = json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
    used = next(r["ego_pose_token"] for r in sd if r["is_key_frame"])
    bad = next(p for p in poses if p["token"] == used)
    bad["rotation"] = [0.0, 0.0, 0.0, 0.0]
    path.write_text(json.dumps(poses))
    fast = KeyFrameTables.read(root / "v1.0-mini")
    messages = []
    for key_frames in (fast.key_frames, None):
        with pytest.raises(UserError) as err:
            sample_arrays(NuScenesTables(root, "v1.0-mini"), None, check_files=False, fast=key_frames)
        messages.append(str(err.value))
    assert messages[0] == messages[1] and used in messages[0]


def test_references_of_non_key_records_need_only_be_strings(tmp_path, realgt_minival):
    """The reference reads a sweep's sample / sensor / ego pose tokens not at all: any string there keeps the fast
    path, with the reference's result."""
    def change(records):
        for sweep in [r for r in records if not r["is_key_frame"]][:3]:
            sweep["sample_token"], sweep["ego_pose_token"], sweep["calibrated_sensor_token"] = "x", "", "not hex"

    root = _edited(tmp_path, realgt_minival, change)
    fast, tables, got, ref = _both(root, "v1.0-mini", False)
    assert fast.key_frames(tables, select_samples(tables, None), False) is not None
    _assert_same(got, ref)

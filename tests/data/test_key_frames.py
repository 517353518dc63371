"""The typed-record fast path of the key frames (`key_frames.KeyFrameTables`) gives the per-sample columns of the
dict-table reference (`samples.sample_arrays` without `fast`), or refuses (None) so that the reference decides."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import DATA_SAMPLES
from polarbevdet.data.key_frames import KeyFrameTables
from polarbevdet.data.samples import _select, sample_arrays
from polarbevdet.data.tables import NuScenesTables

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
    assert fast.key_frames(tables, _select(tables, None), check) is not None  # it was the fast path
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
        assert fast.key_frames(tables, _select(tables, None), False) is None

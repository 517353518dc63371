"""`NuScenesTables`: parsing, token index, reference checks and the file-name rule, on the real fixtures."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from polarbevdet.data.classes import TABLE_NAMES
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.data.nuscenes.tables import NuScenesTables, check_relative_name, read_json_file, safe_data_path
from polarbevdet.errors import UserError


def copy_tables(src: Path, version: str, dst: Path) -> Path:
    """A writable copy of a fixture's version folder (sensor files are not copied)."""
    shutil.copytree(src / version, dst / version)
    shutil.copytree(src / "maps", dst / "maps")
    return dst


def one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg and msg
    return msg


def test_real_a_table_sizes(real_a):
    t = NuScenesTables(real_a, "v1.0-mini")
    assert t._tables == {}  # parsed lazily
    sizes = {n: len(t.table(n)) for n in TABLE_NAMES}
    assert sizes == {"category": 23, "attribute": 8, "visibility": 4, "instance": 69, "sensor": 12,
                     "calibrated_sensor": 7, "ego_pose": 7, "log": 1, "scene": 1, "sample": 1, "sample_data": 7,
                     "sample_annotation": 69, "map": 1}
    sample = t.get("sample", "ca9a282c9e77460f8360f564131a8af5")
    scene = t.follow("sample", sample, "scene_token", "scene")
    assert scene["name"] == "scene-0061"


def test_dangling_reference_names_table_token_field(real_a):
    t = NuScenesTables(real_a, "v1.0-mini")
    sample = dict(t.get("sample", "ca9a282c9e77460f8360f564131a8af5"), scene_token="deadbeef")
    with pytest.raises(UserError) as e:
        t.follow("sample", sample, "scene_token", "scene")
    msg = one_line(e)
    assert "table sample" in msg and "ca9a282c9e77460f8360f564131a8af5" in msg and "'scene_token'" in msg
    assert "'deadbeef'" in msg and "table scene" in msg
    with pytest.raises(UserError, match="has no field 'nope'"):
        t.field("sample", sample, "nope")
    with pytest.raises(UserError, match="no record with token"):
        t.get("ego_pose", "missing")


def test_duplicate_and_tokenless_records(real_a, tmp_path):
    root = copy_tables(real_a, "v1.0-mini", tmp_path)
    f = root / "v1.0-mini" / "visibility.json"
    recs = json.loads(f.read_text())
    f.write_text(json.dumps(recs + [recs[0]]))
    with pytest.raises(UserError, match="token 1 appears more than once"):
        NuScenesTables(root, "v1.0-mini").index("visibility")
    f.write_text(json.dumps(recs + [{"level": "x"}]))
    with pytest.raises(UserError, match=r"record #4 has no 'token' field"):
        NuScenesTables(root, "v1.0-mini").index("visibility")
    f.write_text(json.dumps({"token": "x"}))
    with pytest.raises(UserError, match="expected a JSON list of records"):
        NuScenesTables(root, "v1.0-mini").table("visibility")
    f.write_text("[{")
    with pytest.raises(UserError, match="not valid JSON") as e:
        NuScenesTables(root, "v1.0-mini").table("visibility")
    one_line(e)


def test_nan_literal_is_accepted(real_a, tmp_path):
    """Python's json (and the devkit) write NaN literals; orjson rejects them, so the reader falls back."""
    root = copy_tables(real_a, "v1.0-mini", tmp_path)
    f = root / "v1.0-mini" / "log.json"
    recs = json.loads(f.read_text())
    recs[0]["extra"] = float("nan")
    f.write_text(json.dumps(recs))
    rec = NuScenesTables(root, "v1.0-mini").table("log")[0]
    assert rec["extra"] != rec["extra"]


def test_version_and_table_errors(real_a, tmp_path):
    with pytest.raises(UserError, match=r"version 'v1.0-trainval'.*not found \(version folders here: v1.0-mini\)"):
        NuScenesTables(real_a, "v1.0-trainval")
    for bad in ("", "..", "a/b"):
        with pytest.raises(UserError, match="expected a folder name"):
            NuScenesTables(real_a, bad)
    with pytest.raises(UserError, match="folder not found"):
        NuScenesTables(tmp_path / "nowhere", "v1.0-mini")
    root = copy_tables(real_a, "v1.0-mini", tmp_path / "c")
    (root / "v1.0-mini" / "instance.json").unlink()
    (root / "v1.0-mini" / "sensor.json").unlink()
    with pytest.raises(UserError, match=r"missing table\(s\) instance.json, sensor.json"):
        NuScenesTables(root, "v1.0-mini")
    with pytest.raises(UserError, match="split file not found"):
        read_json_file(tmp_path / "x.json", "split file")


@pytest.mark.parametrize("name,ok", [
    ("samples/CAM_FRONT/a.jpg", "samples/CAM_FRONT/a.jpg"), ("./samples//a.jpg", "samples/a.jpg"),
    ("samples/x/../a.jpg", "samples/a.jpg"), ("../a.jpg", None), ("samples/../../a.jpg", None),
    ("/etc/passwd", None), ("..\\..\\a.jpg", None), ("", None), ("a\x00b", None), ("samples/..", None),
])
def test_check_relative_name(name, ok):
    if ok is None:
        with pytest.raises(UserError) as e:
            check_relative_name(name, "table sample_data: record X field 'filename'", dataroot="/data")
        assert "record X field 'filename'" in one_line(e)
    else:
        assert check_relative_name(name, "w", dataroot="/data") == ok
        assert safe_data_path("/data", name, "w") == Path("/data") / ok
    with pytest.raises(UserError):
        check_relative_name(None, "w")  # type: ignore[arg-type]


def test_symlinked_sensor_folders_inside_the_dataroot_are_fine(real_a, tmp_path):
    """The 300 GB release is often split over disks with `samples/` a symlink: that must keep working."""
    root = copy_tables(real_a, "v1.0-mini", tmp_path)
    (root / "samples").symlink_to(real_a / "samples", target_is_directory=True)
    (rec,) = load_samples(root, "v1.0-mini")
    assert (root / rec.cameras[0].image_path).is_file()


def test_all_plain_relative_agrees_with_the_one_by_one_test():
    import itertools

    from polarbevdet.data.nuscenes.tables import all_plain_relative, is_plain_relative

    good = "samples/CAM_FRONT/n015-2018__CAM_FRONT__1532402927612460.jpg"
    variants = ["", ".", "./a", "../a", "/abs", "\\win", "a\\b", "a/", "a/./b", "a//b", "a/.hidden", "C:x", "a:b",
                "x\x00", "a\nb", "\n", "ab:", 5, None, good, "sweeps/LIDAR_TOP/a.pcd.bin"]
    for combo in itertools.chain(([v] for v in variants), ([good, v] for v in variants), ([v, good] for v in variants),
                                 ([good, v, good] for v in variants)):
        assert all_plain_relative(combo) == all(map(is_plain_relative, combo)), combo
    assert all_plain_relative([]) and all_plain_relative([good] * 1000)


def test_all_plain_relative_finds_a_bad_name_at_every_place_of_its_blocks():
    """The pair test runs block by block: a bad pair at a block boundary, non-ASCII and surrogate names agree too."""
    from polarbevdet.data.nuscenes import tables as T

    good = "samples/CAM_FRONT/n015-2018__CAM_FRONT__1532402927612460.jpg"
    names = [good] * (2 * T.PAIR_BLOCK // (len(good) + 1) + 3)
    text_pos = 1  # where each name starts in the joined text ("\n" first)
    starts = []
    for n in names:
        starts.append(text_pos)
        text_pos += len(n) + 1
    at = next(i for i, s in enumerate(starts) if s + len(good) >= T.PAIR_BLOCK)  # the name over the first boundary
    for bad in ("a//b", "a/.b", "/a", ".a", "a/", ""):
        for i in (at - 1, at, at + 1, len(names) - 1):
            edited = list(names)
            edited[i] = good[:T.PAIR_BLOCK - starts[i] - 2] + bad if bad else bad
            assert T.all_plain_relative(edited) == all(map(T.is_plain_relative, edited)), (bad, i)
    assert T.all_plain_relative(names + ["samples/é/ü.jpg"])
    assert not T.all_plain_relative(names + ["samples/é//ü.jpg"])
    assert T.all_plain_relative(["a\ud800b"]) == T.is_plain_relative("a\ud800b")
    for name in ("é:x/a.jpg", "a:b", "é/ü.jpg", "samples/é//ü.jpg"):  # as 'S' UTF-8 arrays too (the fast path's)
        as_bytes = np.array([good.encode(), name.encode()])
        assert T.all_plain_relative(as_bytes) == T.all_plain_relative([good, name]) == T.is_plain_relative(name)
    assert not T.all_plain_relative(np.array([b"\xff"]))  # not UTF-8

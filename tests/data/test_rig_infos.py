"""Info files of any camera rig (issue 25, item 1): the nuScenes outputs are unchanged, version-1 files still load,
`--cameras` chooses the rig, and the rig of a dataroot comes from its sensor table.

The "before" are info files written by the code before the info format took any rig (tests/data/fixtures/infos_v1,
schema version 1): today's `prepare-data` of the same fixtures must write the same arrays (dtype, shape, values)
and the same index but for the deliberate `schema_version` 2 (and the writer's version string).
"""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from polarbevdet.data.classes import CAMERA_CHANNELS
from polarbevdet.data.infofiles.infos import INDEX_MEMBER, SCHEMA_VERSION, info_path, load_infos, save_infos
from polarbevdet.data.infofiles.prepare import prepare_data
from polarbevdet.data.loading.dataset import DetectionDataset
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.data.nuscenes.selection import camera_rig, default_camera_order
from polarbevdet.data.nuscenes.tables import NuScenesTables
from polarbevdet.errors import UserError

V1 = Path(__file__).resolve().parent / "fixtures" / "infos_v1"
BEFORE = {"real_a": ("v1.0-mini", "mini_train", V1 / "real_a_mini_train.npz"),
          "real_b": ("v1.0-trainval", "val", V1 / "real_b_val.npz")}


def members(path: Path) -> tuple[dict, dict[str, np.ndarray], list[str]]:
    """(index, arrays, member order) of an info file, read with numpy alone."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    index = json.loads(arrays.pop(INDEX_MEMBER).tobytes())
    with zipfile.ZipFile(path) as zf:
        order = zf.namelist()
    return index, arrays, order


def same_records(a, b) -> bool:
    from test_prepare import same  # the deep equality of records (arrays by value, NaN == NaN)

    return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("which", sorted(BEFORE))
@pytest.mark.parametrize("reference", [False, True])
def test_nuscenes_info_files_keep_their_arrays_and_index(which, reference, request, tmp_path):
    root = request.getfixturevalue(which)
    version, split, before = BEFORE[which]
    prepare_data(root, version, tmp_path / "out", reference=reference)
    old_index, old, old_order = members(before)
    new_index, new, new_order = members(info_path(tmp_path / "out", split))
    assert new_order == old_order  # the same members in the same order
    assert sorted(new) == sorted(old)
    for name, a in old.items():
        b = new[name]
        assert (b.dtype, b.shape) == (a.dtype, a.shape), name
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), name
    assert old_index["schema_version"] == 1 and new_index["schema_version"] == SCHEMA_VERSION == 2
    assert old_index["camera_channels"] == new_index["camera_channels"] == list(CAMERA_CHANNELS)
    strip = lambda ix: {**ix, "schema_version": None, "writer": None, "meta": {**ix["meta"], "dataroot": None}}  # noqa: E731
    assert strip(new_index) == strip(old_index)
    assert Path(new_index["meta"]["dataroot"]) == Path(root).resolve()


@pytest.mark.parametrize("which", sorted(BEFORE))
def test_version_1_files_still_load_as_the_same_records(which, request, tmp_path):
    root = request.getfixturevalue(which)
    version, split, before = BEFORE[which]
    old = load_infos(before)
    assert old.index["schema_version"] == 1 and old.camera_channels == CAMERA_CHANNELS
    prepare_data(root, version, tmp_path / "out")
    new = load_infos(info_path(tmp_path / "out", split))
    assert same_records(list(old), list(new))
    assert same_records(list(old), load_samples(root, version, scenes=old.meta["scenes"]))
    ds = DetectionDataset(old, dataroot=root, cfg=None, train=False)  # the dataset takes a version-1 file as is
    assert ds.camera_channels == CAMERA_CHANNELS


def test_cameras_option_picks_the_slots_of_the_full_rig(real_a, tmp_path):
    prepare_data(real_a, "v1.0-mini", tmp_path / "all")
    full = load_infos(info_path(tmp_path / "all", "mini_train"))
    chosen = ["CAM_BACK", "CAM_FRONT_LEFT"]
    for reference in (False, True):
        out = tmp_path / f"two{int(reference)}"
        prepare_data(real_a, "v1.0-mini", out, cameras=",".join(chosen), reference=reference)
    a, b = (info_path(tmp_path / f"two{i}", "mini_train") for i in (0, 1))
    assert a.read_bytes() == b.read_bytes()  # fast and reference paths agree on a chosen rig too
    two = load_infos(a)
    assert two.camera_channels == tuple(chosen) and two.index["camera_channels"] == chosen
    cols = [CAMERA_CHANNELS.index(c) for c in chosen]
    for name, arr in two.arrays.items():
        if name.startswith("cam_"):
            assert arr.shape[1] == 2, name
            assert np.array_equal(arr, full.arrays[name][:, cols]), name  # exactly those slots of the full rig
        else:
            assert np.array_equal(arr, full.arrays[name], equal_nan=arr.dtype.kind == "f"), name
    assert [c.channel for c in two[0].cameras] == chosen


@pytest.mark.parametrize("cameras, match", [
    ("CAM_FRONT,CAM_NOPE", r"camera 'CAM_NOPE' is not a camera channel of table sensor in .* \(its cameras: CAM_FRONT, "
                           r"CAM_FRONT_RIGHT, CAM_FRONT_LEFT, CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT\)"),
    ("LIDAR_TOP", "camera 'LIDAR_TOP' is not a camera channel"),
    ("RADAR_FRONT", "camera 'RADAR_FRONT' is not a camera channel"),
    ("CAM_BACK,CAM_BACK", "camera list names 'CAM_BACK' twice"),
    ("CAM_BACK,,CAM_FRONT", "expected comma-separated camera channel names"),
    ([], "camera list is empty"),
])
def test_bad_camera_lists_are_one_line_errors(real_a, tmp_path, cameras, match):
    with pytest.raises(UserError, match=match) as info:
        prepare_data(real_a, "v1.0-mini", tmp_path / "out", cameras=cameras)
    assert "\n" not in str(info.value)
    assert not (tmp_path / "out").exists()  # nothing written


def test_cameras_option_on_the_command_line(real_a, tmp_path, capsys):
    from test_prepare import cli_main

    assert cli_main(["prepare-data", "--dataroot", str(real_a), "--out", str(tmp_path / "o"),
                     "--cameras", "CAM_FRONT, CAM_BACK"]) == 0
    assert load_infos(info_path(tmp_path / "o", "mini_train")).camera_channels == ("CAM_FRONT", "CAM_BACK")
    capsys.readouterr()
    assert cli_main(["prepare-data", "--dataroot", str(real_a), "--out", str(tmp_path / "x"), "--cameras", "X"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: camera 'X' is not a camera channel")


def _copy_tables(src: Path, version: str, dst: Path) -> Path:
    shutil.copytree(src / version, dst / version, copy_function=shutil.copyfile)  # writable copies of the tables
    return dst


def test_rig_order_of_a_dataroot(real_a, tmp_path):
    """nuScenes cameras take CAMERA_CHANNELS order whatever the sensor table's order (so a reordered table writes the
    same bytes); other channels follow in table order; a camera without calibrated_sensor is not in the rig."""
    root = _copy_tables(real_a, "v1.0-mini", tmp_path / "root")
    sensor = root / "v1.0-mini" / "sensor.json"
    records = json.loads(sensor.read_text())
    assert [r["channel"] for r in records if r["modality"] == "camera"] != list(CAMERA_CHANNELS)  # the table's own order
    prepare_data(root, "v1.0-mini", tmp_path / "a", tables_only=True)
    sensor.write_text(json.dumps(records[::-1]))
    prepare_data(root, "v1.0-mini", tmp_path / "b", tables_only=True)
    for split in ("mini_train", "mini_val"):
        assert info_path(tmp_path / "a", split).read_bytes() == info_path(tmp_path / "b", split).read_bytes()
    # renamed channels are not nuScenes cameras: table order, after the nuScenes ones
    renamed = [{**r, "channel": r["channel"].replace("CAM_BACK", "REAR")} for r in records]
    renamed.append({"token": "f" * 32, "channel": "CAM_UNUSED", "modality": "camera"})  # no calibrated_sensor
    sensor.write_text(json.dumps(renamed))
    rig = camera_rig(NuScenesTables(root, "v1.0-mini"))
    in_table = [r["channel"] for r in renamed if r["modality"] == "camera" and r["channel"] != "CAM_UNUSED"]
    assert rig == default_camera_order(in_table)
    assert rig[:3] == ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT")
    assert list(rig[3:]) == [c for c in in_table if c.startswith("REAR")]


def test_no_camera_and_missing_camera_messages(real_a, tmp_path):
    root = _copy_tables(real_a, "v1.0-mini", tmp_path / "root")
    sensor = root / "v1.0-mini" / "sensor.json"
    records = json.loads(sensor.read_text())
    sensor.write_text(json.dumps([{**r, "modality": "radar"} if r["modality"] == "camera" else r for r in records]))
    with pytest.raises(UserError, match="has no camera .*--tables-only prepares GT"):
        prepare_data(root, "v1.0-mini", tmp_path / "o")  # sensor files checked: the rig needs a camera
    prepare_data(root, "v1.0-mini", tmp_path / "t", tables_only=True)  # GT, poses and calibration only
    infos = load_infos(info_path(tmp_path / "t", "mini_train"))
    assert infos.camera_channels == () and infos.arrays["cam_present"].shape == (1, 0)
    assert infos[0].cameras == []
    with pytest.raises(UserError, match="no camera; the detector needs images"):
        DetectionDataset(infos, dataroot=root, cfg=None, train=False)


def test_records_of_any_rig_round_trip(tmp_path):
    """save_infos of records with other channels: the rig of the records (nuScenes names first), any N."""
    from test_prepare import random_records

    recs = random_records(12, seed=5)
    names = {"CAM_FRONT": "FRONT", "CAM_BACK": "REAR"}  # two renamed, four nuScenes cameras kept
    for r in recs:
        for c in r.cameras:
            c.channel = names.get(c.channel, c.channel)
    path = save_infos(tmp_path / "x.npz", recs)
    infos = load_infos(path)
    kept = tuple(c for c in CAMERA_CHANNELS if c not in names)
    present = [c.channel for r in recs for c in r.cameras]
    assert infos.camera_channels == kept + tuple(dict.fromkeys(c for c in present if c in names.values()))
    assert infos.arrays["cam_present"].shape == (12, 6)
    assert same_records([_sorted(r, infos.camera_channels) for r in recs], list(infos))


def _sorted(rec, rig):
    import dataclasses

    return dataclasses.replace(rec, cameras=sorted(rec.cameras, key=lambda c: rig.index(c.channel)))

"""`prepare_data`, info files (save/load round trips, schema checks) and split resolution."""

from __future__ import annotations

import dataclasses
import json
import shutil
import zipfile

import numpy as np
import pytest
from conftest import DATA_SAMPLES

from polarbevdet.data.classes import CAMERA_CHANNELS, DETECTION_CLASSES
from polarbevdet.data.infofiles.infos import INDEX_MEMBER, info_path, load_infos, save_infos
from polarbevdet.data.infofiles.prepare import count_boxes, prepare_data
from polarbevdet.data.infofiles.records import CameraRecord, GTBoxes, LidarRecord, SampleRecord
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.data.nuscenes.splits import read_split_file, resolve_split_scenes
from polarbevdet.data.nuscenes.tables import NuScenesTables
from polarbevdet.errors import UserError
from polarbevdet_cli.main import main as _cli_main


def cli_main(argv: list[str]) -> int:
    """The CLI in-process; typer's standalone mode ends a successful command with SystemExit(0)."""
    try:
        return _cli_main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def same(a, b) -> bool:
    """Deep equality of records: arrays by value (NaN == NaN) and dtype, dataclasses field by field."""
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    return type(a) is type(b) and a == b


# -- prepare-data on the real fixtures ---------------------------------------------------------------------
@pytest.mark.parametrize("which,version,tables_only,expect", [
    ("real_a", "v1.0-mini", False, {"mini_train": 1, "mini_val": 0}),
    ("real_b", "v1.0-trainval", False, {"train": 0, "val": 1}),
    ("realgt_minival", "v1.0-mini", True, {"real_minival": 81}),  # the splits of v1.0-mini/splits.json
])
def test_prepare_real_fixtures(which, version, tables_only, expect, request, tmp_path):
    root = request.getfixturevalue(which)
    out = tmp_path / "out"
    summary = prepare_data(root, version, out, tables_only=tables_only)
    assert json.loads((out / "summary.json").read_text()) == summary
    assert {k: v["samples"] for k, v in summary["splits"].items()} == expect
    assert sorted(p.name for p in out.iterdir()) == sorted([".polarbev-output.json", "summary.json"]
                                                           + [f"infos_{s}.npz" for s in expect])
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary folder left beside it
    tables = NuScenesTables(root, version)
    for split, n in expect.items():
        infos = load_infos(info_path(out, split))
        assert len(infos) == n and infos.meta["split"] == split and infos.meta["version"] == version
        scenes = resolve_split_scenes([split], version=version, tables=tables)[split]
        ref = load_samples(root, version, scenes=scenes, check_files=not tables_only, tables=tables) if scenes else []
        assert len(ref) == n and all(same(a, b) for a, b in zip(ref, infos))
        assert summary["splits"][split]["boxes"] == count_boxes(ref)
        assert list(summary["splits"][split]["boxes"]) == list(DETECTION_CLASSES)


def test_prepare_counts_real_a_by_hand(real_a, tmp_path):
    """README: 69 annotations, 1 pushable_pullable (dropped), 3 with zero points."""
    summary = prepare_data(real_a, "v1.0-mini", tmp_path / "o", splits="mini_train")
    anns = json.loads((real_a / "v1.0-mini" / "sample_annotation.json").read_text())
    inst = {i["token"]: i["category_token"] for i in json.loads((real_a / "v1.0-mini" / "instance.json").read_text())}
    cat = {c["token"]: c["name"] for c in json.loads((real_a / "v1.0-mini" / "category.json").read_text())}
    from polarbevdet.data.classes import CATEGORY_TO_DETECTION

    expect = dict.fromkeys(DETECTION_CLASSES, 0)
    for a in anns:
        name = CATEGORY_TO_DETECTION.get(cat[inst[a["instance_token"]]])
        if name and a["num_lidar_pts"] + a["num_radar_pts"] >= 1:
            expect[name] += 1
    assert summary["splits"]["mini_train"]["boxes"] == expect and sum(expect.values()) == 65


def test_prepare_refuses_a_foreign_folder_and_replaces_its_own(real_a, tmp_path):
    """The output-folder policy (utils/outdir.py): a folder polarbev did not write is refused untouched; an
    earlier output is replaced as a whole, with the user's normal file modes."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="was not written by polarbev"):
        prepare_data(real_a, "v1.0-mini", out, splits=["mini_train"])
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    (out / "notes.txt").unlink()
    prepare_data(real_a, "v1.0-mini", out, splits=["mini_train", "mini_val"])
    prepare_data(real_a, "v1.0-mini", out, splits=["mini_train"])
    assert sorted(p.name for p in out.iterdir()) == [".polarbev-output.json", "infos_mini_train.npz", "summary.json"]
    assert len(load_infos(out / "infos_mini_train.npz")) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert (out / "summary.json").stat().st_mode & 0o044  # readable by others as the umask allows


def test_prepare_split_file_and_cli(real_b, tmp_path, capsys):
    sf = tmp_path / "splits.json"
    sf.write_text(json.dumps({"mine": ["scene-0003"], "empty": []}))
    rc = cli_main(["prepare-data", "--dataroot", str(real_b), "--version", "v1.0-trainval",
                   "--out", str(tmp_path / "o"), "--split-file", str(sf)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "mine" in printed and "empty" in printed and "pedestrian" in printed and "37" in printed
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["splits"]["mine"] == {"samples": 1, "boxes": {**dict.fromkeys(DETECTION_CLASSES, 0),
                                                                  "car": 25, "pedestrian": 9, "traffic_cone": 3}}
    assert summary["splits"]["empty"]["samples"] == 0 and len(load_infos(tmp_path / "o" / "infos_empty.npz")) == 0


# -- info files ----------------------------------------------------------------------------------------------
def random_records(n: int, seed: int = 0) -> list[SampleRecord]:
    """Adversarial records: unicode strings, missing cameras, empty GT, NaN velocities, odd sizes."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        cams = []
        for j, ch in enumerate(CAMERA_CHANNELS):
            if rng.random() < 0.2:
                continue
            cams.append(CameraRecord(channel=ch, image_path=f"samples/{ch}/ü{i}_{j}.jpg", timestamp=int(rng.integers(1e15)),
                                     intrinsics=rng.normal(size=(3, 3)), ego_T_cam=rng.normal(size=(4, 4)),
                                     global_T_ego=rng.normal(size=(4, 4)), width=int(rng.integers(1, 2000)),
                                     height=int(rng.integers(1, 2000)), sample_data_token=f"sd{i}{j}"))
        m = int(rng.integers(0, 5)) if i % 3 else 0
        vel = rng.normal(size=(m, 2))
        vel[rng.random(m) < 0.3] = np.nan
        gt = GTBoxes(center_ego=rng.normal(size=(m, 3)), size_lwh=rng.random((m, 3)), yaw_ego=rng.normal(size=m),
                     velocity_ego=vel.copy(), center_global=rng.normal(size=(m, 3)), rotation_global=rng.normal(size=(m, 4)),
                     velocity_global=vel, labels=rng.integers(0, 10, m).astype(np.int64),
                     attributes=[["", "vehicle.moving", "pedestrian.standing"][k % 3] for k in range(m)],
                     num_lidar_pts=rng.integers(0, 5000, m).astype(np.int64), num_radar_pts=rng.integers(0, 9, m).astype(np.int64),
                     visibility=[str(k % 4 + 1) for k in range(m)], instance_tokens=[f"inst-{i}-{k}-Ω" for k in range(m)],
                     annotation_tokens=[f"ann{i:05d}{k}" * (1 + k % 2) for k in range(m)])
        out.append(SampleRecord(token=f"tok{i}", scene_token="sc", scene_name=f"scene-{i % 4}", timestamp=int(rng.integers(1e15)),
                                prev=f"tok{i - 1}" if i else "", next="", cameras=cams, gt=gt,
                                lidar=LidarRecord(path=f"samples/LIDAR_TOP/{i}.pcd.bin", timestamp=i, ego_T_lidar=rng.normal(size=(4, 4)),
                                                  global_T_ego=rng.normal(size=(4, 4)), sample_data_token=f"l{i}")))
    return out


@pytest.mark.parametrize("mmap", [True, False])
def test_info_round_trip_adversarial(tmp_path, mmap):
    recs = random_records(60)
    path = save_infos(tmp_path / "x.npz", recs, meta={"note": "é"})
    infos = load_infos(path, mmap=mmap)
    assert len(infos) == 60 and infos.meta == {"note": "é"}
    assert all(same(a, b) for a, b in zip(recs, infos))
    assert same(infos[-1], recs[-1]) and all(same(a, b) for a, b in zip(infos[10:20:3], recs[10:20:3]))
    with pytest.raises(IndexError):
        infos[60]
    assert infos.tokens[:3] == ["tok0", "tok1", "tok2"] and infos.index_of("tok7") == 7
    r = infos[4]
    r.gt.center_ego[:] = 0  # records own writable copies
    if mmap:
        assert not infos.arrays["box_center_ego"].flags.writeable  # read-only pages of the file
    with zipfile.ZipFile(path) as z:  # a plain npz: numpy reads it without pickle
        assert all(zi.compress_type == zipfile.ZIP_STORED for zi in z.infolist())
    with np.load(path, allow_pickle=False) as z:
        assert INDEX_MEMBER in z.files and z["box_offsets"][-1] == infos.num_boxes


def test_info_compressed_npz_still_loads(tmp_path):
    recs = random_records(7, seed=3)
    path = save_infos(tmp_path / "x.npz", recs)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez_compressed(tmp_path / "c.npz", **arrays)
    assert all(same(a, b) for a, b in zip(recs, load_infos(tmp_path / "c.npz")))


def test_info_schema_errors(tmp_path):
    path = save_infos(tmp_path / "x.npz", random_records(3))
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    index = json.loads(arrays[INDEX_MEMBER].tobytes())

    def write(name, idx=None, drop=None):
        a = {k: v for k, v in arrays.items() if k != drop}
        if idx is not None:
            a[INDEX_MEMBER] = np.frombuffer(json.dumps(idx).encode(), dtype=np.uint8)
        np.savez(tmp_path / name, **a)
        return tmp_path / name

    with pytest.raises(UserError, match="schema version 99"):
        load_infos(write("v.npz", {**index, "schema_version": 99}))
    with pytest.raises(UserError, match="not a polarbevdet info file"):
        load_infos(write("f.npz", {**index, "format": "mmdet3d"}))
    with pytest.raises(UserError, match="no array 'box_token'"):
        load_infos(write("d.npz", drop="box_token"))
    with pytest.raises(UserError, match="no __index__ member"):
        load_infos(write("i.npz", drop=INDEX_MEMBER))
    with pytest.raises(UserError, match="class list differs"):
        load_infos(write("c.npz", {**index, "classes": ["car"]}))
    for rig in (["CAM_FRONT", "CAM_FRONT"], "CAM_FRONT", [""], [1]):  # not a list of distinct channel names
        with pytest.raises(UserError, match="camera_channels .* re-run prepare-data"):
            load_infos(write("r.npz", {**index, "camera_channels": rig}))
    with pytest.raises(UserError, match=r"array 'cam_present' has shape \(3, 6\) .* expected \(3, 5\)"):
        load_infos(write("n.npz", {**index, "camera_channels": index["camera_channels"][:5]}))  # the rig's N
    with pytest.raises(UserError, match="version 1: the six nuScenes cameras"):
        load_infos(write("o.npz", {**index, "schema_version": 1, "camera_channels": ["A", "B", "C", "D", "E", "F"]}))
    (tmp_path / "t.npz").write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(UserError, match="not a readable info file"):
        load_infos(tmp_path / "t.npz")
    with pytest.raises(UserError, match="info file not found"):
        load_infos(tmp_path / "none.npz")
    obj = tmp_path / "o.npz"
    np.savez(obj, **{**arrays, "box_token": np.array([object()] * 3, dtype=object)})
    with pytest.raises(UserError):
        load_infos(obj)


# -- splits --------------------------------------------------------------------------------------------------
def test_resolve_official_and_version_rules(real_a, real_b, realgt_minival):
    ta, tb, tm = (NuScenesTables(real_a, "v1.0-mini"), NuScenesTables(real_b, "v1.0-trainval"),
                  NuScenesTables(realgt_minival, "v1.0-mini"))
    assert resolve_split_scenes(tables=ta) == {"mini_train": ["scene-0061"], "mini_val": []}
    assert resolve_split_scenes("train,val", tables=tb) == {"train": [], "val": ["scene-0003"]}
    assert len(resolve_split_scenes(["val"], version="v1.0-trainval")["val"]) == 150  # no tables: full lists
    assert resolve_split_scenes(tables=tm) == {"real_minival": ["scene-0103", "scene-0916"]}
    assert resolve_split_scenes(["mini_val", "real_minival"], tables=tm) == {
        "mini_val": ["scene-0103", "scene-0916"], "real_minival": ["scene-0103", "scene-0916"]}
    with pytest.raises(UserError, match=r"official split of \*trainval versions, not of 'v1.0-mini'"):
        resolve_split_scenes(["train"], tables=ta)
    with pytest.raises(UserError, match="'nope' is not an official nuScenes split"):
        resolve_split_scenes(["nope"], tables=ta)
    with pytest.raises(UserError, match="named twice"):
        resolve_split_scenes("mini_val,mini_val", tables=ta)
    with pytest.raises(UserError, match="no official splits match"):
        resolve_split_scenes(version="v2.0-custom")


@pytest.mark.parametrize("content,message", [
    ("[1, 2]", "expected a JSON object"), ("{}", "defines no split"), ('{"a": "scene-1"}', "must be a list"),
    ('{"a": [1]}', "expected scene names"), ('{"a": ["s", "s"]}', "lists scene 's' twice"),
    ('{"../x": []}', "split name '../x'"), ('{"a": ["scene-9999"]}', "scene-9999 that are not in the scene table"),
    ("{", "not valid JSON"),
])
def test_split_file_validation(real_a, tmp_path, content, message):
    f = tmp_path / "s.json"
    f.write_text(content)
    with pytest.raises(UserError, match=message) as e:
        resolve_split_scenes(split_file=f, tables=NuScenesTables(real_a, "v1.0-mini"))
    assert "\n" not in str(e.value) and (str(f) in str(e.value))


def test_split_file_selection(real_a, tmp_path):
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"a": ["scene-0061"], "b": []}))
    assert read_split_file(f) == {"a": ["scene-0061"], "b": []}
    t = NuScenesTables(real_a, "v1.0-mini")
    assert resolve_split_scenes(["b"], split_file=f, tables=t) == {"b": []}
    with pytest.raises(UserError, match="defines no split 'c'"):
        resolve_split_scenes(["c"], split_file=f, tables=t)


def test_version_splits_json_defines_custom_and_nonofficial_names(real_a, tmp_path):
    """A version folder's splits.json (synthetic sets) defines train/val when the version is not trainval."""
    root = tmp_path / "d"
    shutil.copytree(real_a / "v1.0-mini", root / "v1.0-synth")
    (root / "v1.0-synth" / "splits.json").write_text(json.dumps({"train": ["scene-0061"], "val": []}))
    t = NuScenesTables(root, "v1.0-synth")
    assert resolve_split_scenes(tables=t) == {"train": ["scene-0061"], "val": []}
    out = prepare_data(root, "v1.0-synth", tmp_path / "o", tables_only=True)
    assert out["splits"]["train"]["samples"] == 1


def test_progress_bar(monkeypatch, capsys):
    from polarbevdet.utils.progress import ProgressSteps, progress

    assert list(progress(range(5), description="quiet")) == [0, 1, 2, 3, 4]  # not a terminal: no bar
    assert capsys.readouterr().err == ""
    monkeypatch.setenv("POLARBEV_PROGRESS", "1")
    assert list(progress(iter(range(300)), total=300, description="items")) == list(range(300))
    with ProgressSteps(total=10, description="bytes") as p:
        p.advance(10)
    err = capsys.readouterr().err
    assert "items" in err and "300/300" in err and "/s" in err and "bytes" in err
    gen = progress(range(10), description="early stop")
    assert next(gen) == 0
    gen.close()  # breaking out of a loop closes the bar cleanly


def test_cli_default_dataroot_is_data_samples(tmp_path, capsys, monkeypatch):
    """`polarbev prepare-data --out DIR` alone prepares the embedded data_samples/ (its splits.json)."""
    from polarbevdet.data.nuscenes.dataroot import default_dataroot, detect_version

    monkeypatch.delenv("POLARBEV_DATAROOT", raising=False)
    repo_samples = DATA_SAMPLES
    if not any((p / "sample.json").is_file() for p in repo_samples.glob("*")):
        pytest.skip("data_samples/ has no version folder yet")
    assert default_dataroot() == repo_samples
    version = detect_version(repo_samples)
    assert cli_main(["prepare-data", "--out", str(tmp_path / "o")]) == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    splits = json.loads((repo_samples / version / "splits.json").read_text())
    distinct = [n for i, n in enumerate(splits) if all(splits[m] != splits[n] for m in list(splits)[:i])]
    assert list(summary["splits"]) == distinct == ["train", "val"]  # synth_* duplicate train/val
    assert all(v["samples"] > 0 for v in summary["splits"].values())
    assert "car" in capsys.readouterr().out
    monkeypatch.setenv("POLARBEV_DATAROOT", str(tmp_path / "elsewhere"))
    assert default_dataroot() == tmp_path / "elsewhere"


def test_info_writer_in_the_background_writes_what_save_infos_writes(tmp_path, realgt_minival):
    from polarbevdet.data.infofiles.infos import InfoWriter, save_infos
    from polarbevdet.data.nuscenes.samples import load_sample_columns

    columns = load_sample_columns(realgt_minival, "v1.0-mini", check_files=False)
    save_infos(tmp_path / "a.npz", columns, meta={"x": 1})
    writer = InfoWriter(tmp_path / "b.npz")
    names = list(columns.arrays)
    writer.add({n: columns.arrays[n] for n in names[:5]})
    writer.add({n: columns.arrays[n] for n in names[5:]})
    assert not (tmp_path / "b.npz").exists()  # published at finish only
    writer.finish(columns, meta={"x": 1})
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()


def test_info_writer_abort_leaves_nothing(tmp_path, realgt_minival):
    from polarbevdet.data.infofiles.infos import InfoWriter
    from polarbevdet.data.nuscenes.samples import load_sample_columns

    columns = load_sample_columns(realgt_minival, "v1.0-mini", check_files=False)
    writer = InfoWriter(tmp_path / "c.npz")
    writer.add(columns.arrays)
    writer.abort()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("which", ["data_samples", "real_a", "real_b", "realgt_minival"])
def test_reference_path_writes_byte_identical_info_files(which, tmp_path, request):
    """`prepare-data --reference` (the dict tables, one process) and the default fast readers write the same bytes."""
    from conftest import DATA_SAMPLES
    from polarbevdet_cli.main import main

    root = DATA_SAMPLES if which == "data_samples" else request.getfixturevalue(which)
    extra = ["--tables-only"] if which == "realgt_minival" else []
    if which in ("real_a", "real_b", "realgt_minival"):
        extra += ["--splits", "mini_val"] if which == "realgt_minival" else []
    fast, ref = tmp_path / "fast", tmp_path / "ref"
    assert main(["prepare-data", "--dataroot", str(root), "--out", str(fast), *extra]) == 0
    assert main(["prepare-data", "--dataroot", str(root), "--out", str(ref), "--reference", *extra]) == 0
    files = sorted(p.name for p in fast.iterdir() if p.name.endswith((".npz", ".json")) and not p.name.startswith("."))
    assert files and files == sorted(p.name for p in ref.iterdir() if p.name.endswith((".npz", ".json"))
                                     and not p.name.startswith("."))
    for name in files:
        assert (fast / name).read_bytes() == (ref / name).read_bytes(), name


def test_reference_path_does_not_touch_the_fast_readers(tmp_path, monkeypatch):
    from conftest import DATA_SAMPLES
    from polarbevdet.data.infofiles import prepare

    def refuse(*a, **k):
        raise AssertionError("the fast readers ran under reference=True")

    monkeypatch.setattr(prepare, "AnnotationColumnsLoader", refuse)
    monkeypatch.setattr(prepare.KeyFrameTables, "read", refuse)
    summary = prepare.prepare_data(DATA_SAMPLES, "v1.0-synth", tmp_path / "ref", reference=True)
    assert summary["splits"]["train"]["samples"] == 12
    with pytest.raises(AssertionError, match="fast readers ran"):
        prepare.prepare_data(DATA_SAMPLES, "v1.0-synth", tmp_path / "fast")

"""Camera rigs of the generator (issue 25, item 3): the bundled rigs say what they claim, the nuScenes rig is today's
rig bit for bit (and regenerating data_samples/ gives its tables and sweeps byte for byte), rig files round-trip,
and every problem in a rig file is a one-line error naming the file and the field."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math

import numpy as np
import pytest
from conftest import DATA_SAMPLES

from polarbevdet.data.classes import CAMERA_CHANNELS, LIDAR_CHANNEL
from polarbevdet.errors import UserError
from polarbevdet.synthetic import SyntheticConfig, make_synthetic
from polarbevdet.synthetic.camera_rig import (BUNDLED_RIGS, camera_yaw_deg, default_time_offset_us, load_rig,
                                              parse_rig, rig_json)
from polarbevdet.synthetic.sensors import CAMERA_OFFSETS_US, rig as nuscenes_vehicle
from polarbevdet_cli.main import main as _cli_main

NUSCENES_LOGS = ("n015-2018-07-24-11-22-45+0800", "n008-2018-08-01-15-16-36-0400")


def cli(argv: list[str]) -> int:
    try:
        return _cli_main([str(a) for a in argv])
    except SystemExit as exc:
        return int(exc.code or 0)


def hfov_deg(cam) -> float:
    """Horizontal field of view of a pinhole camera: the image's left and right edges (pixel centres at integers)."""
    k = np.asarray(cam.intrinsic)
    w = cam.image_size[0]
    return math.degrees(math.atan((k[0, 2] + 0.5) / k[0, 0]) + math.atan((w - 0.5 - k[0, 2]) / k[0, 0]))


def test_the_nuscenes_rig_is_the_real_calibrations_bit_for_bit():
    rig = load_rig("nuscenes")
    assert rig.channels == CAMERA_CHANNELS and rig.resolution == (800, 450)
    assert [v.calib_log for v in rig.vehicles] == list(NUSCENES_LOGS) and [v.name for v in rig.vehicles] == ["n015",
                                                                                                            "n008"]
    for v in rig.vehicles:
        real = nuscenes_vehicle(v.calib_log)  # resources/camera_calibrations.json
        for ch, cal in v.sensors.items():
            assert (cal.translation, cal.rotation, cal.intrinsic) == (real[ch].translation, real[ch].rotation,
                                                                      real[ch].intrinsic), ch
            if ch != LIDAR_CHANNEL:
                assert cal.image_size == (1600, 900) and cal.offset_us == CAMERA_OFFSETS_US[ch]
    assert rig.image_sizes((800, 450)) == dict.fromkeys(CAMERA_CHANNELS, (800, 450))


def test_waymo5_is_the_public_waymo_layout():
    rig = load_rig("waymo5")
    assert rig.channels == ("FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT") and len(rig.vehicles) == 1
    cams = {c.channel: c for c in rig.vehicles[0].cameras}
    assert {ch: c.image_size for ch, c in cams.items()} == {"FRONT": (1920, 1280), "FRONT_LEFT": (1920, 1280),
                                                            "FRONT_RIGHT": (1920, 1280), "SIDE_LEFT": (1920, 886),
                                                            "SIDE_RIGHT": (1920, 886)}
    yaws = {ch: camera_yaw_deg(c.rotation) for ch, c in cams.items()}
    assert yaws == pytest.approx({"FRONT": 0, "FRONT_LEFT": 45, "FRONT_RIGHT": -45, "SIDE_LEFT": 90,
                                  "SIDE_RIGHT": -90}, abs=1e-6)
    for c in cams.values():
        assert hfov_deg(c) == pytest.approx(50.4, abs=0.01)  # +-25.2 degrees each
    left = max(yaws[ch] + hfov_deg(c) / 2 for ch, c in cams.items())
    right = min(yaws[ch] - hfov_deg(c) / 2 for ch, c in cams.items())
    assert left == pytest.approx(115.2, abs=0.01) and right == pytest.approx(-115.2, abs=0.01)  # +-0.64 pi, 230.4 deg
    assert math.radians(left) == pytest.approx(0.64 * math.pi, abs=2e-4)  # the authors' Waymo grid spans exactly this
    ordered = sorted(cams, key=lambda ch: yaws[ch])
    for a, b in zip(ordered, ordered[1:]):  # neighbours overlap: no gap inside the 230 degrees
        assert yaws[b] - hfov_deg(cams[b]) / 2 < yaws[a] + hfov_deg(cams[a]) / 2
    assert "Waymo Open Dataset" in rig.source and "approximation" in rig.source  # says where the numbers come from
    sizes = rig.image_sizes(rig.resolution)
    assert sizes["FRONT"] == (480, 320) and sizes["SIDE_LEFT"] == (480, 222)  # one scale per axis, rounded


def test_front3_is_the_front_of_the_nuscenes_rig():
    rig, nus = load_rig("front3"), load_rig("nuscenes")
    assert rig.channels == ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT")
    for v, w in zip(rig.vehicles, nus.vehicles):
        assert v.cameras == tuple(w[ch] for ch in rig.channels) and v.lidar == w.lidar
    yaws = sorted(camera_yaw_deg(c.rotation) for c in rig.vehicles[0].cameras)
    assert yaws == pytest.approx([-56.4, 0.3, 55.2], abs=0.1)


def test_bundled_rigs_are_package_data():
    from conftest import REPO

    assert '"polarbevdet.synthetic" = ["rigs/*.json"]' in (REPO / "pyproject.toml").read_text()  # a wheel ships them
    files = sorted(p.stem for p in (REPO / "src/polarbevdet/synthetic/rigs").glob("*.json"))
    assert files == sorted(BUNDLED_RIGS)


def test_default_time_offsets_fit_the_measured_nuscenes_ones():
    for v in load_rig("nuscenes").vehicles:
        for c in v.cameras:
            assert abs(default_time_offset_us(c.rotation) - CAMERA_OFFSETS_US[c.channel]) <= 200, c.channel  # 0.2 ms
    for c in load_rig("waymo5").vehicles[0].cameras:
        assert -50_000 < c.offset_us <= 0


@pytest.mark.parametrize("name", BUNDLED_RIGS)
def test_rigs_round_trip_through_json(name, tmp_path):
    rig = load_rig(name)
    again = parse_rig(json.loads(rig_json(rig)), source="x")
    assert dataclasses.replace(again, path=None) == rig
    path = tmp_path / f"{name}.json"
    path.write_text(rig_json(rig))
    from_file = load_rig(str(path))
    assert from_file.path == str(path.resolve()) and dataclasses.replace(from_file, path=None) == rig


def test_regenerating_data_samples_gives_its_tables_and_sweeps(tmp_path):
    """The nuScenes rig (the default) generates today's dataroot: data_samples/ regenerated from its synthetic.json
    has the same 13 tables, splits, LiDAR sweeps and README, byte for byte (JPEG bytes depend on the JPEG library)."""
    prov = json.loads((DATA_SAMPLES / "synthetic.json").read_text())["config"]
    cfg = SyntheticConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in prov.items()}, workers=0)
    assert cfg.rig == "nuscenes"
    make_synthetic(tmp_path / "ds", cfg)
    files = sorted(p.relative_to(DATA_SAMPLES) for p in DATA_SAMPLES.rglob("*")
                   if p.is_file() and p.suffix != ".jpg" and p.name != "synthetic.json")
    assert len(files) > 20
    for rel in files:
        assert hashlib.sha256((tmp_path / "ds" / rel).read_bytes()).digest() == hashlib.sha256(
            (DATA_SAMPLES / rel).read_bytes()).digest(), rel
    jpgs = sorted(p.relative_to(DATA_SAMPLES) for p in DATA_SAMPLES.rglob("*.jpg"))
    assert jpgs == sorted(p.relative_to(tmp_path / "ds") for p in (tmp_path / "ds").rglob("*.jpg"))
    got = json.loads((tmp_path / "ds" / "synthetic.json").read_text())["config"]
    assert got == {**prov, "rig": "nuscenes"}  # the provenance now names the rig


# -- bad rig files ---------------------------------------------------------------------------------------------------
def _good() -> dict:
    doc = json.loads(rig_json(load_rig("waymo5")))
    doc["vehicles"][0]["cameras"][1]["intrinsic"] = {"fx": 2040.1, "fy": 2040.1, "cx": 959.5, "cy": 639.5}
    return doc


def _set(doc: dict, path: tuple, value) -> dict:
    node = doc
    for key in path[:-1]:
        node = node[key]
    if value is _DROP:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return doc


_DROP = object()
CAM = ("vehicles", 0, "cameras", 2)
BAD = [
    (("format",), "polarbevdet-rigs", "format: expected 'polarbevdet-rig'"),
    (("name",), "a b", "name: expected a rig name"),
    (("fov",), 50, "fov: unknown field"),
    (("vehicles",), [], "vehicles: expected a list of 1 to 16 vehicles"),
    (("vehicles", 0, "cameras"), [], "vehicles[0].cameras: expected a list of 1 to 32 cameras"),
    (CAM + ("rotation",), [2.0, 0.0, 0.0, 0.0], "vehicles[0].cameras[2].rotation: expected a unit quaternion"),
    (CAM + ("rotation",), [1.0, 0.0, 0.0], "vehicles[0].cameras[2].rotation: expected 4 numbers"),
    (CAM + ("translation",), [1.0, "x", 2.0], "vehicles[0].cameras[2].translation: expected 3 numbers"),
    (CAM + ("intrinsic",), [[-5.0, 0, 1], [0, 5.0, 1], [0, 0, 1]], "vehicles[0].cameras[2].intrinsic: expected a "
                                                                   "pinhole matrix"),
    (CAM + ("intrinsic",), {"fx": 1.0, "fy": 1.0, "cx": 1.0}, "vehicles[0].cameras[2].intrinsic.cy: missing"),
    (CAM + ("intrinsic",), [[1, 0, 1], [0, 1, 1]], "vehicles[0].cameras[2].intrinsic: expected a 3x3 matrix"),
    (CAM + ("image_size",), [1920, 0], "vehicles[0].cameras[2].image_size: expected [width, height]"),
    (CAM + ("image_size",), _DROP, "vehicles[0].cameras[2].image_size: missing"),
    (CAM + ("channel",), "FRONT", "vehicles[0].cameras[2].channel: 'FRONT' is repeated"),
    (CAM + ("channel",), "LIDAR_TOP", "vehicles[0].cameras[2].channel: expected a channel name"),
    (CAM + ("channel",), "../x", "vehicles[0].cameras[2].channel: expected a channel name"),
    (CAM + ("time_offset_us",), 1.5, "vehicles[0].cameras[2].time_offset_us: expected whole microseconds"),
    (CAM + ("lens",), "wide", "vehicles[0].cameras[2].lens: unknown field"),
    (("vehicles", 0, "lidar"), {"translation": [0, 0, 2]}, "vehicles[0].lidar.rotation: missing"),
    (("resolution",), [10, 10], "resolution: expected [width, height]"),
]


@pytest.mark.parametrize("path, value, needle", BAD, ids=[b[2].split(":")[0] + "-" + str(i) for i, b in enumerate(BAD)])
def test_bad_rig_files_are_one_line_errors_naming_file_and_field(path, value, needle, tmp_path):
    bad = tmp_path / "bad_rig.json"
    bad.write_text(json.dumps(_set(_good(), path, value)))
    with pytest.raises(UserError) as info:
        load_rig(str(bad))
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"rig {bad}: ") and needle in msg, msg


def test_rig_file_structure_errors(tmp_path):
    doc = _good()
    two = dict(doc, vehicles=[doc["vehicles"][0], dict(doc["vehicles"][0], name="other",
                                                       cameras=doc["vehicles"][0]["cameras"][:4])])
    cases = {
        "mixed.json": (dict(doc, cameras=[]), "give either 'vehicles'"),
        "channels.json": (two, "vehicles[1] has cameras FRONT, FRONT_LEFT, FRONT_RIGHT, SIDE_LEFT; every vehicle"),
        "syntax.json": ("{", "syntax.json: not valid JSON"),
        "repeated.json": ('{"format": "polarbevdet-rig", "format": "x"}', "repeated"),
    }
    for name, (content, needle) in cases.items():
        path = tmp_path / name
        path.write_text(content if isinstance(content, str) else json.dumps(content))
        with pytest.raises(UserError, match="rig") as info:
            load_rig(str(path))
        assert needle in str(info.value) and "\n" not in str(info.value), (name, str(info.value))
    for spec, needle in (("nope", "not a bundled rig (nuscenes, waymo5, front3) nor a rig file"),
                         (str(tmp_path / "missing.json"), "not a bundled rig"), (str(tmp_path), "not a bundled rig")):
        with pytest.raises(UserError, match=needle.replace("(", r"\(").replace(")", r"\)")):
            load_rig(spec)


def test_rig_option_of_make_synthetic(tmp_path, capsys):
    bad = tmp_path / "r.json"
    bad.write_text(json.dumps(_set(_good(), CAM + ("rotation",), [0.0, 0.0, 0.0, 0.0])))
    assert cli(["make-synthetic", "--out", tmp_path / "o", "--rig", bad, "--tables-only"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: rig {bad}: vehicles[0].cameras[2].rotation: expected a unit quaternion w, x, y, z (its "
                   "norm is 0), got a list of 4"]
    assert not (tmp_path / "o").exists()
    assert cli(["make-synthetic", "--out", tmp_path / "o", "--rig", "waymo6"]) == 2
    assert "not a bundled rig" in capsys.readouterr().err
    small = tmp_path / "small.json"
    small.write_text(json.dumps(_set(_good(), CAM + ("image_size",), [100, 100])))  # 1/19 of the first camera
    with pytest.raises(UserError, match="--resolution .* every camera of rig waymo5 is at least 8 pixels"):
        SyntheticConfig(rig=str(small), resolution=(64, 48)).validated(label=lambda n: "--" + n)
    assert SyntheticConfig(rig=str(small), resolution=(192, 128)).validated().resolution == (192, 128)


def test_a_rig_file_dataroot_keeps_its_rig(tmp_path):
    """A dataroot made from a rig file holds a copy (rig.json) and its definition in synthetic.json, and its README
    regenerates it from that copy."""
    doc = _good()
    src = tmp_path / "my_rig.json"
    src.write_text(json.dumps(doc))
    cfg = SyntheticConfig(rig=str(src), scenes=1, samples_per_scene=2, tables_only=True, workers=0)
    make_synthetic(tmp_path / "root", cfg)
    root = tmp_path / "root"
    copy = load_rig(str(root / "rig.json"))
    assert dataclasses.replace(copy, path=None) == dataclasses.replace(load_rig(str(src)), path=None)
    prov = json.loads((root / "synthetic.json").read_text())
    assert prov["config"]["rig"] == str(src) and prov["rig_definition"] == json.loads(rig_json(copy))
    readme = (root / "README.md").read_text()
    assert "--rig rig.json" in readme and "FRONT, FRONT_LEFT, FRONT_RIGHT, SIDE_LEFT, SIDE_RIGHT" in readme
    sensors = json.loads((root / cfg.version / "sensor.json").read_text())
    assert [s["channel"] for s in sensors] == [*copy.channels, LIDAR_CHANNEL]

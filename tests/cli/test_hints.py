"""Hints that point at the real mistake (one line, exit 2), and empty splits in prepare-data."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import DATA_SAMPLES
from metric_tables import Ann, Frame, Scene, write_dataroot
from polarbevdet.errors import UserError
from polarbevdet_cli.main import main


@pytest.fixture(autouse=True)
def _quiet(monkeypatch):
    monkeypatch.setenv("POLARBEV_PROGRESS", "0")
    monkeypatch.delenv("POLARBEV_DATAROOT", raising=False)


def run(capsys, args) -> tuple[int, str]:
    rc = main([str(a) for a in args])
    return rc, capsys.readouterr().err


def one_line(rc: int, err: str, *needles: str) -> str:
    assert rc == 2 and len(err.strip().splitlines()) == 1 and err.startswith("error: "), (rc, err)
    for n in needles:
        assert n in err, err
    return err


def results_for(tokens, path: Path) -> Path:
    res = {t: [{"sample_token": t, "translation": [1.0, 0.0, 1.0], "size": [2.0, 4.0, 1.5],
                "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [0.0, 0.0], "detection_name": "car",
                "attribute_name": "vehicle.parked", "detection_score": 0.5}] for t in tokens}
    path.write_text(json.dumps({"meta": {"use_camera": True}, "results": res}))
    return path


def test_dataroot_that_is_the_version_folder(tmp_path, capsys):
    version_dir = DATA_SAMPLES / "v1.0-synth"
    for args in (["prepare-data", "--out", tmp_path / "o"], ["prepare-data", "--version", "v1.0-synth", "--out",
                                                              tmp_path / "o"],
                 ["eval", "--results", results_for(["t"], tmp_path / "r.json"), "--split", "synth_val", "--out",
                  tmp_path / "o"]):
        rc, err = run(capsys, [*args, "--dataroot", version_dir])
        one_line(rc, err, "is a version folder itself", f"--dataroot {DATA_SAMPLES}", "--version v1.0-synth")
    assert not (tmp_path / "o").exists()


def test_dataroot_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "root.json"
    f.write_text("{}")
    one_line(*run(capsys, ["prepare-data", "--dataroot", f, "--out", tmp_path / "o"]), "is a file, expected the "
                                                                                         "dataroot folder")


def test_resolution_out_of_range_is_not_a_format_error(tmp_path, capsys):
    err = one_line(*run(capsys, ["make-synthetic", "--out", tmp_path / "s", "--resolution", "100000x100000"]),
                   "must be in [16, 4000]")
    assert "expected WIDTHxHEIGHT" not in err
    one_line(*run(capsys, ["make-synthetic", "--out", tmp_path / "s", "--resolution", "800*450"]), "WIDTHxHEIGHT")


@pytest.mark.parametrize("option,what", [("--results", "results file"), ("--split-file", "split file"),
                                         ("--config", "config file")])
def test_folder_where_a_file_is_expected(option, what, tmp_path, capsys):
    res = tmp_path if option == "--results" else results_for(["t"], tmp_path / "r.json")
    args = ["eval", "--results", res, "--split", "synth_val", "--out", tmp_path / "o"]
    if option != "--results":
        args += [option, tmp_path]
    err = one_line(*run(capsys, args), f"{option} {tmp_path}: is a folder, expected a {what}")
    assert "not found" not in err
    one_line(*run(capsys, ["eval", "--results", tmp_path / "missing.json", "--split", "x", "--out", tmp_path / "o"]),
             "results file not found")


def test_prepare_split_file_that_is_a_folder(tmp_path, capsys):
    one_line(*run(capsys, ["prepare-data", "--split-file", tmp_path, "--out", tmp_path / "o"]),
             "is a folder, expected a split file")


def test_eval_without_dataroot_on_foreign_results(tmp_path, capsys):
    r = tmp_path / "other"
    info = write_dataroot(r, "v1.0-other", [Scene("scene-x", [Frame(boxes=[Ann("vehicle.car", (5.0, 0.0, 1.0))])])])
    res = results_for(info["samples"], tmp_path / "results.json")
    err = one_line(*run(capsys, ["eval", "--results", res, "--split", "synth_val", "--out", tmp_path / "o"]),
                   "not samples of the default dataroot", str(DATA_SAMPLES), "--dataroot")
    assert info["samples"][0] in err and not (tmp_path / "o").exists()
    # with --dataroot given, foreign tokens are violations of that dataroot, one line each (no hint)
    rc, out = run(capsys, ["eval", "--results", res, "--dataroot", DATA_SAMPLES, "--split", "synth_val", "--out",
                           tmp_path / "o"])
    assert rc == 2 and "is not in the sample table of the dataset" in out and "default dataroot" not in out


def test_default_dataroot_accepts_its_own_results(tmp_path, capsys):
    tokens = [s["token"] for s in json.loads((DATA_SAMPLES / "v1.0-synth" / "sample.json").read_text())]
    empty = tmp_path / "b.json"  # empty box lists: the keys are the tokens
    empty.write_text(json.dumps({"meta": {"use_camera": True}, "results": {t: [] for t in tokens}}))
    rc, err = run(capsys, ["eval", "--results", empty, "--split", "synth_val", "--out", tmp_path / "o"])
    assert rc == 0 and "default dataroot" not in err, err


def test_prepare_warns_about_each_empty_split(real_a, tmp_path, capsys):
    rc, err = run(capsys, ["prepare-data", "--dataroot", real_a, "--out", tmp_path / "o"])  # mini_train 1, mini_val 0
    assert rc == 0, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: split 'mini_val' is empty"), err
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["splits"]["mini_val"]["samples"] == 0


def test_prepare_refuses_when_every_split_is_empty(real_a, tmp_path, capsys):
    sf = tmp_path / "splits.json"
    sf.write_text(json.dumps({"none": [], "also_none": []}))
    one_line(*run(capsys, ["prepare-data", "--dataroot", real_a, "--split-file", sf, "--out", tmp_path / "o"]),
             "every requested split is empty (none, also_none)", "nothing written")
    one_line(*run(capsys, ["prepare-data", "--dataroot", real_a, "--splits", "mini_val", "--out", tmp_path / "o"]),
             "every requested split is empty (mini_val)")
    assert not (tmp_path / "o").exists()

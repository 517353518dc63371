"""`polarbev eval` says what it scored and refuses what it would silently mis-read (issue 26, rows 10, 11, 12, 14):
a torn newest checkpoint is one warning line and the scored checkpoint is recorded; --revolve-step 0 and a bare
--revolve-step are refused as revolve-test refuses them; a checkpoint given as --results is named as such; an
empty distance edge is refused."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from conftest import DATA_SAMPLES


@pytest.fixture(scope="module")
def trained(tiny_polar_run):
    return tiny_polar_run


def _eval(capsys, *args):
    from polarbevdet_cli.main import main

    n = torch.get_num_threads()
    code = main(["eval", *args])
    torch.set_num_threads(n)
    cap = capsys.readouterr()
    return code, cap.out, cap.err.strip().splitlines()


def test_a_torn_newest_checkpoint_is_one_warning_and_the_scored_one_is_recorded(trained, data_samples_infos, tmp_path,
                                                                                capsys):
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    newest = run / "checkpoints" / "step_0000004.pt"
    newest.write_bytes(newest.read_bytes()[:1000])  # torn by a full disk or a copy that stopped
    out = tmp_path / "ev"
    code, stdout, err = _eval(capsys, "--checkpoint", str(run), "--infos", str(data_samples_infos), "--split",
                              "synth_val", "--out", str(out), "--no-ema")
    assert code == 0, err
    assert len(err) == 1 and err[0].startswith(f"warning: --checkpoint {run}: skipped step_0000004.pt (") and \
        "using step_0000002.pt (step 2)" in err[0], err
    meta = json.loads((out / "metrics_summary.json").read_text())["meta"]
    assert meta["checkpoint"] == {"path": str(run / "checkpoints" / "step_0000002.pt"), "preset": "tiny-polar",
                                  "step": 2, "weights": "raw"}
    flat = " ".join(stdout.split())
    assert "Checkpoint" in flat and "raw weights)" in flat and "tiny-polar step 2, raw weights" in flat, stdout


@pytest.mark.parametrize("args, expect", [
    (["--revolve", "--revolve-step", "0"], "--revolve-step 0: expected a number of camera slots >= 1"),
    (["--revolve-step", "2"], "--revolve-step needs --revolve"),
    (["--revolve-mode", "slots"], "--revolve-mode needs --revolve"),
    (["--revolve", "--revolve-mode", "twist"], "--revolve-mode twist: expected one of rig, slots"),
])
def test_revolve_options_follow_the_rule_of_revolve_test(trained, data_samples_infos, tmp_path, capsys, args, expect):
    out = tmp_path / "ev"
    code, _, err = _eval(capsys, "--checkpoint", str(trained), "--infos", str(data_samples_infos), "--split",
                         "synth_val", "--out", str(out), "--format-only", *args)
    assert code == 2 and err == [f"error: {expect}"] or (code == 2 and len(err) == 1 and expect in err[0]), err
    assert not out.exists()


def test_revolve_mode_slots_runs_and_differs_from_rig(trained, data_samples_infos, tmp_path, capsys):
    common = ["--checkpoint", str(trained), "--infos", str(data_samples_infos), "--split", "synth_val",
              "--format-only", "--revolve"]
    assert _eval(capsys, *common, "--out", str(tmp_path / "rig"))[0] == 0
    code, stdout, err = _eval(capsys, *common, "--revolve-mode", "slots", "--out", str(tmp_path / "slots"))
    assert code == 0 and "mode slots" in stdout, err
    assert (tmp_path / "rig" / "results_nusc.json").read_text() != (tmp_path / "slots" / "results_nusc.json").read_text()


def test_a_checkpoint_given_as_results_is_named(trained, tmp_path, capsys):
    code, _, err = _eval(capsys, "--results", str(trained / "checkpoints" / "step_0000004.pt"), "--split", "synth_val",
                         "--out", str(tmp_path / "ev"))
    assert code == 2 and len(err) == 1 and "not a results JSON file (looks like a PyTorch checkpoint" in err[0], err
    assert "--checkpoint" in err[0] and "bda_rot_deg" not in err[0]


@pytest.mark.parametrize("text", ["0,,10", "0,10,", ",0,10", "0, ,10"])
def test_an_empty_distance_edge_is_refused(text):
    from polarbevdet.analysis.bins import parse_bins
    from polarbevdet.errors import UserError
    from polarbevdet.eval.distance import parse_distance_bins

    with pytest.raises(UserError, match="empty edge"):
        parse_distance_bins(text)
    with pytest.raises(UserError, match=r"--bins .*empty edge"):
        parse_bins(text)
    assert parse_distance_bins("0, 10 ,20") == [0.0, 10.0, 20.0]  # spaces around an edge are fine


def test_an_empty_bins_edge_is_one_line_in_the_commands(capsys):
    from polarbevdet_cli.main import main

    for args in (["grid-density", "--bins", "0,,10", "--out", "/tmp/never-written-gd"],
                 ["eval", "--results", str(DATA_SAMPLES / "README.md"), "--split", "synth_val", "--distance-bins",
                  "0,,10", "--out", "/tmp/never-written-ev"]):
        code = main(args)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and "empty edge" in err[0], (args, err)


@pytest.mark.parametrize("size", [(0.0, 4.0, 4.0), (2.0, -1.0, 1.5), (2.0, 4.0, 0.0)])  # (NaN: the table schema)
def test_a_ground_truth_box_of_size_zero_is_one_line_naming_its_token(tmp_path, capsys, size):
    """Issue 24 (5): the devkit refuses it ("sample_annotation sizes must be >0"); we scored NDS 0 with exit 0."""
    from metric_tables import Ann, Frame, Scene, write_dataroot
    from polarbevdet_cli.main import main

    frames = [Frame(boxes=[Ann("vehicle.car", (5.0, 0.0, 1.0), attribute="vehicle.parked"),
                           Ann("vehicle.car", (15.0, 0.0, 1.0), size=size, attribute="vehicle.parked")])]
    info = write_dataroot(tmp_path / "root", "v1.0-x", [Scene("scene-x", frames)], splits={"one": ["scene-x"]})
    token = info["samples"][0]
    bad = [a for a in json.loads((tmp_path / "root" / "v1.0-x" / "sample_annotation.json").read_text())
           if a["translation"][0] == 15.0][0]["token"]
    res = tmp_path / "results.json"
    res.write_text(json.dumps({"meta": {"use_camera": True}, "results": {token: []}}))
    code = main(["eval", "--results", str(res), "--dataroot", str(tmp_path / "root"), "--split", "one",
                 "--out", str(tmp_path / "ev")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and f"sample_annotation {bad}: size" in err[0] and "> 0" in err[0], err
    assert not (tmp_path / "ev").exists()


def test_a_split_file_split_scores_without_passing_the_file_again(trained, tmp_path, capsys):
    """Issue 24 (5): prepare-data --split-file F, then eval --checkpoint --split S without F: the info file's own
    scene list is scored, and the report says so."""
    from polarbevdet_cli.main import main

    split_file = tmp_path / "mine.json"
    split_file.write_text(json.dumps({"mine": ["synth-0002"]}))
    infos = tmp_path / "infos"
    assert main(["prepare-data", "--split-file", str(split_file), "--out", str(infos)]) == 0
    code, stdout, err = _eval(capsys, "--checkpoint", str(trained), "--infos", str(infos), "--split", "mine",
                              "--out", str(tmp_path / "ev"))
    assert code == 0, err
    assert "scored the 1 scene(s) its info file recorded" in stdout, stdout
    again, _, err2 = _eval(capsys, "--checkpoint", str(trained), "--infos", str(infos), "--split", "mine",
                           "--split-file", str(split_file), "--out", str(tmp_path / "ev2"))
    assert again == 0, err2
    a = json.loads((tmp_path / "ev" / "metrics_summary.json").read_text())
    b = json.loads((tmp_path / "ev2" / "metrics_summary.json").read_text())
    a.pop("eval_time"), b.pop("eval_time")
    assert a == b

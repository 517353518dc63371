"""`polarbev eval --checkpoint`: inference from a trained checkpoint, results_nusc.json, the same metric."""

from __future__ import annotations

import json

import pytest


@pytest.fixture(scope="module")
def trained_run(tiny_polar_run):
    return tiny_polar_run


def _eval(capsys, *args):
    from polarbevdet_cli.main import main

    code = main(["eval", *args])
    cap = capsys.readouterr()
    return code, cap.out, cap.err.strip().splitlines()


def test_checkpoint_eval_equals_results_eval_of_its_own_file(trained_run, data_samples_infos, tmp_path, capsys):
    from polarbevdet.eval.results import parse_results_json

    out = tmp_path / "ev"
    code, stdout, err = _eval(capsys, "--checkpoint", str(trained_run), "--infos", str(data_samples_infos),
                              "--split", "synth_val", "--out", str(out), "--distance-bins", "0,20,40")
    assert code == 0, err
    assert "samples/s" in stdout and "EMA weights" in stdout
    names = sorted(p.name for p in out.iterdir())
    assert names == [".polarbev-output.json", "distance_breakdown.csv", "metrics_summary.json", "per_class.csv",
                     "results_nusc.json"]
    doc = parse_results_json(out / "results_nusc.json")
    from polarbevdet.data.infofiles.infos import load_infos

    assert set(doc["results"]) == set(load_infos(data_samples_infos / "infos_val.npz").tokens)
    assert doc["meta"]["use_camera"] is True and all(len(b) <= 500 for b in doc["results"].values())

    again = tmp_path / "ev2"
    code, _, err = _eval(capsys, "--results", str(out / "results_nusc.json"), "--split", "synth_val", "--out",
                         str(again), "--distance-bins", "0,20,40")
    assert code == 0, err
    a = json.loads((out / "metrics_summary.json").read_text())
    b = json.loads((again / "metrics_summary.json").read_text())
    a.pop("eval_time"), b.pop("eval_time")
    source = a["meta"].pop("checkpoint")  # eval --checkpoint records which weights it scored
    assert source == {"path": str(trained_run / "checkpoints" / "step_0000004.pt"), "preset": "tiny-polar", "step": 4,
                      "weights": "ema"}
    assert "checkpoint" not in b["meta"]
    assert a == b
    assert (out / "distance_breakdown.csv").read_text() == (again / "distance_breakdown.csv").read_text()


def test_raw_weights_format_only_and_revolve(trained_run, data_samples_infos, tmp_path, capsys):
    ema, raw = tmp_path / "ema", tmp_path / "raw"
    common = ["--checkpoint", str(trained_run / "checkpoints" / "step_0000004.pt"), "--infos",
              str(data_samples_infos), "--split", "synth_val", "--format-only"]
    assert _eval(capsys, *common, "--out", str(ema))[0] == 0
    assert _eval(capsys, *common, "--out", str(raw), "--no-ema")[0] == 0
    assert sorted(p.name for p in ema.iterdir()) == [".polarbev-output.json", "results_nusc.json"]
    assert (ema / "results_nusc.json").read_text() != (raw / "results_nusc.json").read_text()
    rev = tmp_path / "rev"
    code, stdout, err = _eval(capsys, *common, "--out", str(rev), "--revolve")
    assert code == 0 and "revolved by 1 slot" in stdout, err
    assert (rev / "results_nusc.json").read_text() != (ema / "results_nusc.json").read_text()


@pytest.mark.parametrize("case, expect", [
    (["--checkpoint", "{tmp}/missing.pt"], "checkpoint not found"),
    (["--checkpoint", "{tmp}/corrupt.pt"], "not a readable polarbevdet checkpoint"),
    (["--checkpoint", "{run}", "--results", "{tmp}/r.json"], "give one source of detections"),
    (["--results", "{tmp}/r.json", "--no-ema"], "--no-ema needs --checkpoint"),
    (["--checkpoint", "{run}", "--infos", "{tmp}/noinfos"], "--infos"),
    (["--checkpoint", "{run}", "--split", "mini_val"], "no info file for split 'mini_val'"),
    (["--checkpoint", "{run}", "--batch-size", "0"], "--batch-size 0"),
])
def test_bad_input_is_one_line_and_writes_nothing(trained_run, data_samples_infos, tmp_path, capsys, case, expect):
    (tmp_path / "corrupt.pt").write_bytes(b"PK\x03\x04 truncated")
    (tmp_path / "r.json").write_text('{"meta": {}, "results": {}}')
    args = [a.format(tmp=tmp_path, run=trained_run) for a in case]
    if "--infos" not in args and "--checkpoint" in args:
        args += ["--infos", str(data_samples_infos)]
    if "--split" not in args:
        args += ["--split", "synth_val"]
    out = tmp_path / "out"
    code, _, err = _eval(capsys, *args, "--out", str(out))
    assert code == 2 and len(err) == 1 and expect in err[0], err
    assert not out.exists()

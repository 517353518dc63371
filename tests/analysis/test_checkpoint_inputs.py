"""Checkpoints as inputs of the analysis commands, on data_samples with a tiny polar checkpoint (3 steps):

- `distance-breakdown --checkpoint NAME=C`: inference into --out/predictions/NAME/, and its CSV equals
  `polarbev eval --checkpoint C --distance-bins` number for number (and a `--results` of the same file);
- `visualize --checkpoint C`: inference of the drawn key frames only, then the very drawing `--results` of
  that file gives;
- bad input: one line, exit 2, nothing written."""

from __future__ import annotations

import json

import pandas as pd
import pytest
import torch

from conftest import DATA_SAMPLES
from polarbevdet.data.infofiles.infos import load_infos
from polarbevdet_cli.main import main
from tiny_checkpoints import tiny_checkpoint

BINS = "0,10,20,30,40,50,inf"


@pytest.fixture(autouse=True)
def _quiet(monkeypatch):
    monkeypatch.setenv("POLARBEV_PROGRESS", "0")
    monkeypatch.setenv("COLUMNS", "160")
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def ckpt(data_samples_infos, tmp_path_factory):
    return tiny_checkpoint(preset="tiny-polar", infos=data_samples_infos,
                           work=tmp_path_factory.mktemp("analysis_ckpt"), steps=3)


def split_args(infos) -> list[str]:
    return ["--infos", str(infos), "--dataroot", str(DATA_SAMPLES), "--split", "synth_val", "--batch-size", "2"]


def read(path):
    return pd.read_csv(path, keep_default_na=False)


def test_distance_breakdown_of_a_checkpoint_equals_eval_distance_bins(ckpt, data_samples_infos, tmp_path, capsys):
    ev = tmp_path / "eval"
    assert main(["eval", "--checkpoint", str(ckpt), *split_args(data_samples_infos), "--distance-bins", BINS,
                 "--out", str(ev)]) == 0
    out = tmp_path / "bd"
    assert main(["distance-breakdown", "--results", f"file={ev / 'results_nusc.json'}", "--checkpoint", f"p={ckpt}",
                 *split_args(data_samples_infos), "--bins", BINS, "--out", str(out)]) == 0
    assert "AP by ego distance" in capsys.readouterr().out
    made = out / "predictions" / "p" / "results_nusc.json"
    assert made.read_bytes() == (ev / "results_nusc.json").read_bytes()  # the same inference
    ours, theirs = read(out / "distance_breakdown.csv"), read(ev / "distance_breakdown.csv")
    assert list(ours["name"].unique()) == ["file", "p"]
    for name in ("file", "p"):
        mine = ours[ours["name"] == name].reset_index(drop=True)
        assert len(mine) == len(theirs) > 0
        assert (mine["class"] == theirs["class"].replace("mAP", "all")).all()
        for col in ("lo", "hi", "ap", "n_gt"):  # the same text: the same float64 numbers
            assert mine[col].astype(str).tolist() == theirs[col].astype(str).tolist(), (name, col)
    assert sorted(p.name for p in out.iterdir()) == [".polarbev-output.json", "distance_breakdown.csv",
                                                      "distance_breakdown.png", "predictions"]


@pytest.mark.parametrize("case,needle", [
    ("no_infos", "--checkpoint needs --infos"),
    ("infos_only", "--infos needs --checkpoint"),
    ("malformed", "expected NAME=PATH"),
    ("missing", "not found"),
    ("clash", "given twice"),
    ("corrupt", "not a readable polarbevdet checkpoint"),
    ("split", "no info file for split"),
])
def test_distance_breakdown_bad_checkpoint_input(ckpt, data_samples_infos, tmp_path, capsys, case, needle):
    bad = tmp_path / "bad.pt"
    bad.write_text("{}")
    res = tmp_path / "r.json"
    res.write_text(json.dumps({"meta": {"use_camera": True}, "results": {}}))
    infos = ["--infos", str(data_samples_infos)]
    args = {
        "no_infos": ["--checkpoint", f"p={ckpt}"],
        "infos_only": ["--results", f"r={res}", *infos],
        "malformed": ["--checkpoint", str(ckpt), *infos],
        "missing": ["--checkpoint", f"p={tmp_path / 'nope'}", *infos],
        "clash": ["--results", f"p={res}", "--checkpoint", f"p={ckpt}", *infos],
        "corrupt": ["--checkpoint", f"p={ckpt}", "--checkpoint", f"q={bad}", *infos],
        "split": ["--checkpoint", f"p={ckpt}", *infos],
    }[case]
    split = "synth_nope" if case == "split" else "synth_val"
    code = main(["distance-breakdown", *args, "--dataroot", str(DATA_SAMPLES), "--split", split,
                 "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err
    assert not (tmp_path / "out").exists()


def test_visualize_a_checkpoint_draws_what_its_results_draw(ckpt, data_samples_infos, tmp_path, capsys):
    records = list(load_infos(data_samples_infos / "infos_val.npz"))
    token = records[2].token
    a, b = tmp_path / "from_ckpt", tmp_path / "from_results"
    common = ["--dataroot", str(DATA_SAMPLES), "--sample", token, "--score-thr", "0.05"]
    assert main(["visualize", *common, "--checkpoint", str(ckpt), "--batch-size", "1", "--out", str(a)]) == 0
    results = json.loads((a / "results_nusc.json").read_text())["results"]
    assert list(results) == [token]  # the drawn key frame only
    drawn = read(a / "samples.csv")
    assert drawn["n_pred"].tolist() == [sum(r["detection_score"] >= 0.05 for r in results[token])]
    assert drawn["n_pred"].tolist()[0] > 0  # something to compare
    assert main(["visualize", *common, "--results", str(a / "results_nusc.json"), "--out", str(b)]) == 0
    assert read(b / "samples.csv").equals(drawn)
    png = drawn["png"].tolist()[0]
    assert (a / png).read_bytes() == (b / png).read_bytes()
    capsys.readouterr()


@pytest.mark.parametrize("case,needle", [
    ("both", "give one source of predictions"),
    ("missing", "checkpoint not found"),
    ("corrupt", "not a readable polarbevdet checkpoint"),
    ("batch", "--batch-size 0"),
])
def test_visualize_bad_checkpoint_input(ckpt, data_samples_infos, tmp_path, capsys, case, needle):
    bad = tmp_path / "bad.pt"
    bad.write_text("{}")
    res = tmp_path / "r.json"
    res.write_text("{}")
    args = {"both": ["--checkpoint", str(ckpt), "--results", str(res)],
            "missing": ["--checkpoint", str(tmp_path / "nope.pt")],
            "corrupt": ["--checkpoint", str(bad)],
            "batch": ["--checkpoint", str(ckpt), "--batch-size", "0"]}[case]
    token = load_infos(data_samples_infos / "infos_val.npz")[0].token
    code = main(["visualize", "--dataroot", str(DATA_SAMPLES), "--sample", token, *args, "--out",
                 str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err
    assert not (tmp_path / "out").exists()

"""The output-folder policy through every command that writes one (prepare-data, eval, make-synthetic).

- a rerun into the same --out with other options leaves no file of the earlier run;
- a folder polarbev did not write is refused (exit 2, one line) and left untouched;
- a bad --out is refused before any slow work (the tables are never opened);
- Ctrl-C (or a failure) while the files are written leaves the earlier output intact.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pytest

from metric_tables import Ann, Frame, Scene, write_dataroot
from polarbevdet.data.nuscenes.tables import NuScenesTables
from polarbevdet.utils.outdir import MARKER
from polarbevdet_cli.main import main

V = "v1.0-out-test"


@pytest.fixture(autouse=True)
def _quiet(monkeypatch):
    monkeypatch.setenv("POLARBEV_PROGRESS", "0")
    monkeypatch.setenv("COLUMNS", "120")


@pytest.fixture(scope="module")
def evalroot(tmp_path_factory):
    """A two-scene dataroot and a results file for it (for `eval`)."""
    r = tmp_path_factory.mktemp("evalroot")
    frames = [Frame(boxes=[Ann("vehicle.car", (5.0, 0.0, 1.0), attribute="vehicle.parked"),
                           Ann("vehicle.car", (25.0, 3.0, 1.0), attribute="vehicle.parked")])]
    info = write_dataroot(r, V, [Scene("scene-x", frames), Scene("scene-y", frames)],
                          splits={"both": ["scene-x", "scene-y"]})
    res = {t: [{"sample_token": t, "translation": [5.2, 0.0, 1.0], "size": [2.0, 4.0, 1.5],
                "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [0.0, 0.0], "detection_name": "car",
                "attribute_name": "vehicle.parked", "detection_score": 0.8}] for t in info["samples"]}
    path = r / "results.json"
    path.write_text(json.dumps({"meta": {"use_camera": True}, "results": res}))
    return r, path


def eval_args(evalroot, out, *extra) -> list[str]:
    r, res = evalroot
    return ["eval", "--results", str(res), "--dataroot", str(r), "--version", V, "--split", "both",
            "--out", str(out), *extra]


def synth_args(out, *extra) -> list[str]:
    return ["make-synthetic", "--out", str(out), "--tables-only", "--scenes", "2", "--samples-per-scene", "2",
            "--objects-per-scene", "4", "--workers", "0", *extra]


def names(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())


def digest(folder: Path) -> dict[str, str]:
    return {n: hashlib.sha256((folder / n).read_bytes()).hexdigest() for n in names(folder)}


def run(capsys, args) -> tuple[int, str]:
    rc = main(args)
    return rc, capsys.readouterr().err


def assert_one_line_error(rc: int, err: str, *needles: str) -> None:
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: ") and "Traceback" not in err, err
    for n in needles:
        assert n in err, err


# -- reruns leave no stale files --------------------------------------------------------------------------
def test_eval_rerun_without_distance_bins_drops_the_old_breakdown(evalroot, tmp_path, capsys):
    out = tmp_path / "report"
    assert run(capsys, eval_args(evalroot, out, "--distance-bins", "0,10,20"))[0] == 0
    assert "distance_breakdown.csv" in names(out)
    assert run(capsys, eval_args(evalroot, out))[0] == 0
    assert names(out) == [MARKER, "metrics_summary.json", "per_class.csv"]
    assert json.loads((out / MARKER).read_text())["command"] == "eval"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]


def test_prepare_rerun_on_another_dataroot_drops_the_old_infos(real_a, real_b, tmp_path, capsys):
    out = tmp_path / "infos"
    assert run(capsys, ["prepare-data", "--dataroot", str(real_a), "--out", str(out)])[0] == 0
    assert "infos_mini_train.npz" in names(out)
    assert run(capsys, ["prepare-data", "--dataroot", str(real_b), "--out", str(out)])[0] == 0
    summary = json.loads((out / "summary.json").read_text())
    assert names(out) == sorted([MARKER, "summary.json"] + [f"infos_{s}.npz" for s in summary["splits"]])
    assert "infos_mini_train.npz" not in names(out)
    marker = json.loads((out / MARKER).read_text())
    assert marker["command"] == "prepare-data" and sorted(marker["files"]) == sorted(set(names(out)) - {MARKER})


def test_make_synthetic_rerun_with_another_version_drops_the_old_tables(tmp_path, capsys):
    out = tmp_path / "synth"
    assert run(capsys, synth_args(out, "--version", "v1.0-a"))[0] == 0
    assert run(capsys, synth_args(out, "--version", "v1.0-b"))[0] == 0
    assert not (out / "v1.0-a").exists() and (out / "v1.0-b" / "sample.json").is_file()
    assert not (out / MARKER).exists()  # a dataroot's marker is its own (deterministic) synthetic.json


def test_make_synthetic_into_the_current_empty_folder(tmp_path, monkeypatch, capsys):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    assert run(capsys, synth_args("."))[0] == 0
    assert (work / "synthetic.json").is_file() and Path.cwd().samefile(work)
    assert run(capsys, synth_args(".", "--version", "v1.0-b"))[0] == 0  # replaced in place: the shell's folder lives
    assert Path.cwd().samefile(work) and (work / "v1.0-b").is_dir() and not (work / "v1.0-synth").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["work"]


# -- foreign folders ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("command", ["prepare-data", "eval", "make-synthetic"])
def test_foreign_folder_is_refused_untouched(command, evalroot, real_a, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("years of work")
    args = {"prepare-data": ["prepare-data", "--dataroot", str(real_a), "--out", str(out)],
            "eval": eval_args(evalroot, out), "make-synthetic": synth_args(out)}[command]
    rc, err = run(capsys, args)
    assert_one_line_error(rc, err, f"--out {out}", "not written by polarbev")
    assert names(out) == ["thesis.tex"] and (out / "thesis.tex").read_text() == "years of work"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


def test_eval_refuses_an_output_folder_that_holds_its_results(evalroot, tmp_path, capsys):
    out = tmp_path / "report"
    assert run(capsys, eval_args(evalroot, out))[0] == 0
    (out / "results.json").write_text(evalroot[1].read_text())  # e.g. a demo wrote it there
    r, _ = evalroot
    rc, err = run(capsys, ["eval", "--results", str(out / "results.json"), "--dataroot", str(r), "--version", V,
                           "--split", "both", "--out", str(out)])
    assert_one_line_error(rc, err, "holds the input")
    assert (out / "results.json").is_file()


# -- bad --out fails before the slow work -------------------------------------------------------------------
@pytest.fixture()
def no_slow_work(monkeypatch):
    """Opening the tables or generating anything fails the test: a bad --out must be refused before."""
    import polarbevdet.synthetic.generate as gen

    def boom(*a, **k):
        raise AssertionError("slow work started before --out was checked")

    monkeypatch.setattr(NuScenesTables, "__init__", boom)
    monkeypatch.setattr(gen, "_generate", boom)


def bad_outs(tmp_path: Path) -> dict[str, tuple[str, str]]:
    f = tmp_path / "afile"
    f.write_text("x")
    return {"under a file": (str(f / "sub"), f"{f} is a file, not a folder"),
            "a file": (str(f), "exists and is not a folder"),
            "empty": ("", "--out: expected a folder path, got an empty string")}


@pytest.mark.parametrize("case", ["under a file", "a file", "empty", "not writable"])
@pytest.mark.parametrize("command", ["prepare-data", "eval", "make-synthetic"])
def test_bad_out_is_refused_before_any_slow_work(command, case, evalroot, real_a, tmp_path, monkeypatch, capsys,
                                                 no_slow_work):
    if case == "not writable":
        locked = tmp_path / "locked"
        locked.mkdir()
        real_access = os.access
        monkeypatch.setattr(os, "access", lambda p, m: False if Path(p) == locked else real_access(p, m))
        out, needle = str(locked / "new"), f"cannot write in {locked}"
    else:
        out, needle = bad_outs(tmp_path)[case]
    args = {"prepare-data": ["prepare-data", "--dataroot", str(real_a), "--out", out],
            "eval": eval_args(evalroot, out), "make-synthetic": synth_args(out)}[command]
    rc, err = run(capsys, args)
    assert_one_line_error(rc, err, needle)
    assert (tmp_path / "afile").read_text() == "x" if (tmp_path / "afile").exists() else True


# -- interrupted or failed writes keep the earlier output -----------------------------------------------------
def test_prepare_interrupted_while_writing_keeps_the_old_output(real_a, tmp_path, monkeypatch, capsys):
    import polarbevdet.data.infofiles.prepare as prep

    out = tmp_path / "infos"
    assert run(capsys, ["prepare-data", "--dataroot", str(real_a), "--out", str(out)])[0] == 0
    before = digest(out)
    real_finish = prep.InfoWriter.finish
    calls = []

    def finish_then_ctrl_c(self, *a, **k):  # an info file is complete in the staging folder
        real_finish(self, *a, **k)
        calls.append(1)
        raise KeyboardInterrupt

    monkeypatch.setattr(prep.InfoWriter, "finish", finish_then_ctrl_c)
    rc, err = run(capsys, ["prepare-data", "--dataroot", str(real_a), "--splits", "mini_train", "--out", str(out)])
    assert calls and rc == 130 and err.strip() == "interrupted"
    assert digest(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["infos"]


def test_eval_interrupted_while_writing_keeps_the_old_output(evalroot, tmp_path, monkeypatch, capsys):
    import polarbevdet.eval.report as report

    out = tmp_path / "report"
    assert run(capsys, eval_args(evalroot, out, "--distance-bins", "0,10,20"))[0] == 0
    before = digest(out)
    real_write = report.write_report

    def write_then_ctrl_c(result, out_dir):
        real_write(result, out_dir)
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "write_report", write_then_ctrl_c)
    rc, err = run(capsys, eval_args(evalroot, out))
    assert rc == 130 and err.strip() == "interrupted"
    assert digest(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["report"]

"""Training that evaluates itself (issue 23): `--eval-infos/--eval-split/--eval-every` score the EMA weights at
checkpoints exactly as `eval --checkpoint` does, log them, keep best.pt, change no weight, survive --resume; and
`--max-minutes` alone sizes the run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
import torch

from conftest import DATA_SAMPLES, FAST_TRAIN_SET, REPO

STEPS = 6


def _args(infos, run_dir, *extra):
    sets = [a for item in FAST_TRAIN_SET for a in ("--set", item)]
    return ["train", "--preset", "tiny-polar", "--infos", str(infos), "--dataroot", str(DATA_SAMPLES), "--run-dir",
            str(run_dir), "--max-steps", str(STEPS), "--batch-size", "2", *sets, *extra]


def _eval_args(infos):
    return ["--eval-infos", str(infos), "--eval-split", "synth_val", "--eval-every", "2"]


@pytest.fixture
def threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def _weights(run_dir, step=STEPS):
    return torch.load(run_dir / "checkpoints" / f"step_{step:07d}.pt", weights_only=True)


def _evals(run_dir):
    return [r for r in map(json.loads, (run_dir / "metrics.jsonl").read_text().splitlines()) if "eval/NDS" in r]


def test_evaluations_are_logged_kept_and_change_no_weight(data_samples_infos, tmp_path, threads, capsys):
    from polarbevdet_cli.main import main

    with_eval, without = tmp_path / "with", tmp_path / "without"
    assert main(_args(data_samples_infos, with_eval, *_eval_args(data_samples_infos))) == 0
    assert main(_args(data_samples_infos, without)) == 0
    a, b = _weights(with_eval), _weights(without)
    for key in ("model", "ema"):
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key]), key  # evaluation changes nothing
    evals = _evals(with_eval)
    assert [r["step"] for r in evals] == [2, 4, 6]
    assert all(0.0 <= r["eval/NDS"] <= 1.0 and "eval/AP/car" in r and "eval/mATE" in r for r in evals)
    # the numbers are those of eval --checkpoint on the same checkpoint
    out = tmp_path / "ev"
    assert main(["eval", "--checkpoint", str(with_eval / "checkpoints" / "step_0000006.pt"), "--infos",
                 str(data_samples_infos), "--split", "synth_val", "--out", str(out)]) == 0
    summary = json.loads((out / "metrics_summary.json").read_text())
    assert evals[-1]["eval/NDS"] == summary["nd_score"] and evals[-1]["eval/mAP"] == summary["mean_ap"]
    assert (with_eval / "eval" / "step_0000004" / "metrics_summary.json").is_file()
    assert not (with_eval / "eval" / "step_0000004" / "results_nusc.json").exists()
    best = json.loads((with_eval / "best.json").read_text())
    assert best["NDS"] == max(r["eval/NDS"] for r in evals)
    kept = torch.load(with_eval / "best.pt", weights_only=True)
    assert kept["step"] == best["step"]
    assert json.loads((with_eval / "config.json").read_text())["eval"]["split"] == "synth_val"
    err = capsys.readouterr().err
    assert "eval at step 6: NDS" in err


def test_evaluation_survives_a_kill_and_resume_bitwise(data_samples_infos, tmp_path, threads):
    from polarbevdet_cli.main import main

    ref, killed = tmp_path / "ref", tmp_path / "killed"
    assert main(_args(data_samples_infos, ref, *_eval_args(data_samples_infos))) == 0
    env = dict(os.environ, POLARBEV_PROGRESS="0")
    proc = subprocess.Popen([sys.executable, "-m", "polarbevdet_cli.main",
                             *_args(data_samples_infos, killed, *_eval_args(data_samples_infos))],
                            env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (killed / "eval" / "step_0000002").is_dir() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    time.sleep(0.3)
    proc.kill()
    proc.wait()
    assert main(["train", "--run-dir", str(killed), "--resume"]) == 0  # the run's own evaluation settings
    a, b = _weights(ref), _weights(killed)
    for key in ("model", "ema"):
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key]), key
    assert [r["step"] for r in _evals(killed)] == [2, 4, 6]
    assert [r["eval/NDS"] for r in _evals(killed)] == [r["eval/NDS"] for r in _evals(ref)]
    assert json.loads((killed / "best.json").read_text())["step"] == json.loads((ref / "best.json").read_text())["step"]


def test_eval_options_are_checked_before_anything_is_written(data_samples_infos, tmp_path, capsys):
    from polarbevdet_cli.main import main

    cases = [(["--eval-split", "synth_val"], "--eval-split needs --eval-infos"),
             (["--eval-infos", str(data_samples_infos)], "--eval-infos needs --eval-split"),
             ([*_eval_args(data_samples_infos)[:4], "--eval-every", "3"], "multiple of train.checkpoint_every=2"),
             (["--eval-infos", str(data_samples_infos), "--eval-split", "mini_val"], "no info file for split")]
    for extra, expect in cases:
        run_dir = tmp_path / "run"
        assert main(_args(data_samples_infos, run_dir, *extra)) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expect in err[0], (extra, err)
        assert not run_dir.exists()


def test_max_minutes_alone_sizes_the_run_to_end_inside_it(data_samples_infos, tmp_path, threads, capsys):
    from polarbevdet_cli.main import main

    run_dir = tmp_path / "run"
    sets = [a for item in FAST_TRAIN_SET for a in ("--set", item)]
    assert main(["train", "--preset", "tiny-polar", "--infos", str(data_samples_infos), "--dataroot",
                 str(DATA_SAMPLES), "--run-dir", str(run_dir), "--batch-size", "2", "--max-minutes", "0.25",
                 *sets]) == 0
    err = capsys.readouterr().err
    assert "timing run" in err and "steps long" in err, err
    doc = json.loads((run_dir / "config.json").read_text())
    summary = json.loads((run_dir / "summary.json").read_text())
    steps = doc["train"]["max_steps"]
    assert steps >= 12 and summary["total_steps"] == steps
    assert summary["stopped"] in ("completed", "max_minutes")
    assert summary["elapsed_s"] <= 0.25 * 60 * 1.5  # the sizing aims at 95 % of the budget
    assert not list(tmp_path.glob(".run.probe.tmp"))  # the timing run is gone
    lrs = [json.loads(x)["lr"] for x in (run_dir / "metrics.jsonl").read_text().splitlines() if '"lr"' in x]
    if summary["stopped"] == "completed":
        assert lrs[-1] < lrs[len(lrs) // 2]  # the tail of the schedule was reached

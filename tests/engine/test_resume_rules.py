"""`--resume` never changes a run silently (issue 26, rows 1, 2, 3, 7, 9) and `--init-from` starts a new run from
other weights: the pretrained file on a resume without a checkpoint, the run's data, its stored length, the
scaled warm-up, the restart message, the whole-run minute budget."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from conftest import DATA_SAMPLES, FAST_TRAIN_SET, REPO


def _sets(*extra):
    return [a for item in (*FAST_TRAIN_SET, *extra) for a in ("--set", item)]


@pytest.fixture
def run(capsys):
    from polarbevdet_cli.main import main

    n = torch.get_num_threads()

    def _run(*args):
        code = main(list(args))
        cap = capsys.readouterr()
        return code, cap.err.strip().splitlines()

    yield _run
    torch.set_num_threads(n)


def _train(infos, run_dir, *extra, preset="tiny-polar"):
    return ["train", "--preset", preset, "--infos", str(infos), "--dataroot", str(DATA_SAMPLES), "--run-dir",
            str(run_dir), "--batch-size", "2", *extra]


def _weights(run_dir, step):
    return torch.load(run_dir / "checkpoints" / f"step_{step:07d}.pt", weights_only=True)


def _equal(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def resnet18_file(tmp_path_factory):
    """A torchvision-format resnet18 state dict (random, seeded): the 'ImageNet file' of these tests."""
    from polarbevdet.model.image_encoder import ResNetEncoder

    torch.manual_seed(123)
    path = tmp_path_factory.mktemp("pretrained") / "resnet18.pth"
    torch.save(ResNetEncoder(arch="resnet18").state_dict(), path)
    return path


def test_resume_without_a_checkpoint_loads_the_pretrained_weights_as_a_fresh_start(run, data_samples_infos,
                                                                                    tmp_path, resnet18_file):
    """Row 1: the run was killed before its first checkpoint; --resume must not train from random weights."""
    sets = _sets("image_encoder.arch=resnet18", "image_encoder.stem=conv7",
                 f"image_encoder.pretrained={resnet18_file}", "train.checkpoint_every=100")
    fresh, killed = tmp_path / "fresh", tmp_path / "killed"
    assert run(*_train(data_samples_infos, fresh, "--max-steps", "2", *sets))[0] == 0
    assert run(*_train(data_samples_infos, killed, "--max-steps", "2", *sets))[0] == 0
    for p in (killed / "checkpoints").iterdir():  # as if killed after step 2's log line, before any checkpoint
        p.unlink()
    code, err = run("train", "--run-dir", str(killed), "--resume")
    assert code == 0, err
    assert any("no checkpoint" in line and "restarts from step 0" in line for line in err), err
    assert _equal(_weights(fresh, 2)["model"], _weights(killed, 2)["model"])  # the pretrained file was loaded
    steps = [json.loads(x)["step"] for x in (killed / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2]  # row 7: the killed session's lines are not kept beside the restart's


def test_a_first_start_that_fails_leaves_no_run_dir(run, data_samples_infos, tmp_path):
    """Row 5 (and row 1's first start): a missing or garbage pretrained file is one line before anything is written,
    so the retry is not refused with 'pass --resume'."""
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    for bad, expect in ((tmp_path / "missing.pth", "not found"), (garbage, "not a readable torch checkpoint")):
        run_dir = tmp_path / f"run-{bad.stem}"
        code, err = run(*_train(data_samples_infos, run_dir, "--max-steps", "1",
                                *_sets("image_encoder.arch=resnet18", "image_encoder.stem=conv7",
                                       f"image_encoder.pretrained={bad}")))
        assert code == 2 and len(err) == 1 and expect in err[0], err
        assert not run_dir.exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    code, err = run(*_train(data_samples_infos, empty, "--batch-size", "13", *_sets()))
    assert code == 2 and len(err) == 1 and "--batch-size 13" in err[0] and "12 sample(s)" in err[0], err
    assert empty.is_dir() and not any(empty.iterdir())  # an empty folder given stays, empty


def test_a_run_dir_that_never_reached_step_1_is_not_a_run(run, data_samples_infos, tmp_path):
    run_dir = tmp_path / "run"
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps({"preset": "tiny-polar", "model": {}, "train": {}}))
    code, err = run(*_train(data_samples_infos, run_dir, "--max-steps", "1", *_sets()))
    assert code == 0, err
    assert json.loads((run_dir / "config.json").read_text())["total_steps"] == 1


def test_resume_refuses_other_data_and_an_info_file_of_another_split(run, data_samples_infos, tmp_path):
    """Row 2: --split is never ignored; a resume on another split or other samples is refused, naming it."""
    run_dir = tmp_path / "run"
    assert run(*_train(data_samples_infos, run_dir, "--max-steps", "2", *_sets()))[0] == 0
    code, err = run("train", "--run-dir", str(run_dir), "--resume", "--infos", str(data_samples_infos),
                    "--split", "val", "--max-steps", "4")
    assert code == 2 and len(err) == 1 and "split 'train'" in err[0] and "split 'val'" in err[0], err
    code, err = run(*_train(data_samples_infos / "infos_val.npz", tmp_path / "other", "--split", "train", *_sets()))
    assert code == 2 and len(err) == 1 and "holds split 'val', not --split train" in err[0], err
    assert not (tmp_path / "other").exists()
    doc = json.loads((run_dir / "config.json").read_text())
    assert doc["data"]["split"] == "train" and doc["data"]["samples"] == 12 and len(doc["data"]["tokens_sha256"]) == 64


def test_max_steps_means_n_is_stored_and_kept_by_resume(run, data_samples_infos, tmp_path):
    """Row 3: --max-steps beyond the epochs trains N steps; the length is stored; a finished run's resume says how to
    extend it; a new length on resume is said and recorded."""
    run_dir = tmp_path / "run"
    code, _ = run(*_train(data_samples_infos, run_dir, "--epochs", "1", "--max-steps", "9", *_sets()))  # 1 epoch = 6
    assert code == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["step"] == summary["total_steps"] == 9 and summary["stopped"] == "completed"
    assert summary["length"] == "9 steps (--max-steps)"
    assert json.loads((run_dir / "config.json").read_text())["train"]["max_steps"] == 9
    code, err = run("train", "--run-dir", str(run_dir), "--resume")
    assert code == 2 and len(err) == 1 and "at step 9" in err[0] and "--max-steps N with N > 9" in err[0], err
    code, err = run("train", "--run-dir", str(run_dir), "--resume", "--max-steps", "11")
    assert code == 0, err
    assert any("length changes from 9 to 11" in line for line in err), err
    doc = json.loads((run_dir / "config.json").read_text())
    assert doc["train"]["max_steps"] == 11 and doc["total_steps"] == 11
    assert doc["sessions"][-1]["resumed_at_step"] == 9 and "length changes" in doc["sessions"][-1]["notes"][-1]
    assert json.loads((run_dir / "summary.json").read_text())["step"] == 11


def test_a_short_run_warms_up_reaches_its_peak_and_decays():
    """Row 3: the tiny-cpu recipe's 100-step warm-up is capped at a quarter of a short run."""
    from polarbevdet.engine.config import get_recipe
    from polarbevdet.engine.optim import effective_warmup, lr_at

    cfg = get_recipe("tiny-cpu").optim
    lrs = [lr_at(s, total_steps=30, peak=1.0, cfg=cfg) for s in range(30)]
    assert effective_warmup(cfg, 30) == 7 and lrs[6] == pytest.approx(1.0) and lrs[0] == pytest.approx(1 / 7)
    assert lrs[-1] == pytest.approx(0.0, abs=1e-12) and lrs[23] == pytest.approx(1.0) and lrs[24] < 1.0
    assert effective_warmup(cfg, 400) == effective_warmup(cfg, 10_000) == 100  # long runs: the recipe's warm-up


def test_max_minutes_counts_the_whole_run(run, data_samples_infos, tmp_path):
    """Row 9: the budget counts every session; a used-up budget on --resume is one line, not one more step."""
    run_dir = tmp_path / "run"
    assert run(*_train(data_samples_infos, run_dir, "--max-steps", "4", *_sets()))[0] == 0
    elapsed = json.loads((run_dir / "summary.json").read_text())["elapsed_s"]
    assert "every session" in json.loads((run_dir / "summary.json").read_text())["max_minutes_counts"]
    budget = elapsed / 60 / 2
    code, err = run("train", "--run-dir", str(run_dir), "--resume", "--max-steps", "8", "--max-minutes", f"{budget:.6f}")
    assert code == 2 and len(err) == 1 and "already trained" in err[0] and "every session" in err[0], err
    assert len(list((run_dir / "checkpoints").glob("step_*.pt"))) == 2  # steps 2 and 4: nothing more was trained


def test_sigkill_before_any_checkpoint_then_resume_restarts_and_says_so(data_samples_infos, tmp_path):
    """Row 7: a kill before the first checkpoint; the resumed log holds each step once."""
    from polarbevdet_cli.main import main

    run_dir = tmp_path / "run"
    args = _train(data_samples_infos, run_dir, "--max-steps", "8", *_sets("train.checkpoint_every=100"))
    env = dict(os.environ, POLARBEV_PROGRESS="0")
    proc = subprocess.Popen([sys.executable, "-m", "polarbevdet_cli.main", *args], env=env, cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    metrics = run_dir / "metrics.jsonl"
    while (not metrics.is_file() or len(metrics.read_text().splitlines()) < 3) and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not list((run_dir / "checkpoints").glob("step_*.pt"))
    n = torch.get_num_threads()
    try:
        assert main(["train", "--run-dir", str(run_dir), "--resume"]) == 0
    finally:
        torch.set_num_threads(n)
    steps = [json.loads(x)["step"] for x in metrics.read_text().splitlines()]
    assert steps == list(range(1, 9))
    assert json.loads((run_dir / "config.json").read_text())["sessions"][-1]["resumed_at_step"] == 0


def test_init_from_starts_a_new_run_from_another_runs_weights(run, data_samples_infos, tmp_path):
    source, tuned = tmp_path / "source", tmp_path / "tuned"
    assert run(*_train(data_samples_infos, source, "--max-steps", "2", *_sets()))[0] == 0
    code, err = run(*_train(data_samples_infos, tuned, "--max-steps", "1", "--init-from", str(source),
                            *_sets("train.optim.lr=1e-12", "train.optim.weight_decay=0")))
    assert code == 0, err
    doc = json.loads((tuned / "config.json").read_text())
    assert doc["init_from"] == {"path": str((source / "checkpoints" / "step_0000002.pt").resolve()),
                                "preset": "tiny-polar", "step": 2, "weights": "ema"}
    start = _weights(source, 2)["ema"]
    after = _weights(tuned, 1)
    for k, v in start.items():  # one step at lr 1e-12: the weights are the source's EMA weights
        if v.is_floating_point() and "running_" not in k and "num_batches" not in k:
            torch.testing.assert_close(after["model"][k], v, rtol=0, atol=1e-6, msg=k)
    assert after["step"] == 1 and len(after["optimizer"]["state"]) > 0  # a fresh optimiser, one step old
    code, err = run(*_train(data_samples_infos, tmp_path / "other", "--max-steps", "1", "--init-from", str(source),
                            *_sets(), preset="tiny-temporal-polar"))
    assert code == 2 and len(err) == 1 and "--init-from" in err[0] and "do not fit this model" in err[0], err
    assert "missing key(s) (" in err[0] or "of another shape (" in err[0], err
    assert not (tmp_path / "other").exists()

"""Resume after SIGKILL at a random step ends bitwise identical to an uninterrupted run (CPU)."""

from __future__ import annotations

import os
import random
import subprocess
import sys
import time

import pytest
import torch

from conftest import DATA_SAMPLES, FAST_TRAIN_SET, REPO

STEPS = 14


def _args(infos, run_dir, *extra, preset="tiny-polar"):
    sets = [a for item in FAST_TRAIN_SET for a in ("--set", item)]
    return ["train", "--preset", preset, "--infos", str(infos), "--dataroot", str(DATA_SAMPLES),
            "--run-dir", str(run_dir), "--max-steps", str(STEPS), "--batch-size", "2", *sets, *extra]


@pytest.fixture
def restore_threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def _final(run_dir):
    return torch.load(run_dir / "checkpoints" / f"step_{STEPS:07d}.pt", weights_only=True)


@pytest.mark.parametrize("preset, groups", [("tiny-polar", 1), ("tiny-temporal-polar", 1),
                                           ("tiny-temporal-polar", 2)])
def test_sigkill_at_a_random_step_then_resume_is_bitwise_identical(data_samples_infos, tmp_path, restore_threads,
                                                                    preset, groups):
    """tiny-temporal-polar also crosses from the single-frame phase (epoch 0) into history, and its memory is
    part of the checkpoint; with 2 interleaved stream groups both memories are, and a kill may land between the
    two halves of a sampler batch."""
    from polarbevdet_cli.main import main

    env = dict(os.environ, POLARBEV_PROGRESS="0")
    a, b = tmp_path / "uninterrupted", tmp_path / "killed"
    extra = ["--set", f"train.stream_groups={groups}"]
    assert main(_args(data_samples_infos, a, *extra, preset=preset)) == 0

    proc = subprocess.Popen([sys.executable, "-m", "polarbevdet_cli.main",
                             *_args(data_samples_infos, b, *extra, preset=preset)],
                            env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while not list((b / "checkpoints").glob("step_*.pt")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(random.Random().uniform(0.0, 0.6))  # a random step after the first checkpoint
    proc.kill()
    proc.wait()
    assert proc.returncode == -9, proc.stderr.read().decode()[-2000:]
    done = sorted(p.name for p in (b / "checkpoints").glob("step_*.pt"))
    assert done and f"step_{STEPS:07d}.pt" not in done, done  # killed mid-run, not after the end

    assert main(_args(data_samples_infos, b, "--resume", *extra, preset=preset)) == 0
    ref, got = _final(a), _final(b)
    if preset != "tiny-polar":
        mine = ref["memory"][0] if groups > 1 else [ref["memory"][0]]  # rank 0: one state per group
        theirs = got["memory"][0] if groups > 1 else [got["memory"][0]]
        assert len(mine) == len(theirs) == groups and all(m is not None for m in mine)
        assert all(torch.equal(m[k], t[k]) for m, t in zip(mine, theirs) for k in m)
        if groups > 1:  # the groups stream different samples
            assert not torch.equal(mine[0]["timestamps"], mine[1]["timestamps"])
    for key in ("model", "ema"):
        assert ref[key].keys() == got[key].keys()
        for name in ref[key]:
            assert torch.equal(ref[key][name], got[key][name]), (key, name, done)
    for i, (sa, sb) in enumerate(zip(ref["optimizer"]["state"].values(), got["optimizer"]["state"].values())):
        assert all(torch.equal(sa[k], sb[k]) for k in sa), i
    # the log of the resumed run is continuous: one line per step, no duplicates from the killed session
    import json

    steps = [json.loads(line)["step"] for line in (b / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, STEPS + 1))

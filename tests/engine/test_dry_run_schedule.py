"""The paper's schedule on any number of processes (issue 20): the recipe's total batch of 32 over P processes,
the linear lr rule for an explicit batch, the EMA warm-up and single-frame phase in samples, the authors' static
fp16 loss scale, and `train --dry-run --world-size P` that shows all of it without training."""

from __future__ import annotations

import json

import pytest
import torch

from polarbevdet.engine.config import get_recipe
from polarbevdet.engine.schedule import Fp16ScaleSchedule, ema_warmup_steps, resolve_batch
from polarbevdet.errors import UserError


@pytest.fixture(scope="module")
def big_infos(tmp_path_factory):
    """A tables-only synthetic dataroot whose train split holds 8 scenes x 32 = 256 key frames (8 total batches)."""
    from polarbevdet_cli.main import main

    root = tmp_path_factory.mktemp("dry") / "root"
    infos = root.parent / "infos"
    assert main(["make-synthetic", "--out", str(root), "--tables-only", "--scenes", "10", "--samples-per-scene", "32",
                 "--objects-per-scene", "10"]) == 0
    assert main(["prepare-data", "--dataroot", str(root), "--out", str(infos), "--tables-only"]) == 0
    return root, infos


def _dry(capsys, root, infos, run_dir, *extra, preset="polarbevdet-r50"):
    from polarbevdet_cli.main import main

    capsys.readouterr()
    code = main(["train", "--preset", preset, "--set", "image_encoder.pretrained=none", "--infos", str(infos),
                 "--dataroot", str(root), "--run-dir", str(run_dir), "--dry-run", *extra])
    cap = capsys.readouterr()
    doc = json.loads((run_dir / "dry_run.json").read_text()) if code == 0 else None
    return code, doc, cap.out, cap.err.strip().splitlines()


def test_eight_processes_run_the_authors_schedule(big_infos, tmp_path, capsys):
    root, infos = big_infos
    code, doc, out, err = _dry(capsys, root, infos, tmp_path / "r8", "--world-size", "8")
    assert code == 0, err
    assert doc["samples"] == 256 and doc["batch_per_process"] == 4 and doc["total_batch"] == 32
    assert doc["peak_lr"] == pytest.approx(1e-4)
    assert doc["iterations_per_epoch"] == 256 // 32 and doc["total_iterations"] == 24 * 8
    assert doc["ema"]["warmup_steps"] == 2000 and doc["ema"]["warmup_samples"] == 64000
    assert doc["single_frame_phase"]["iterations"] == 4 * 8 and doc["single_frame_phase"]["ends_at_iteration"] == 32
    assert doc["sync_bn"] is False and len(doc["precision_policy"]) >= 9
    flat = " ".join(out.split())
    assert "4 x 1 x 8 = 32" in flat and "temporal alignment" in flat
    # the same run on 4 processes: the same totals, 8 samples each
    code, four, _, err = _dry(capsys, root, infos, tmp_path / "r4", "--world-size", "4")
    assert code == 0, err
    assert four["batch_per_process"] == 8
    for key in ("total_batch", "peak_lr", "iterations_per_epoch", "total_iterations", "ema", "single_frame_phase"):
        assert four[key] == doc[key], key
    # a folder holding only dry_run.json still takes the real start
    from polarbevdet.engine.rundir import RunDir

    RunDir(tmp_path / "r8").check_new()


def test_three_processes_is_one_line_with_the_fix(big_infos, tmp_path, capsys):
    root, infos = big_infos
    code, _, _, err = _dry(capsys, root, infos, tmp_path / "r3", "--world-size", "3")
    assert code == 2 and len(err) == 1, err
    assert "total batch of 32 does not split over 3 process(es)" in err[0] and "--batch-size B" in err[0]
    assert "1, 2, 4, 8, 16, 32" in err[0]
    assert not (tmp_path / "r3").exists()


def test_an_explicit_batch_keeps_the_linear_lr_and_the_shares_of_the_run(big_infos, tmp_path, capsys):
    root, infos = big_infos
    code, doc, _, err = _dry(capsys, root, infos, tmp_path / "b8", "--world-size", "8", "--batch-size", "8")
    assert code == 0, err
    assert doc["total_batch"] == 64 and doc["peak_lr"] == pytest.approx(2e-4)
    assert doc["iterations_per_epoch"] == 4 and doc["total_iterations"] == 96
    assert doc["ema"]["warmup_steps"] == 1000 and doc["ema"]["warmup_samples"] == 64000  # same samples
    assert doc["ema"]["warmup_share_of_run"] == pytest.approx(2000 / 192)  # same share as at 32
    assert doc["single_frame_phase"]["iterations"] == 16  # 4 epochs
    code, _, _, err = _dry(capsys, root, infos, tmp_path / "x", "--world-size", "3", "--batch-size", "2")
    assert code == 0, err  # an explicit batch runs on any number of processes


def test_world_size_needs_dry_run_and_the_tiny_recipe_is_unchanged(big_infos, tmp_path, capsys):
    from polarbevdet_cli.main import main

    root, infos = big_infos
    code = main(["train", "--preset", "tiny-polar", "--infos", str(infos), "--dataroot", str(root), "--run-dir",
                 str(tmp_path / "w"), "--world-size", "8"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == ["error: --world-size needs --dry-run (a real run takes its processes from torchrun)"]
    code, doc, _, err = _dry(capsys, root, infos, tmp_path / "tiny", "--world-size", "2", preset="tiny-polar")
    assert code == 0, err
    assert doc["batch_per_process"] == 4 and doc["total_batch"] == 8 and doc["peak_lr"] == pytest.approx(2e-3)
    assert doc["ema"]["warmup_steps"] == 300  # tiny-cpu counts its warm-up in steps


def test_resolve_batch_and_the_samples_rules():
    cfg = get_recipe("paper-24e")
    assert [resolve_batch(cfg, p).batch_size for p in (1, 2, 4, 8, 16, 32)] == [32, 16, 8, 4, 2, 1]
    for p in (3, 64):
        with pytest.raises(UserError, match=f"does not split over {p} process"):
            resolve_batch(cfg, p)
    acc = resolve_batch(get_recipe("paper-60e").__class__(**{**vars(get_recipe("paper-60e")), "accumulate": 4}), 1)
    assert acc.batch_size == 8 and acc.accumulate == 4  # one GPU, the authors' 32 by accumulation
    assert ema_warmup_steps(resolve_batch(cfg, 4), 4) == 2000
    assert resolve_batch(get_recipe("tiny-cpu"), 3).batch_size == 4  # no total batch: per process


def test_the_authors_fp16_scale_is_static_one_then_512():
    sched = Fp16ScaleSchedule.authors(32)
    assert sched.warmup_steps == 219  # 879 // 4 iterations of 32 samples
    assert [sched.scale_at(s) for s in (0, 218, 219, 10_000)] == [1.0, 1.0, 512.0, 512.0]
    assert Fp16ScaleSchedule.authors(64).warmup_steps == 110  # the same 7008 samples
    # the step keeps it static: GradScaler.update(new_scale) sets it, a skipped (inf) step does not lower it
    scaler = torch.amp.GradScaler("cpu", init_scale=1.0, growth_interval=2 ** 31 - 1)  # as engine.setup.amp_setup
    p = torch.nn.Parameter(torch.ones(2))
    opt = torch.optim.SGD([p], lr=0.1)
    scaler.scale((p * float("inf")).sum()).backward()
    scaler.unscale_(opt)
    scaler.step(opt)  # skipped: inf gradients
    scaler.update(512.0)
    assert scaler.get_scale() == 512.0 and torch.equal(p.detach(), torch.ones(2))

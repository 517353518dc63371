"""Interrupts keep the work and bad data is one line (issue 26, rows 4, 5, 6, 8, 13): SIGINT / SIGTERM checkpoint
the step they arrive in and resume bitwise; a truncated camera JPEG or LiDAR file is one line naming the file,
with data workers and in `eval --checkpoint` too; the demo refuses a paper preset."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import DATA_SAMPLES, FAST_TRAIN_SET, REPO

STEPS = 30  # long enough that a signal after the third logged step always lands before the end


def _sets(*extra):
    return [a for item in (*FAST_TRAIN_SET, *extra) for a in ("--set", item)]


def _train(infos, run_dir, *extra, root=DATA_SAMPLES):
    return ["train", "--preset", "tiny-polar", "--infos", str(infos), "--dataroot", str(root), "--run-dir",
            str(run_dir), "--batch-size", "2", *extra]


def _linked_copy(tmp_path: Path) -> Path:
    """data_samples/ as hard links (cheap): a file is damaged by replacing its link, never the original."""
    root = tmp_path / "root"
    shutil.copytree(DATA_SAMPLES, root, copy_function=os.link)
    return root


def _replace(path: Path, data: bytes) -> None:
    path.unlink()
    path.write_bytes(data)


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_an_interrupt_checkpoints_its_step_and_resume_is_bitwise_exact(data_samples_infos, tmp_path, sig, code):
    """Row 6: no step is lost (checkpoint_every is larger than the run), the data workers stay quiet, resume ends
    with the weights of an uninterrupted run."""
    from polarbevdet_cli.main import main

    sets = _sets("train.checkpoint_every=100", "train.workers=1")
    a, b = tmp_path / "uninterrupted", tmp_path / "interrupted"
    n = torch.get_num_threads()
    try:
        assert main(_train(data_samples_infos, a, "--max-steps", str(STEPS), *sets)) == 0
        env = dict(os.environ, POLARBEV_PROGRESS="0")
        proc = subprocess.Popen([sys.executable, "-m", "polarbevdet_cli.main",
                                 *_train(data_samples_infos, b, "--max-steps", str(STEPS), *sets)],
                                env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        metrics = b / "metrics.jsonl"
        deadline = time.time() + 120
        while (not metrics.is_file() or len(metrics.read_text().splitlines()) < 3) and time.time() < deadline:
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.02)
        os.killpg(proc.pid, sig)  # as a terminal (Ctrl-C) or a scheduler does: the whole process group
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == code, err
        lines = err.strip().splitlines()
        assert lines[-1].startswith(f"interrupted ({sig.name}) at step ") and "--resume" in lines[-1], err
        assert "Traceback" not in err and "DataLoader worker" not in err, err
        stopped = int(lines[-1].split(" at step ")[1].split(":")[0])
        assert 3 <= stopped < STEPS
        assert sorted(p.name for p in (b / "checkpoints").iterdir()) == [f"step_{stopped:07d}.pt"]
        assert main(_train(data_samples_infos, b, "--resume", "--max-steps", str(STEPS), *sets)) == 0
    finally:
        torch.set_num_threads(n)
    ref = torch.load(a / "checkpoints" / f"step_{STEPS:07d}.pt", weights_only=True)
    got = torch.load(b / "checkpoints" / f"step_{STEPS:07d}.pt", weights_only=True)
    for key in ("model", "ema"):
        assert all(torch.equal(ref[key][k], got[key][k]) for k in ref[key]), key


def test_sigterm_in_the_demo_removes_its_staging_folder(tmp_path):
    """Row 6: SIGTERM while the demo trains (inside its output folder's staging copy) leaves nothing behind."""
    out = tmp_path / "demo"
    env = dict(os.environ, POLARBEV_PROGRESS="0")
    # the demo's own CLI entry, with a small generated world (DEMO_WORLD's 480 frames take a minute before training)
    script = ("import sys, polarbevdet.demo as d; d.DEMO_WORLD.update(scenes=2, samples_per_scene=3, "
              "resolution=(400, 225), lidar_azimuth_steps=100); from polarbevdet_cli.main import main; "
              "sys.exit(main(sys.argv[1:]))")
    proc = subprocess.Popen([sys.executable, "-c", script, "demo", "--out", str(out), "--minutes", "2"],
                            env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 180
    while not list(tmp_path.glob(".demo.*.tmp/*/checkpoints")) and time.time() < deadline:  # training started
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 143, err
    assert "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == [], sorted(p.name for p in tmp_path.iterdir())


def test_a_truncated_camera_image_is_one_line_with_workers_in_train_and_eval(data_samples_infos, tmp_path, capsys):
    """Row 4: the DataLoader worker's traceback is reduced to the worker's own one-line message."""
    from polarbevdet.data.infofiles.infos import load_infos
    from polarbevdet_cli.main import main

    from polarbevdet.data.loading.samplers import ShuffledBatchSampler

    root = _linked_copy(tmp_path)
    first = int(ShuffledBatchSampler(num_samples=12, batch_size=2, seed=0, epochs=1).epoch_order(0)[0])
    rec = load_infos(data_samples_infos / "infos_train.npz")[first]  # a sample of the first batch
    bad = root / rec.cameras[0].image_path
    _replace(bad, bad.read_bytes()[:3000])
    n = torch.get_num_threads()
    try:
        code = main(_train(data_samples_infos, tmp_path / "run", "--max-steps", "2",
                           *_sets("train.workers=1"), root=root))
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and err[-1] == f"error: {bad}: not a readable image (truncated)", err
        assert len(err) == 2 and err[0].startswith("train tiny-polar:"), err  # the start line, then the one error
        assert not (tmp_path / "run").exists()  # it failed before step 1: not a run
        good = tmp_path / "good"
        assert main(_train(data_samples_infos, good, "--max-steps", "2", *_sets())) == 0
        vrec = load_infos(data_samples_infos / "infos_val.npz")[0]
        vbad = root / vrec.cameras[2].image_path
        _replace(vbad, vbad.read_bytes()[:2000])
        capsys.readouterr()
        code = main(["eval", "--checkpoint", str(good), "--infos", str(data_samples_infos), "--dataroot", str(root),
                     "--split", "synth_val", "--out", str(tmp_path / "ev")])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and err == [f"error: {vbad}: not a readable image (truncated)"], err
        assert not (tmp_path / "ev").exists()
    finally:
        torch.set_num_threads(n)


def test_a_cut_lidar_file_is_a_size_error_naming_it(data_samples_infos, tmp_path, capsys):
    """Row 8: the size is checked in bytes (1003 bytes held 250 whole floats = 50 'points' before)."""
    from polarbevdet.data.infofiles.infos import load_infos
    from polarbevdet.data.loading.sensor_io import read_lidar_points
    from polarbevdet.errors import UserError
    from polarbevdet_cli.main import main

    root = _linked_copy(tmp_path)
    rec = load_infos(data_samples_infos / "infos_train.npz")[3]
    lidar = root / rec.lidar.path
    whole = lidar.read_bytes()
    assert len(read_lidar_points(lidar)) == len(whole) // 20
    _replace(lidar, whole[:1003])
    with pytest.raises(UserError, match=r"size 1003 bytes is not a multiple of 20"):
        read_lidar_points(lidar)
    n = torch.get_num_threads()
    try:
        code = main(_train(data_samples_infos, tmp_path / "run", "--max-steps", "12", *_sets(), root=root))
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err[-1:]) == 1 and err[-1].startswith(f"error: {lidar}: size 1003 bytes"), err
        _replace(lidar, b"")
        with pytest.raises(UserError, match=r"empty LiDAR file \(0 bytes\)"):
            read_lidar_points(lidar)
    finally:
        torch.set_num_threads(n)
    np.testing.assert_array_equal(read_lidar_points(DATA_SAMPLES / rec.lidar.path).reshape(-1),
                                  np.frombuffer(whole, dtype=np.float32))  # the original is untouched


def test_the_demo_refuses_a_paper_preset(tmp_path, capsys):
    """Row 13: a ResNet preset would spend ~200 s per step of its timing run on a CPU, without ImageNet weights."""
    from polarbevdet_cli.main import main

    code = main(["demo", "--preset", "paper-r50-polar", "--out", str(tmp_path / "demo")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "tiny-polar" in err[0] and "polarbev train" in err[0], err
    assert not (tmp_path / "demo").exists()


def test_the_default_batch_on_the_one_frame_real_fixture_is_one_line(real_a, tmp_path, capsys):
    """Row 5: one key frame and the tiny recipe's batch of 4."""
    from polarbevdet_cli.main import main

    infos = tmp_path / "infos"
    assert main(["prepare-data", "--dataroot", str(real_a), "--out", str(infos), "--splits", "mini_train"]) == 0 \
        or main(["prepare-data", "--dataroot", str(real_a), "--out", str(infos)]) == 0
    capsys.readouterr()
    name = sorted(p.name for p in infos.glob("infos_*.npz"))[0]
    code = main(["train", "--preset", "tiny-polar", "--infos", str(infos / name), "--dataroot", str(real_a),
                 "--run-dir", str(tmp_path / "run"), "--max-steps", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--batch-size 4" in err[0] and "--batch-size 1 or less" in err[0], err
    assert not (tmp_path / "run").exists()


def test_without_depth_supervision_no_lidar_file_is_read(data_samples_infos, tmp_path, capsys):
    """depth.loss_weight=0 trains without the LiDAR files (a custom dataroot may have none); with the default weight
    a missing sweep is a one-line error naming it."""
    from polarbevdet_cli.main import main

    root = _linked_copy(tmp_path)
    sweeps = sorted((root / "samples" / "LIDAR_TOP").iterdir())
    for path in sweeps:
        path.unlink()
    n = torch.get_num_threads()
    try:
        assert main(_train(data_samples_infos, tmp_path / "nodepth", "--max-steps", "2",
                           *_sets("depth.loss_weight=0"), root=root)) == 0, capsys.readouterr().err
        losses = [json.loads(line) for line in (tmp_path / "nodepth" / "metrics.jsonl").read_text().splitlines()]
        assert all("loss_depth" not in row for row in losses if "step" in row)
        capsys.readouterr()
        assert main(_train(data_samples_infos, tmp_path / "depth", "--max-steps", "2", *_sets(), root=root)) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert "LIDAR_TOP" in err[-1] and "not found" in err[-1], err
    finally:
        torch.set_num_threads(n)

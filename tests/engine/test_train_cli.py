"""`polarbev train` bad input and failure modes: one line, exit 2 (3 for a diverged run), nothing half-written."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import DATA_SAMPLES, FAST_TRAIN_SET


def _sets(*extra):
    return [a for item in (*FAST_TRAIN_SET, *extra) for a in ("--set", item)]


@pytest.fixture
def run(capsys):
    from polarbevdet_cli.main import main

    n = torch.get_num_threads()

    def _run(*args):
        code = main(list(args))
        return code, capsys.readouterr().err.strip().splitlines()

    yield _run
    torch.set_num_threads(n)


def _base(infos, run_dir, *extra):
    return ["train", "--preset", "tiny-polar", "--infos", str(infos), "--dataroot", str(DATA_SAMPLES),
            "--run-dir", str(run_dir), *extra]


@pytest.mark.parametrize("case, expect", [
    (["--preset", "nope"], "unknown model preset 'nope'"),
    (["--set", "grid.nope=1"], "unknown key 'nope'"),
    (["--set", "train.optim.nope=1"], "unknown key 'nope'"),
    (["--set", "train.epochs=0"], "train.epochs=0"),
    (["--max-steps", "0"], "--max-steps 0"),
    (["--split", "mini_val"], "no info file for split 'mini_val'"),
    (["--device", "tpu"], "--device"),
])
def test_bad_options_are_one_line_errors_before_anything_is_written(run, data_samples_infos, tmp_path, case, expect):
    run_dir = tmp_path / "run"
    args = _base(data_samples_infos, run_dir, *case)
    if case[0] == "--preset":
        args = args[:1] + args[3:] + case
    code, err = run(*args)
    assert code == 2 and len(err) == 1 and expect in err[0], err
    assert not run_dir.exists()


def test_run_dir_that_is_a_file_or_taken(run, data_samples_infos, tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    code, err = run(*_base(data_samples_infos, f))
    assert code == 2 and err == [f"error: --run-dir {f}: is a file; expected a folder"]
    code, err = run(*_base(data_samples_infos, f / "sub"))
    assert code == 2 and len(err) == 1 and "is a file, not a folder" in err[0]
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "notes.txt").write_text("mine")
    code, err = run(*_base(data_samples_infos, taken))
    assert code == 2 and len(err) == 1 and "pass --resume" in err[0]
    assert sorted(p.name for p in taken.iterdir()) == ["notes.txt"]
    code, err = run(*_base(data_samples_infos, tmp_path / "fresh", "--resume"))
    assert code == 2 and "no config.json" in err[0]


def test_info_file_of_another_schema(run, data_samples_infos, tmp_path):
    src = np.load(data_samples_infos / "infos_train.npz", allow_pickle=False)
    members = {k: src[k] for k in src.files}
    index = json.loads(bytes(members["__index__"]).decode())
    index["schema_version"] = 999
    members["__index__"] = np.frombuffer(json.dumps(index).encode(), dtype=np.uint8)
    bad = tmp_path / "infos"
    bad.mkdir()
    np.savez(bad / "infos_train.npz", **members)
    code, err = run(*_base(bad, tmp_path / "run", "--max-steps", "1"))
    assert code == 2 and len(err) == 1 and "infos_train.npz" in err[0], err


def test_paper_preset_needs_imagenet_weights_or_an_explicit_none(tmp_path, data_samples_infos):
    from polarbevdet.engine.cli_request import build_train_request
    from polarbevdet.errors import UserError

    common = dict(recipe=None, infos=data_samples_infos, dataroot=DATA_SAMPLES, split="train", run_dir=tmp_path / "r",
                  epochs=None, max_steps=1, max_minutes=None, batch_size=None, workers=None, device="cpu",
                  resume=False, command=[])
    with pytest.raises(UserError, match="image_encoder.pretrained=FILE.*pretrained=none"):
        build_train_request(preset="paper-r50-polar", overrides=[], **common)
    req = build_train_request(preset="paper-r50-polar", overrides=["image_encoder.pretrained=none"], **common)
    assert req.model_cfg.image_encoder.pretrained is None
    missing = tmp_path / "resnet50.pth"
    with pytest.raises(UserError, match="pretrained image-encoder checkpoint not found"):
        from polarbevdet.model.detector import build_model

        build_model(build_train_request(preset="paper-r50-polar", overrides=[f"image_encoder.pretrained={missing}"],
                                        **common).model_cfg)


def test_resume_of_another_preset_or_config(run, data_samples_infos, tmp_path):
    run_dir = tmp_path / "run"
    code, _ = run(*_base(data_samples_infos, run_dir, "--max-steps", "2", "--batch-size", "2", *_sets()))
    assert code == 0
    code, err = run("train", "--preset", "tiny-cartesian", "--infos", str(data_samples_infos), "--run-dir",
                    str(run_dir), "--resume")
    assert code == 2 and len(err) == 1 and "preset 'tiny-polar', not 'tiny-cartesian'" in err[0]
    code, err = run(*_base(data_samples_infos, run_dir, "--resume", *_sets("grid.n_azimuth=32")))
    assert code == 2 and len(err) == 1 and "grid.n_azimuth" in err[0]


def test_nan_loss_stops_with_the_term_and_step_and_keeps_the_last_good_checkpoint(run, data_samples_infos, tmp_path,
                                                                                  monkeypatch):
    from polarbevdet.model.detector import BEVDetector

    calls = {"n": 0}
    original = BEVDetector.loss

    def poisoned(self, batch, out, **kw):
        losses = original(self, batch, out, **kw)
        calls["n"] += 1
        if calls["n"] == 4:  # the 4th optimiser step (step index 3)
            losses["loss_dim"] = losses["loss_dim"] * float("nan")
        return losses

    monkeypatch.setattr(BEVDetector, "loss", poisoned)
    run_dir = tmp_path / "run"
    code, err = run(*_base(data_samples_infos, run_dir, "--max-steps", "8", "--batch-size", "2", *_sets()))
    assert code == 3
    assert len(err[-1:]) == 1 and "step 3: loss term 'loss_dim' is nan" in err[-1], err
    names = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    assert names == ["step_0000002.pt"]  # the last good one; nothing written after the NaN

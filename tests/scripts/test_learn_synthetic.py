"""scripts/learn_synthetic.py's scoring: the info file of the split scored, and the reuse of detections already
written (a re-run of a finished --work folder scores them without inferring again)."""

from __future__ import annotations

import importlib.util
import os
import sys
import time

import pytest

from conftest import DATA_SAMPLES, REPO

SPEC = importlib.util.spec_from_file_location("learn_synthetic", REPO / "scripts" / "learn_synthetic.py")
learn = sys.modules.setdefault(SPEC.name, importlib.util.module_from_spec(SPEC))
SPEC.loader.exec_module(learn)


def test_a_split_other_than_all_is_scored_and_written_detections_are_reused(tiny_polar_run, data_samples_infos,
                                                                            tmp_path):
    world = (DATA_SAMPLES, data_samples_infos, DATA_SAMPLES / "v1.0-synth" / "splits.json")
    out = tmp_path / "val"
    first = learn.evaluate(tiny_polar_run, world, out, split="val")  # infos_val.npz (not infos_all.npz)
    assert first["step"] == 4 and first["inference_samples_per_s"] > 0
    assert (out / "results_nusc.json").is_file()
    again = learn.evaluate(tiny_polar_run, world, out, split="val")
    assert again["inference_samples_per_s"] is None  # scored from the file: no inference
    assert {k: again[k] for k in ("step", "NDS", "mAP", "AP")} == {k: first[k] for k in ("step", "NDS", "mAP", "AP")}
    # a checkpoint newer than the detections (the run trained further) is inferred again
    step, ckpt = learn._checkpoint_of(tiny_polar_run)
    assert step == 4 and ckpt.name.endswith(".pt")
    results = out / "results_nusc.json"
    old = time.time() - 3600
    os.utime(results, (old, old))
    third = learn.evaluate(tiny_polar_run, world, out, split="val")
    assert third["inference_samples_per_s"] > 0 and third["mAP"] == first["mAP"]
    assert learn._checkpoint_of(ckpt.parent / "step_0000002.pt")[0] == 2


def test_train_seed_of_the_held_out_world_is_refused(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["learn_synthetic.py", "--work", str(tmp_path / "w"), "--train-seed",
                                      str(learn.HELDOUT_SEED)])
    with pytest.raises(SystemExit) as e:
        learn.main()
    assert e.value.code == 2 and "--train-seed 22" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()  # refused before anything is written

"""Checkpoints: atomic, weights_only, newest valid one wins, corrupt/foreign files are one-line errors."""

from __future__ import annotations

import pytest
import torch

from polarbevdet.checkpoint import (capture_rng, checkpoint_name, list_checkpoints, load_checkpoint,
                                           newest_valid_checkpoint, prune_checkpoints, resolve_checkpoint,
                                           restore_rng, save_checkpoint)
from polarbevdet.errors import UserError


def _payload(step: int) -> dict:
    return {"preset": "tiny-polar", "model_config": "{}", "step": step, "model": {"w": torch.full((3,), float(step))},
            "rng": capture_rng()}


def test_round_trip_with_weights_only(tmp_path):
    path = save_checkpoint(tmp_path / checkpoint_name(7), _payload(7))
    ck = load_checkpoint(path)
    assert ck.step == 7 and torch.equal(ck.payload["model"]["w"], torch.full((3,), 7.0))
    assert not list(tmp_path.glob("*.tmp"))


def test_rng_state_round_trip():
    import random

    import numpy as np

    state = capture_rng()
    a = (torch.rand(3), np.random.rand(3), random.random())
    restore_rng(state)
    b = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(a[0], b[0]) and (a[1] == b[1]).all() and a[2] == b[2]


def test_newest_valid_skips_corrupt_and_temp_files(tmp_path):
    for s in (2, 4, 6):
        save_checkpoint(tmp_path / checkpoint_name(s), _payload(s))
    (tmp_path / checkpoint_name(6)).write_bytes(b"\x80\x02garbage")  # a torn newest file
    (tmp_path / f".{checkpoint_name(8)}.abc.tmp").write_bytes(b"partial")  # an interrupted write
    ck = newest_valid_checkpoint(tmp_path)
    assert ck.step == 4
    assert len(ck.skipped) == 1 and ck.skipped[0].startswith("step_0000006.pt (not a readable")
    note = ck.skipped_note()
    assert "\n" not in note and "step_0000006.pt" in note and "using step_0000004.pt (step 4)" in note
    assert resolve_checkpoint(tmp_path).step == 4
    prune_checkpoints(tmp_path, keep=1)
    assert [s for s, _ in list_checkpoints(tmp_path)] == [6]
    save_checkpoint(tmp_path / checkpoint_name(10), _payload(10))
    assert newest_valid_checkpoint(tmp_path).skipped == []  # a valid newest file: nothing skipped


def test_bad_files_are_one_line_errors(tmp_path):
    with pytest.raises(UserError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a zip")
    with pytest.raises(UserError, match="not a readable polarbevdet checkpoint"):
        load_checkpoint(tmp_path / "bad.pt")
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    with pytest.raises(UserError, match="not a polarbevdet checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    empty = tmp_path / "run"
    (empty / "checkpoints").mkdir(parents=True)
    with pytest.raises(UserError, match="no valid checkpoint"):
        resolve_checkpoint(empty)


def test_pickled_objects_are_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    torch.save({"format": "polarbevdet-checkpoint", "schema": 1, "preset": "x", "model_config": "{}", "step": 1,
                "model": {}, "extra": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(UserError, match="not a readable polarbevdet checkpoint"):
        load_checkpoint(tmp_path / "evil.pt")

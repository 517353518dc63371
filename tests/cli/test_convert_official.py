"""`polarbev convert-official`: a file in the authors' layout -> a checkpoint that `eval --checkpoint` scores; the
reverse; and the one-line errors (a malicious pickle, a shape mismatch, a bad --out), exit 2, nothing written."""

from __future__ import annotations

import json
import os

import torch

from conftest import DATA_SAMPLES
from official_cases import SMALL_OFFICIAL, small_official_cfg, their_state


def _sets(*items: str) -> list[str]:
    return [a for item in (*SMALL_OFFICIAL, *items) for a in ("--set", item)]


def _run(capsys, *args: str):
    from polarbevdet_cli.main import main

    code = main(list(args))
    cap = capsys.readouterr()
    return code, cap.out, cap.err.strip().splitlines()


def _their_file(path, cfg, **meta):
    """An mmcv-style checkpoint of the authors' layout: {meta, state_dict} with a `module.` prefix (DataParallel)."""
    state = {f"module.{k}": v for k, v in their_state(cfg).items()}
    torch.save({"meta": {"iter": 1234, **meta}, "state_dict": state}, path)
    return path


def test_their_file_converts_and_eval_checkpoint_scores_it(data_samples_infos, tmp_path, capsys):
    cfg = small_official_cfg()
    src = _their_file(tmp_path / "their.pth", cfg)
    out = tmp_path / "converted.pt"
    code, stdout, err = _run(capsys, "convert-official", "--checkpoint", str(src), "--out", str(out), *_sets())
    assert code == 0, err
    assert "biases folded" in stdout and "fixed tensors checked" in stdout
    record = torch.load(out, weights_only=True)["converted_from"]  # what was done, kept in the checkpoint
    assert record["folded"] == ["history_keyframe_time_conv.0.bias", "history_keyframe_cat_conv.0.bias"]
    assert record["checked"] == ["img_view_transformer.depth_net.log_inv_gaussians",
                                 "img_view_transformer.depth_net.bin_centers"]
    from polarbevdet.checkpoint import load_checkpoint

    ckpt = load_checkpoint(out)
    assert ckpt.preset == "paper-r50-polar-official" and ckpt.step == 1234
    from polarbevdet.model.official_keys import official_key

    theirs, mine = their_state(cfg), ckpt.weights(ema=False)
    folded = {"temporal.frame_conv.1.running_mean": "history_keyframe_time_conv.0.bias",
              "temporal.fuse_conv.1.running_mean": "history_keyframe_cat_conv.0.bias"}
    for k, v in mine.items():  # every tensor is theirs, renamed; the two running means are theirs minus the bias
        t = theirs[official_key(k, num_convs=cfg.head.num_convs)]
        expected = t - theirs[folded[k]] if k in folded else t
        torch.testing.assert_close(v, expected.to(v.dtype), rtol=0, atol=0, msg=k)
    assert set(folded) <= set(mine)

    ev = tmp_path / "ev"
    code, stdout, err = _run(capsys, "eval", "--checkpoint", str(out), "--infos", str(data_samples_infos),
                             "--split", "synth_val", "--dataroot", str(DATA_SAMPLES), "--out", str(ev),
                             "--batch-size", "2")
    assert code == 0, err
    summary = json.loads((ev / "metrics_summary.json").read_text())
    assert summary["meta"]["checkpoint"]["preset"] == "paper-r50-polar-official"
    assert 0.0 <= summary["nd_score"] <= 1.0


def test_to_official_then_back_gives_the_same_weights(tmp_path, capsys):
    cfg = small_official_cfg()
    src = _their_file(tmp_path / "their.pth", cfg)
    ours = tmp_path / "ours.pt"
    assert _run(capsys, "convert-official", "--checkpoint", str(src), "--out", str(ours), *_sets())[0] == 0
    back = tmp_path / "back.pth"
    code, stdout, err = _run(capsys, "convert-official", "--to-official", "--checkpoint", str(ours), "--out", str(back))
    assert code == 0, err
    again = tmp_path / "again.pt"
    assert _run(capsys, "convert-official", "--checkpoint", str(back), "--out", str(again), *_sets())[0] == 0
    from polarbevdet.checkpoint import load_checkpoint

    a, b = load_checkpoint(ours).weights(ema=False), load_checkpoint(again).weights(ema=False)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    written = torch.load(back, weights_only=True)
    assert set(written) == {"meta", "state_dict"}
    assert set(written["state_dict"]) == set(their_state(cfg))  # their key list exactly


class _System:
    """A pickle whose loading calls os.system (the classic malicious checkpoint)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_malicious_pickle_is_one_line_exit_2_and_never_runs(tmp_path, capsys):
    marker = tmp_path / "pwned"
    src = tmp_path / "evil.pth"
    torch.save({"meta": {"hook": _System(marker)}, "state_dict": {"a": torch.zeros(1)}}, src)
    out = tmp_path / "out.pt"
    code, _, err = _run(capsys, "convert-official", "--checkpoint", str(src), "--out", str(out), *_sets())
    assert code == 2 and len(err) == 1, err
    assert "system" in err[0] and str(src) in err[0], err
    assert not marker.exists() and not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evil.pth"]  # nothing half-written


def test_a_shape_mismatch_is_one_line_naming_the_key_and_shapes(tmp_path, capsys):
    cfg = small_official_cfg()
    state = their_state(cfg)
    state["pts_bbox_head.shared_conv.conv.weight"] = torch.zeros(3, 3, 3, 3)
    src = tmp_path / "their.pth"
    torch.save({"meta": {}, "state_dict": state}, src)
    out = tmp_path / "out.pt"
    code, _, err = _run(capsys, "convert-official", "--checkpoint", str(src), "--out", str(out), *_sets())
    assert code == 2 and len(err) == 1, err
    assert "pts_bbox_head.shared_conv.conv.weight" in err[0] and "[3, 3, 3, 3]" in err[0], err
    assert not out.exists()


def test_bad_options_fail_before_the_file_is_read(tmp_path, capsys):
    cfg = small_official_cfg()
    src = _their_file(tmp_path / "their.pth", cfg)
    cases = [
        (["--out", str(tmp_path)], "is a folder"),
        (["--out", str(src)], "is the input checkpoint"),
        (["--out", str(tmp_path / "o.pt"), "--preset", "no-such-preset"], "no-such-preset"),
        (["--out", str(tmp_path / "o.pt"), "--no-ema"], "--no-ema goes with --to-official"),
    ]
    for extra, needle in cases:
        code, _, err = _run(capsys, "convert-official", "--checkpoint", str(src), *extra)
        assert code == 2 and len(err) == 1 and needle in err[0], (extra, err)
    code, _, err = _run(capsys, "convert-official", "--checkpoint", str(tmp_path / "missing.pth"), "--out",
                        str(tmp_path / "o.pt"))
    assert code == 2 and len(err) == 1 and "missing.pth" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["their.pth"]

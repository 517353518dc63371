"""`polarbev export` and `polarbev eval --onnx` end to end on data_samples, and their bad input: one line, exit 2,
nothing written."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from noisy_checkpoints import noisy_checkpoint
from tiny_checkpoints import tiny_checkpoint

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")


def _cli(capsys, *args):
    from polarbevdet_cli.main import main

    threads = torch.get_num_threads()
    try:
        code = main(list(args))
    finally:
        torch.set_num_threads(threads)
    cap = capsys.readouterr()
    return code, cap.out, cap.err.strip().splitlines()


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("deploy-cli")


@pytest.fixture(scope="module")
def lenient_config(work):
    """The devkit's detection config with wide distance thresholds and no minimum recall / precision, so that the
    scores of a short-trained model are not all 0 and the metric comparison has something to compare."""
    from polarbevdet.resources import load_resource_json

    cfg = json.loads(json.dumps(load_resource_json("detection_cvpr_2019.json")))  # a copy: the loader caches
    cfg.update(dist_ths=[4.0, 8.0, 16.0, 32.0], dist_th_tp=8.0, min_recall=0.0, min_precision=0.0)
    path = work / "lenient.json"
    path.write_text(json.dumps(cfg))
    return path


def _metrics(folder):
    doc = json.loads((folder / "metrics_summary.json").read_text())
    return doc


@pytest.mark.parametrize("preset, trained", [("tiny-polar", False), ("tiny-temporal-polar", False),
                                             ("tiny-polar", True), ("tiny-temporal-polar", True)])
def test_export_then_eval_onnx_gives_the_checkpoints_metric(preset, trained, work, data_samples_infos,
                                                            lenient_config, capsys):
    if trained:  # `polarbev train` for 3 steps (64 x 160): the user's path from a fresh clone
        ckpt = tiny_checkpoint(preset=preset, infos=data_samples_infos, work=work)
    else:  # spread-out scores: a metric that tells boxes apart
        ckpt = noisy_checkpoint(preset=preset, work=work, sets=("data.image_size=64,160",))
    exp, ev_onnx, ev_ckpt = (work / f"{name}-{preset}-{trained}" for name in ("export", "onnx", "ckpt"))
    code, out, err = _cli(capsys, "export", "--checkpoint", str(ckpt), "--out", str(exp), "--infos",
                          str(data_samples_infos), "--split", "synth_val")
    assert code == 0, err
    assert "verified on" in out
    assert sorted(p.name for p in exp.iterdir()) == [".polarbev-output.json", "export.json", "model.onnx"]
    spec = json.loads((exp / "export.json").read_text())
    assert spec["preset"] == preset and spec["opset"] == 17 and spec["batch"] == 1
    assert max(spec["verification"]["max_abs_diff"].values()) < 1e-4
    assert (spec["temporal"] is not None) == ("temporal" in preset)
    common = ["--infos", str(data_samples_infos), "--split", "synth_val", "--config", str(lenient_config),
              "--distance-bins", "0,20,40"]
    fov = preset == "tiny-temporal-polar" and not trained  # one case scores in the model's grid (--eval-fov grid)
    common += ["--eval-fov", "grid"] if fov else []
    code, out, err = _cli(capsys, "eval", "--onnx", str(exp / "model.onnx"), "--out", str(ev_onnx), *common)
    assert code == 0, err
    assert "ONNX Runtime" in out and "samples/s" in out
    code, _, err = _cli(capsys, "eval", "--checkpoint", str(ckpt), "--out", str(ev_ckpt), "--batch-size", "1", *common)
    assert code == 0, err
    assert sorted(p.name for p in ev_onnx.iterdir()) == sorted(p.name for p in ev_ckpt.iterdir())
    a, b = _metrics(ev_onnx), _metrics(ev_ckpt)
    assert a["meta"]["onnx"]["preset"] == preset and "checkpoint" in b["meta"]
    if fov:  # the export's grid and BEV origin are the checkpoint's: the same field of view, the same GT kept
        fa, fb = a["meta"]["eval_fov"], b["meta"]["eval_fov"]
        assert {k: v for k, v in fa.items() if k != "source"} == {k: v for k, v in fb.items() if k != "source"}
        assert fa["pole"].startswith("each sample's camera centre") and fa["gt_inside"] > 0
    if not trained:
        assert a["nd_score"] > 0.01 and a["mean_ap"] > 0.01
    ra = json.loads((ev_onnx / "results_nusc.json").read_text())["results"]
    rb = json.loads((ev_ckpt / "results_nusc.json").read_text())["results"]
    assert ra.keys() == rb.keys() and all(ra.values())
    if trained:
        # A 3-step model scores its ~300 boxes per sample within 1e-3 of 0.1006 (2e-6 apart on average) and the
        # backends' scores differ by ~3e-8: float rounding orders neighbours and so decides some NMS choices
        # (docs/deploy.md "Parity"). The metric then agrees to about 1e-4, not 1e-6; the boxes nearly one for one.
        assert abs(a["nd_score"] - b["nd_score"]) <= 1e-3 and abs(a["mean_ap"] - b["mean_ap"]) <= 1e-3
        na, nb = sum(map(len, ra.values())), sum(map(len, rb.values()))
        assert abs(na - nb) <= 0.01 * nb, (na, nb)
        return
    assert abs(a["nd_score"] - b["nd_score"]) <= 1e-6 and abs(a["mean_ap"] - b["mean_ap"]) <= 1e-6
    for key in ("tp_errors", "mean_dist_aps"):  # TP errors average matched pairs: a tie swap moves them a little
        for name, value in a[key].items():
            assert value == pytest.approx(b[key][name], abs=1e-3, nan_ok=True), (key, name)
    for token in ra:  # per sample: as many boxes, the same scores
        sa = sorted(x["detection_score"] for x in ra[token])
        sb = sorted(x["detection_score"] for x in rb[token])
        assert len(sa) == len(sb) > 0 and max(abs(x - y) for x, y in zip(sa, sb)) < 1e-5, token


def test_fixed_geometry_export_and_its_calibration_warning(work, data_samples_infos, capsys):
    ckpt = noisy_checkpoint(preset="tiny-polar", work=work, sets=("data.image_size=64,160",))
    exp = work / "export-fixed"
    code, out, err = _cli(capsys, "export", "--checkpoint", str(ckpt), "--out", str(exp), "--fixed-geometry",
                          "--infos", str(data_samples_infos), "--split", "synth_val", "--with-depth")
    assert code == 0, err
    spec = json.loads((exp / "export.json").read_text())
    assert spec["fixed_geometry"]["sample_token"] and "depth" in [t["name"] for t in spec["outputs"]]
    # the training split's calibrations: the same rig, but each frame's own camera-to-ego poses
    code, out, err = _cli(capsys, "eval", "--onnx", str(exp), "--infos", str(data_samples_infos), "--split",
                          "synth_train", "--out", str(work / "ev-fixed"), "--format-only")
    assert code == 0, err
    assert len(err) == 1 and "another calibration than the one baked" in err[0], err


def _bad(capsys, args, expect, out):
    code, _, err = _cli(capsys, *args)
    assert code == 2 and len(err) == 1 and expect in err[0], (code, err)
    assert not out.exists()


@pytest.fixture(scope="module")
def exported(work, data_samples_infos):
    from deploy_cases import export_once

    ckpt = noisy_checkpoint(preset="tiny-polar", work=work, sets=("data.image_size=64,160",))
    temporal = noisy_checkpoint(preset="tiny-temporal-polar", work=work, sets=("data.image_size=64,160",))
    return ckpt, export_once(ckpt, work), export_once(temporal, work)


def test_export_bad_input(exported, work, tmp_path, capsys, monkeypatch):
    ckpt, _, _ = exported
    out = tmp_path / "out"
    base = ["export", "--checkpoint", str(ckpt), "--out", str(out)]
    _bad(capsys, [*base, "--opset", "15"], "--opset 15: expected 16..", out)
    _bad(capsys, [*base, "--batch", "0"], "--batch 0", out)
    _bad(capsys, [*base, "--fixed-geometry"], "--fixed-geometry needs --infos", out)
    _bad(capsys, [*base, "--infos", "x"], "--infos and --split go together", out)
    _bad(capsys, [*base, "--sample", "abc"], "need --infos and --split", out)
    _bad(capsys, ["export", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(out)], "checkpoint not found", out)
    (tmp_path / "torn.pt").write_bytes(b"PK\x03\x04 truncated")
    _bad(capsys, ["export", "--checkpoint", str(tmp_path / "torn.pt"), "--out", str(out)], "not a readable", out)
    _bad(capsys, [*base, "--infos", str(work), "--split", "synth_val"], "no info file for split", out)


def test_a_module_that_does_not_export_is_named(exported, tmp_path, capsys, monkeypatch):
    """An operator without an ONNX translation inside one module: one line naming that module, nothing written."""
    from polarbevdet.model.sae import SpatialAttention

    ckpt, _, _ = exported
    real = SpatialAttention.attention

    def attention(self, x):  # an op the exporter cannot translate, with the same value
        m = real(self, x)
        eye = torch.eye(2, dtype=torch.float64)
        return m + 0.0 * torch.linalg.inv(m[:, 0, :2, :2].double() + eye).float().sum()

    monkeypatch.setattr(SpatialAttention, "attention", attention)
    out = tmp_path / "out"
    _bad(capsys, ["export", "--checkpoint", str(ckpt), "--out", str(out)],
         "cannot export model.sae (SpatialAttention): ", out)


def test_missing_extra_is_one_line(exported, tmp_path, capsys, monkeypatch):
    import importlib

    ckpt, folder, _ = exported
    real = importlib.import_module

    def no_deploy(name, *a, **k):
        if name.split(".")[0] in ("onnx", "onnxruntime"):
            raise ModuleNotFoundError(f"No module named '{name}'")
        return real(name, *a, **k)

    monkeypatch.setattr(importlib, "import_module", no_deploy)
    out = tmp_path / "out"
    _bad(capsys, ["export", "--checkpoint", str(ckpt), "--out", str(out)], 'the `deploy` extra', out)
    _bad(capsys, ["eval", "--onnx", str(folder), "--infos", "x", "--split", "synth_val", "--out", str(out)],
         'pip install -e ".[deploy]"', out)


def test_eval_onnx_bad_input(exported, work, data_samples_infos, tmp_path, capsys):
    ckpt, folder, temporal = exported
    out = tmp_path / "out"
    base = ["--infos", str(data_samples_infos), "--split", "synth_val", "--out", str(out)]
    _bad(capsys, ["eval", "--onnx", str(folder), "--checkpoint", str(ckpt), *base], "give one source", out)
    _bad(capsys, ["eval", "--onnx", str(folder), "--batch-size", "2", *base], "--batch-size needs --checkpoint", out)
    _bad(capsys, ["eval", "--onnx", str(folder), "--no-ema", *base], "--no-ema needs --checkpoint", out)
    _bad(capsys, ["eval", "--onnx", str(folder), "--split", "synth_val", "--out", str(out)], "--onnx needs --infos",
         out)
    _bad(capsys, ["eval", "--onnx", str(tmp_path / "missing.onnx"), *base], "not found", out)
    _bad(capsys, ["eval", "--onnx", str(ckpt), *base], "no export.json beside it", out)  # a checkpoint, not a graph
    broken = tmp_path / "broken"
    shutil.copytree(folder, broken)
    (broken / "export.json").write_text('{"format": "polarbevdet-onnx-export", "schema": 1, "batch": 1}')
    _bad(capsys, ["eval", "--onnx", str(broken / "model.onnx"), *base], "export.json: missing", out)
    (broken / "export.json").write_text("{not json")
    _bad(capsys, ["eval", "--onnx", str(broken), *base], "export.json", out)
    garbage = tmp_path / "garbage"
    shutil.copytree(folder, garbage)
    (garbage / "model.onnx").write_bytes(b"\x08\x01 not a model")
    _bad(capsys, ["eval", "--onnx", str(garbage), *base], "ONNX Runtime cannot load it", out)
    swapped = tmp_path / "swapped"  # export.json of one graph beside the model.onnx of another
    shutil.copytree(folder, swapped)
    shutil.copy(temporal / "model.onnx", swapped / "model.onnx")
    _bad(capsys, ["eval", "--onnx", str(swapped), *base], "are not those of export.json", out)
    no_model = tmp_path / "no-model"
    shutil.copytree(folder, no_model)
    (no_model / "model.onnx").unlink()
    _bad(capsys, ["eval", "--onnx", str(no_model), *base], "its model file model.onnx is missing", out)


def test_runtime_checks_each_frame(exported):
    """A runtime that feeds a wrong tensor hears which, in one line (deploy.onnx_runtime)."""
    import numpy as np

    from polarbevdet.deploy.onnx_runtime import OnnxDetector
    from polarbevdet.errors import UserError

    _, folder, temporal = exported
    det = OnnxDetector(folder)
    good = {t["name"]: np.zeros(t["shape"], dtype=t["dtype"]) for t in det.spec.inputs}
    det.run(good)
    with pytest.raises(UserError, match="'images': expected float32"):
        det.run({**good, "images": good["images"].astype(np.float64)})
    with pytest.raises(UserError, match="'bev_T_cam' .* is missing"):
        det.run({k: v for k, v in good.items() if k != "bev_T_cam"})
    tdet = OnnxDetector(temporal)
    frame = {t["name"]: np.zeros(t["shape"], dtype=t["dtype"]) for t in tdet.spec.inputs
             if not t["name"].startswith("memory_")}
    frame["pix_T_cam"][:] = np.eye(3)
    frame["post_T_img"][:] = np.eye(3)
    frame["bev_T_cam"][:] = np.eye(4)
    frame["global_T_bev"][:] = np.eye(4)
    with pytest.raises(UserError, match="no memory given"):
        tdet.run(frame)  # not a sequence start and no memory
    maps, memory = tdet.run({**frame, "sequence_start": np.ones(1, dtype=bool)})
    assert set(memory) == {name for name, _ in tdet.spec.memory_pairs} and "heatmap" in maps
    tdet.run(frame, memory)

"""BEVDetector assembly: presets build, forward/loss/backward/predict on the real fixture and data_samples/."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import pytest
import torch

from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.data.loading.dataset import DetectionDataset, collate
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.model.config import apply_overrides
from polarbevdet.model.presets import PRESETS, get_preset
from polarbevdet.model.detector import BEVDetector, DetectorOutput, build_model

from conftest import DATA_SAMPLES  # noqa: E402


@pytest.fixture(scope="module")
def real_records(real_a):
    return load_samples(real_a, "v1.0-mini")


def _batch(records, root, cfg, train: bool, n: int = 1):
    ds = DetectionDataset(records[:n], dataroot=root, cfg=cfg, train=train, seed=0)
    return collate([ds[i] for i in range(len(ds))])


def _check_forward_backward(model: BEVDetector, batch, cfg):
    model.train()
    out = model(batch)
    assert isinstance(out, DetectorOutput)
    b = batch.images.shape[0]
    hf, wf = cfg.feature_size
    d = cfg.depth.num_bins
    rows, cols = cfg.grid.build().shape
    assert out.image_features.shape == (b, 6, model.image_neck.out_channels, hf, wf)
    assert out.depth_logits.shape == out.depth_probs.shape == (b, 6, d, hf, wf)
    torch.testing.assert_close(out.depth_probs.sum(2), torch.ones(b, 6, hf, wf))
    assert out.context.shape == (b, 6, cfg.depth.context_channels, hf, wf)
    assert out.bev.shape == (b, cfg.bev_encoder.out_channels, rows, cols)
    assert out.head_out["heatmap"].shape == (b, 10, rows, cols) and out.aux_out is not None
    losses = model.loss(batch, out)
    assert {"loss_depth", "loss_heatmap", "loss_reg", "loss_aux2d_cls"} <= set(losses)
    assert all(torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    for name in ("image_encoder.layer1.0.conv1.weight", "depth_net.depth_conv.weight", "depth_net.camera_fc.weight",
                 "bev_encoder.stages.0.0.conv1.weight", "sae.conv.weight", "head.shared.0.weight",
                 "aux_head.cls.weight"):
        grad = dict(model.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name
    assert all(p.grad is None for p in model.image_encoder.conv1.parameters())  # frozen stem (frozen_stages=0)
    model.eval()
    dets = model.predict(batch)
    assert len(dets) == b and dets[0].boxes.shape[1] == 9 and len(dets[0]) <= cfg.head.top_k
    assert model(batch).aux_out is None  # the 2D branch is training-only
    return losses


@pytest.mark.parametrize("name", ["tiny-polar", "tiny-cartesian"])
def test_tiny_forward_on_real_fixture(name, real_a, real_records):
    torch.manual_seed(0)
    cfg = apply_overrides(get_preset(name), ["image_encoder.frozen_stages=0"])
    model = build_model(cfg)
    _check_forward_backward(model, _batch(real_records, real_a, cfg, train=True), cfg)


@pytest.fixture(scope="module")
def sample_data():
    version = "v1.0-synth"
    if not (DATA_SAMPLES / version).is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"{DATA_SAMPLES / version} is missing")
        pytest.skip("data_samples/ not generated yet")
    return load_samples(DATA_SAMPLES, version)


@pytest.mark.parametrize("name", ["tiny-polar", "tiny-cartesian"])
def test_tiny_forward_on_data_samples(name, sample_data):
    torch.manual_seed(0)
    cfg = apply_overrides(get_preset(name), ["image_encoder.frozen_stages=0"])
    model = build_model(cfg)
    batch = _batch(sample_data, DATA_SAMPLES, cfg, train=True, n=2)
    assert batch.images.shape[:2] == (2, 6)
    losses = _check_forward_backward(model, batch, cfg)
    assert losses["loss_heatmap"] > 0


def test_polar_detector_is_rotation_equivariant(real_a, real_records):
    """Rotating every camera about the ego z axis by k azimuth bins rolls the BEV features and the heatmap by
    exactly k columns (k a multiple of 2^3 for the three stride-2 encoder stages). Camera-aware depth gating sees
    the extrinsics, so it is switched off here; with zero padding at the seam the symmetry breaks."""
    cfg = apply_overrides(get_preset("tiny-polar"), ["depth.camera_aware=false", "aux2d.enabled=false"])
    torch.manual_seed(0)
    model = build_model(cfg).double().eval()
    batch = _batch(real_records, real_a, cfg, train=False)
    batch = dataclasses.replace(batch, images=batch.images.double())
    n_az = cfg.grid.n_azimuth

    def rotated(k):
        a = k * 2 * math.pi / n_az
        rot = torch.eye(4, dtype=torch.float64)
        rot[0, 0] = rot[1, 1] = math.cos(a)
        rot[0, 1], rot[1, 0] = -math.sin(a), math.sin(a)
        g = batch.geometry
        return dataclasses.replace(batch, geometry=CameraGeometry(g.pix_T_cam, g.post_T_img, rot @ g.bev_T_cam))

    with torch.no_grad():
        ref = model(batch)
        assert ref.bev.abs().max() > 0
        for k in (8, -24):
            out = model(rotated(k))
            torch.testing.assert_close(out.bev, torch.roll(ref.bev, k, dims=-1), rtol=1e-9, atol=1e-12)
            torch.testing.assert_close(out.head_out["heatmap"], torch.roll(ref.head_out["heatmap"], k, dims=-1),
                                       rtol=1e-9, atol=1e-12)
        flat = build_model(apply_overrides(cfg, ["grid.circular_azimuth=false"])).double().eval()
        flat.load_state_dict(model.state_dict())
        assert not torch.allclose(flat(rotated(8)).bev, torch.roll(flat(batch).bev, 8, dims=-1), atol=1e-9)


@pytest.mark.parametrize("position", ["none", "before_temporal", "before_bev_encoder", "after_bev_encoder"])
def test_sae_positions_and_optional_heads(position, real_a, real_records):
    cfg = apply_overrides(get_preset("tiny-polar"), [f"sae.position={position}", "head.enabled=false",
                                                     "aux2d.enabled=false"])
    model = build_model(cfg)
    assert (model.sae is None) == (position == "none")
    if position == "after_bev_encoder":
        assert model.sae.conv.in_channels == cfg.bev_encoder.out_channels
    model.train()
    batch = _batch(real_records, real_a, cfg, train=True)
    out = model(batch)
    assert out.head_out is None and out.aux_out is None
    losses = model.loss(batch, out)
    assert set(losses) == {"loss_depth"}
    with pytest.raises(RuntimeError, match="no detection head"):
        model.predict(batch)


def test_depth_loss_weight_and_bad_sae_arguments(real_a, real_records):
    torch.manual_seed(0)
    cfg = apply_overrides(get_preset("tiny-cartesian"), ["aux2d.enabled=false", "head.enabled=false"])
    model = build_model(cfg).eval()
    batch = _batch(real_records, real_a, cfg, train=True)
    with torch.no_grad():
        out = model(batch)
        base = model.loss(batch, out)["loss_depth"]
        model.depth_loss_weight = 6.0
        torch.testing.assert_close(model.loss(batch, out)["loss_depth"], 2 * base)
    with pytest.raises(ValueError, match="sae_position"):
        BEVDetector(image_encoder=model.image_encoder, image_neck=model.image_neck, depth_net=model.depth_net,
                    view_transformer=model.view_transformer, sae=None, sae_position="before_bev_encoder",
                    bev_encoder=model.bev_encoder)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_builds(name):
    """Cheap check for all presets: build on the meta device and push shapes through every stage."""
    cfg = get_preset(name)
    with torch.device("meta"):
        model = build_model(cfg)
        h, w = cfg.data.image_size
        feats = model.extract_image_features(torch.empty(1, 6, 3, h, w))
        bev = torch.empty(1, cfg.depth.context_channels, *cfg.grid.build().shape)
        bev, memory = model.bev_stages(bev, global_T_bev=torch.eye(4, dtype=torch.float64)[None],
                                       timestamps=torch.zeros(1, dtype=torch.int64))
        heads = model.head(bev)
    assert feats.shape == (1, 6, model.image_neck.out_channels, *cfg.feature_size)
    assert heads["heatmap"].shape == (1, 10, *cfg.grid.build().shape)
    assert model.history_frames == cfg.temporal.history_frames and (memory is None) == (not model.is_temporal)
    if name.startswith(("paper-r50", "polarbevdet")):  # the R50 256x704 numbers (r101 runs at 512x1408)
        assert feats.shape == (1, 6, 512, 16, 44) and bev.shape[1] == 256
        assert model.depth_net.depth_conv.out_channels == 102
        n_stereo = sum(p.numel() for p in model.stereo.parameters()) if model.stereo is not None else 0
        n_params = sum(p.numel() for p in model.parameters()) - n_stereo
        if model.stereo is not None:  # the stereo neck: 4 levels to stride 4 (the x8 deconv of 2048 ch: 8.4 M)
            assert 9e6 < n_stereo < 11e6
        if model.is_temporal:  # 16 frames: + fusion convs, BEV encoder at 160 channels
            assert 55e6 < n_params < 65e6
        else:
            assert 40e6 < n_params < 50e6  # R50 trunk 23.5 M + neck, depth net, BEV encoder, heads


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-r50-polar", "paper-r50-cartesian"])
def test_paper_forward_on_real_fixture(name, real_a, real_records):
    """One full forward (batch 1) of the paper presets on CPU: 15-40 s each on a loaded 2-core machine."""
    cfg = get_preset(name)
    model = build_model(cfg).eval()
    batch = _batch(real_records, real_a, cfg, train=False)
    batch = dataclasses.replace(batch, depth_target=DetectionDataset(real_records, dataroot=real_a, cfg=cfg, train=False,
                                                                     with_depth=True)[0].depth_target[None])
    with torch.no_grad():
        out = model(batch)
        losses = model.loss(batch, out)
    rows, cols = cfg.grid.build().shape
    assert out.bev.shape == (1, 256, rows, cols) and out.depth_probs.shape == (1, 6, 102, 16, 44)
    assert all(torch.isfinite(v) for v in losses.values())
    assert len(model.head.decode(out.head_out)) == 1

"""The temporal tiny preset end to end on data_samples/: memory carried over 3 steps with a sequence start."""

from __future__ import annotations

import os

import pytest
import torch

from polarbevdet.data.loading.dataset import DetectionDataset, SampleKey, collate
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.data.loading.sequence_sampler import find_sequences
from polarbevdet.model.presets import get_preset
from polarbevdet.model.detector import build_model
from polarbevdet.model.temporal import TemporalMemory

from conftest import DATA_SAMPLES  # noqa: E402


@pytest.fixture(scope="module")
def sample_data():
    if not (DATA_SAMPLES / "v1.0-synth").is_dir():
        if os.environ.get("CI"):
            pytest.fail("data_samples/ is missing")
        pytest.skip("data_samples/ not generated yet")
    return load_samples(DATA_SAMPLES, "v1.0-synth")


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("name", ["tiny-temporal-polar", "tiny-temporal-cartesian"])
def test_memory_over_three_steps_with_a_sequence_start(name, sample_data, one_thread):
    cfg = get_preset(name)
    cfg.temporal.fused_channels = 48  # unlike the per-frame width: the encoder must take the fusion's output width
    torch.manual_seed(0)
    model = build_model(cfg).train()
    assert model.is_temporal and model.history_frames == 2
    assert model.bev_encoder.stages[0][0].conv1.in_channels == 48 != cfg.temporal.frame_channels
    ds = DetectionDataset(sample_data, dataroot=DATA_SAMPLES, cfg=cfg, train=True, seed=0)
    a, b, c = find_sequences(sample_data)[:3]  # three scenes, each in time order
    steps = [[SampleKey(a[0], 0, True), SampleKey(b[0], 0, True)],
             [SampleKey(a[1], 0, False), SampleKey(b[1], 0, False)],
             [SampleKey(a[2], 0, False), SampleKey(c[0], 0, True)]]  # slot 1 starts a new sequence
    memory = None
    for keys in steps:
        batch = collate([ds[k] for k in keys])
        out = model(batch, memory=memory)
        losses = model.loss(batch, out)
        assert all(torch.isfinite(v) for v in losses.values())
        model.zero_grad()
        sum(losses.values()).backward()
        for p in ("temporal.frame_conv.0.weight", "temporal.fuse_conv.0.weight", "image_encoder.layer1.0.conv1.weight"):
            grad = dict(model.named_parameters())[p].grad
            assert grad is not None and grad.abs().sum() > 0, p
        memory = out.memory
        assert isinstance(memory, TemporalMemory) and not memory.maps.requires_grad
        assert memory.maps.shape == (2, 2, cfg.depth.context_channels, *cfg.grid.build().shape)
    stamp = lambda i: sample_data[int(i)].timestamp  # noqa: E731
    assert memory.timestamps[0].tolist() == [stamp(a[2]), stamp(a[1])] and memory.valid[0].all()
    assert memory.timestamps[1].tolist() == [stamp(c[0])] * 2 and memory.valid[1].tolist() == [True, False]
    torch.testing.assert_close(memory.global_T_bev[1, 0], batch.global_T_bev[1])

    model.eval()
    dets, after = model.predict_step(batch, memory=memory)
    assert len(dets) == 2 and after.timestamps[:, 0].tolist() == batch.timestamps.tolist()
    assert len(model.predict(batch, memory=memory)) == 2
    # warm-up (use_history=False) ignores the memory: the same as starting every slot afresh
    with torch.no_grad():
        fresh = model(batch).head_out["heatmap"]
        warm = model(batch, memory=memory, use_history=False).head_out["heatmap"]
        used = model(batch, memory=memory).head_out["heatmap"]
    torch.testing.assert_close(warm, fresh, rtol=0, atol=0)
    assert not torch.allclose(used[0], fresh[0])  # slot 0 does use its history


def test_single_frame_models_take_no_memory(sample_data):
    cfg = get_preset("tiny-polar")
    model = build_model(cfg).eval()
    assert not model.is_temporal and model.history_frames == 0
    batch = collate([DetectionDataset(sample_data[:1], dataroot=DATA_SAMPLES, cfg=cfg, train=False)[0]])
    with torch.no_grad():
        out = model(batch)
    assert out.memory is None
    memory = TemporalMemory.filled(torch.zeros(1, 32, 16, 64), batch.global_T_bev, batch.timestamps, 1)
    with pytest.raises(ValueError, match="single-frame"):
        model(batch, memory=memory)

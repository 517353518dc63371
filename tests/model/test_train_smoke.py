"""Smoke: both heads train and decode inside the tiny presets.

A few AdamW steps on one `data_samples/` batch drive the total loss (depth + BEV head + 2D auxiliary head)
down by at least half, for the polar and the Cartesian model; `predict` then decodes to BEV boxes that
convert to a valid nuScenes results file. Not the learning proof (that belongs to train/eval).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import pytest
import torch

from conftest import DATA_SAMPLES  # noqa: E402

STEPS = 20


@pytest.fixture(scope="module")
def data_samples():
    from polarbevdet.data.nuscenes.dataroot import detect_version

    if not DATA_SAMPLES.is_dir() or not any(DATA_SAMPLES.iterdir()):
        if os.environ.get("CI"):
            pytest.fail(f"{DATA_SAMPLES} is missing or empty")
        pytest.skip(f"{DATA_SAMPLES} not generated yet")
    return DATA_SAMPLES, detect_version(DATA_SAMPLES)


@pytest.fixture
def one_thread():
    """Small-tensor training loops run 5-10x slower with 2 intra-op threads on a shared 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("preset", ["tiny-polar", "tiny-cartesian"])
def test_a_few_steps_halve_the_total_loss_and_decode(preset, data_samples, tmp_path, one_thread):
    from polarbevdet.data.loading.dataset import DetectionDataset, collate
    from polarbevdet.data.nuscenes.samples import load_samples
    from polarbevdet.eval.results import parse_results_json
    from polarbevdet.model.presets import get_preset
    from polarbevdet.model.detector import build_model
    from polarbevdet.inference.results import batch_to_nuscenes, write_results

    root, version = data_samples
    samples = load_samples(root, version)
    cfg = get_preset(preset)
    ds = DetectionDataset(samples[:2], dataroot=root, cfg=cfg, train=False, with_depth=True)
    batch = collate([ds[i] for i in range(len(ds))])
    assert sum(len(b) for b in batch.gt_boxes) > 0
    torch.manual_seed(0)
    model = build_model(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-7)
    history = []
    for _ in range(STEPS):
        out = model(batch)
        losses = model.loss(batch, out)
        total = sum(losses.values())
        assert math.isfinite(total.item()), {k: v.item() for k, v in losses.items()}
        history.append(total.item())
        opt.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
    assert {"loss_depth", "loss_heatmap", "loss_reg", "loss_aux2d_cls", "loss_aux2d_giou"} <= set(losses)
    assert min(history[-3:]) <= 0.5 * history[0], history

    model.eval()
    dets = model.predict(batch, score_threshold=0.0, top_k=50)
    assert len(dets) == len(batch.sample_tokens)
    assert all(d.boxes.shape[1] == 9 and torch.isfinite(d.boxes[:, :7]).all() for d in dets)
    per_sample = batch_to_nuscenes(dets, sample_tokens=batch.sample_tokens, ego_T_bev=batch.ego_T_bev,
                                   global_T_ego=batch.global_T_ego)
    write_results(tmp_path / "results.json", per_sample)
    doc = parse_results_json(tmp_path / "results.json")
    assert set(doc["results"]) == set(batch.sample_tokens)
    assert all(box["size"][0] > 0 and len(box["rotation"]) == 4 for boxes in doc["results"].values() for box in boxes)

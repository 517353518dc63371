"""The numpy decoder (deploy.decode_numpy + nms_numpy) keeps exactly the boxes of the PyTorch decoder on the same
maps: real model outputs and adversarial ones (exact ties, saturated and non-finite values, the seam, all configs)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from polarbevdet.deploy.decode_numpy import DecodeSpec, decode_maps as decode_numpy, top_k
from polarbevdet.deploy.nms_numpy import rotated_iou_matrix as iou_numpy
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.model.heads.box_coder import make_box_coder
from polarbevdet.model.heads.decode import DecodeConfig, decode_maps as decode_torch, top_k_by_index
from polarbevdet.model.heads.nms import NMSConfig, rotated_iou_matrix as iou_torch

GRIDS = {"polar": PolarGrid(n_azimuth=128, n_radius=32), "cartesian": CartesianGrid(n_x=64, n_y=64),
         # partial azimuth ranges: the authors' Waymo ±0.64π, and one behind the ego across ±π
         "polar-partial": PolarGrid(n_azimuth=128, n_radius=32, theta_min=-0.64 * math.pi, theta_max=0.64 * math.pi),
         "polar-rear": PolarGrid(n_azimuth=64, n_radius=32, theta_min=0.5 * math.pi, theta_max=1.5 * math.pi)}


def _spec(cfg: DecodeConfig) -> DecodeSpec:
    doc = {"score_threshold": cfg.score_threshold, "top_k": cfg.top_k, "post_center_range": cfg.post_center_range,
           "nms": None if cfg.nms is None else dataclasses.asdict(cfg.nms)}
    return DecodeSpec.from_dict(doc)


def _same(torch_dets, numpy_dets) -> None:
    assert len(torch_dets) == len(numpy_dets)
    for t, n in zip(torch_dets, numpy_dets):
        assert len(t) == len(n)
        assert np.array_equal(t.labels.numpy(), n.labels)
        assert np.allclose(t.scores.numpy(), n.scores, atol=1e-6, rtol=0)
        tb = t.boxes.numpy()
        assert np.allclose(tb[:, :6], n.boxes[:, :6], atol=2e-5, rtol=1e-6)
        dyaw = np.remainder(tb[:, 6] - n.boxes[:, 6] + math.pi, 2 * math.pi) - math.pi
        assert np.abs(dyaw).max(initial=0) < 1e-5
        assert np.allclose(tb[:, 7:], n.boxes[:, 7:], atol=2e-5, equal_nan=True)


def _maps(grid, b=2, seed=0, *, ties=True, extremes=True) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    rows, cols = grid.shape
    heat = torch.randn(b, 10, rows, cols, generator=g) * 2 - 1.5
    if ties:  # an empty region: exactly equal logits over a block of cells and classes
        heat[:, 2:5, 5:12, 20:40] = 0.75
        heat[:, 7, :, : cols // 2] = -0.3
    if extremes:
        heat[0, 0, 0, :8] = 40.0  # sigmoid saturates to exactly 1.0 in float32
        heat[1, 1, 3, -3:] = float("-inf")
    maps = {"heatmap": heat, "reg": torch.rand(b, 2, rows, cols, generator=g),
            "height": torch.randn(b, 1, rows, cols, generator=g),
            "dim": torch.randn(b, 3, rows, cols, generator=g) * 0.5,
            "rot": torch.randn(b, 2, rows, cols, generator=g), "vel": torch.randn(b, 2, rows, cols, generator=g) * 3}
    if extremes:
        maps["vel"][0, :, 1, :] = float("nan")  # unknown velocities pass through
        maps["height"][0, 0, 0, 3] = float("inf")  # a non-finite box is dropped
        maps["dim"][1, :, 2, 5] = 60.0  # a huge box (exp(60)) suppresses everything it overlaps
    return maps


CONFIGS = {
    "default": DecodeConfig(),
    "no-nms": DecodeConfig(nms=None),
    "per-class": DecodeConfig(nms=NMSConfig(class_agnostic=False, iou_threshold=0.1)),
    "tight": DecodeConfig(score_threshold=0.5, top_k=50, post_center_range=(-30, -30, -5, 30, 30, 5),
                          nms=NMSConfig(iou_threshold=0.01, pre_max_size=40, post_max_size=20)),
    "all-cells": DecodeConfig(top_k=10**6, score_threshold=0.0),
}


@pytest.mark.parametrize("kind", sorted(GRIDS))
@pytest.mark.parametrize("config", sorted(CONFIGS))
def test_numpy_decoder_keeps_the_torch_decoders_boxes(kind, config):
    grid, cfg = GRIDS[kind], CONFIGS[config]
    for seed in range(2):
        maps = _maps(grid, seed=seed)
        torch_dets = decode_torch(maps, make_box_coder(grid), cfg)
        numpy_dets = decode_numpy({k: v.numpy() for k, v in maps.items()}, grid, _spec(cfg))
        _same(torch_dets, numpy_dets)
        assert sum(len(d) for d in numpy_dets) > 0


def test_ties_have_one_defined_order():
    flat = torch.tensor([[0.5, 0.9, 0.5, 0.9, 0.1, 0.5, 0.9, 0.5]])
    values, idx = top_k_by_index(flat, 5)
    assert idx.tolist() == [[1, 3, 6, 0, 2]]  # equal values by ascending index, ties at the k-th included in order
    assert top_k(flat[0].numpy(), 5).tolist() == [1, 3, 6, 0, 2]
    big = torch.zeros(1, 40000)
    big[0, ::7] = 1.0  # 5715 equal maxima, more than k: the first k by index, whatever torch.topk's internal order
    assert top_k_by_index(big, 500)[1].tolist() == [list(range(0, 3500, 7))]
    assert top_k(big[0].numpy(), 500).tolist() == list(range(0, 3500, 7))


def test_ranking_follows_the_logits_not_the_rounded_sigmoid():
    grid = GRIDS["cartesian"]
    maps = _maps(grid, b=1, seed=5, ties=False, extremes=False)
    maps["heatmap"][0, 3, 10, 10:20] = torch.linspace(30.0, 31.0, 10)  # all sigmoid to 1.0 in float32
    cfg = DecodeConfig(nms=None, top_k=20)
    t = decode_torch(maps, make_box_coder(grid), cfg)[0]
    n = decode_numpy({k: v.numpy() for k, v in maps.items()}, grid, _spec(cfg))[0]
    assert t.scores[:10].eq(1.0).all()
    cols = ((t.boxes[:10, 0] - grid.x_min) / grid.x_step).floor().long().tolist()
    assert cols == list(range(19, 9, -1))  # the strongest logit first although the scores are equal
    _same([t], [n])


def test_numpy_rotated_iou_equals_torch():
    g = torch.Generator().manual_seed(0)
    n = 300
    boxes = torch.cat([torch.rand(n, 2, generator=g) * 20 - 10, torch.rand(n, 2, generator=g) * 4 + 0.2,
                       (torch.rand(n, 1, generator=g) * 2 - 1) * math.pi], dim=1)
    boxes[50:60] = boxes[40:50]  # identical boxes (IoU 1)
    boxes[60:70, 4] = boxes[40:50, 4] + math.pi  # the same rectangles turned by π
    ref = iou_torch(boxes).numpy()
    mine = iou_numpy(boxes.numpy())
    assert np.abs(ref - mine).max() < 2e-5
    assert (mine > 0.1).sum() > n  # overlaps are exercised
    assert np.allclose(np.diag(mine), 1.0, atol=1e-5)

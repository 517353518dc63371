"""Each switch of the exact-official preset does what the authors' code does (docs/model.md, "Where we differ"):
DCNv2 in the depth net, the conv shortcuts, FPN align_corners, the SAE clamp, floor depth bins, NaN velocity."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.geometry.grids import PolarGrid
from polarbevdet.model.bev_encoder import BEVBasicBlock, BEVEncoder, BEVPreprocess
from polarbevdet.model.circular import upsample_bev
from polarbevdet.model.config import apply_overrides
from polarbevdet.model.presets import get_preset
from polarbevdet.model.deform_conv import ModulatedDeformConv2d
from polarbevdet.model.depth_net import DepthNet, depth_loss
from polarbevdet.model.detector import build_model
from polarbevdet.model.frustum import DepthBins, reference_rig_geometry
from polarbevdet.model.heads.center_head import CenterHead


def test_depth_net_dcn_at_init_is_the_plain_conv_up_to_the_half_mask():
    """dcn=True with zero offsets: mask sigmoid(0) = 0.5, so weights 2·w reproduce the plain conv's output."""
    torch.manual_seed(0)
    plain = DepthNet(in_channels=24, mid_channels=16, context_channels=8, num_bins=10, num_res_blocks=1).eval()
    dcn = DepthNet(in_channels=24, mid_channels=16, context_channels=8, num_bins=10, num_res_blocks=1, dcn=True).eval()
    assert isinstance(dcn.refine[0], ModulatedDeformConv2d)
    state = plain.state_dict()
    state["refine.0.weight"] = 2 * state["refine.0.weight"]
    missing, unexpected = dcn.load_state_dict(state, strict=False)
    assert sorted(missing) == ["refine.0.conv_offset.bias", "refine.0.conv_offset.weight"] and not unexpected
    geometry = reference_rig_geometry(1, image_size=(64, 176)).to(torch.float32)
    x = torch.randn(1, 6, 24, 4, 11)
    (lp, cp), (ld, cd) = plain(x, geometry), dcn(x, geometry)
    torch.testing.assert_close(ld, lp, rtol=1e-4, atol=1e-4)
    assert torch.equal(cd, cp)
    # and the offsets and the mask learn: the offset conv gets a gradient through the depth logits
    dcn.train()
    ld, _ = dcn(x, geometry)
    ld.square().sum().backward()
    g = dcn.refine[0].conv_offset.weight.grad
    assert g is not None and float(g[:18].abs().sum()) > 0 and float(g[18:].abs().sum()) > 0


def test_first_block_conv_shortcut_is_a_biased_3x3_conv_on_the_residual():
    torch.manual_seed(1)
    net = DepthNet(in_channels=8, mid_channels=8, context_channels=4, num_bins=5, num_res_blocks=2,
                   camera_aware=False, first_block_conv_shortcut=True).eval()
    blk = net.res_blocks[0]
    assert isinstance(blk.downsample, torch.nn.Conv2d) and blk.downsample.kernel_size == (3, 3)
    assert blk.downsample.bias is not None and net.res_blocks[1].downsample is None
    with torch.no_grad():  # residual branch -> 0, shortcut -> identity kernel + bias: block(x) = relu(x + b)
        blk.bn2.weight.zero_()
        blk.bn2.bias.zero_()
        blk.downsample.weight.zero_()
        for c in range(8):
            blk.downsample.weight[c, c, 1, 1] = 1.0
        blk.downsample.bias.fill_(0.25)
    x = torch.randn(2, 8, 5, 7)
    torch.testing.assert_close(blk(x), torch.relu(x + 0.25))


def test_pre_process_conv_shortcut_and_embed_bias():
    pre = BEVPreprocess(channels=8, num_blocks=2, first_conv_shortcut=True, embed_bias=True, circular_azimuth=True)
    assert pre.blocks[0].downsample is not None and pre.blocks[1].downsample is None
    assert pre.blocks[0].downsample.bias is not None and pre.embed[0][0].bias is not None
    default = BEVPreprocess(channels=8, num_blocks=2)
    assert default.blocks[0].downsample is None and default.embed[0][0].bias is None
    blk = BEVBasicBlock(in_channels=4, channels=4, conv_shortcut=True, circular_azimuth=True).eval()
    with torch.no_grad():
        blk.bn2.weight.zero_()
        blk.downsample.weight.zero_()
        for c in range(4):
            blk.downsample.weight[c, c, 1, 1] = 1.0
        blk.downsample.bias.fill_(-0.5)
    x = torch.randn(1, 4, 6, 16)
    torch.testing.assert_close(blk(x), torch.relu(x - 0.5))
    # a circular conv shortcut stays roll-equivariant
    torch.testing.assert_close(blk(torch.roll(x, 3, dims=-1)), torch.roll(blk(x), 3, dims=-1))


def test_fpn_align_corners_is_the_official_interpolation():
    torch.manual_seed(2)
    x = torch.randn(1, 3, 4, 8)
    up = upsample_bev(x, 4, circular_azimuth=False, align_corners=True)
    torch.testing.assert_close(up, F.interpolate(x, scale_factor=4, mode="bilinear", align_corners=True))
    # corners are kept exactly (align_corners=True), which align_corners=False does not do
    assert torch.equal(up[..., 0, 0], x[..., 0, 0]) and torch.equal(up[..., -1, -1], x[..., -1, -1])
    off = upsample_bev(x, 4, circular_azimuth=False)
    assert float((up - off).abs().max()) > 0.05
    enc_t = BEVEncoder(in_channels=4, layers=(1, 1), neck_mid_channels=8, out_channels=8, circular_azimuth=False,
                       align_corners=True).eval()
    enc_f = BEVEncoder(in_channels=4, layers=(1, 1), neck_mid_channels=8, out_channels=8,
                       circular_azimuth=False).eval()
    enc_f.load_state_dict(enc_t.state_dict())
    bev = torch.randn(1, 4, 16, 32)
    assert enc_t(bev).shape == enc_f(bev).shape == (1, 8, 16, 32)
    assert not torch.allclose(enc_t(bev), enc_f(bev))
    with pytest.raises(ValueError, match="align_corners"):
        BEVEncoder(in_channels=4, layers=(1, 1), circular_azimuth=True, align_corners=True)


def test_sae_clamp_bounds_reach_the_model():
    cfg = apply_overrides(get_preset("tiny-polar"), ["sae.clamp_eps=1e-4"])
    sae = build_model(cfg).sae.eval()
    assert sae.clamp_eps == 1e-4
    with torch.no_grad():
        sae.out.weight.zero_()
    x = torch.randn(1, cfg.depth.context_channels, 16, 64)
    for logit, expect in ((-math.inf, 1e-4), (math.inf, 1 - 1e-4), (-50.0, 1e-4), (50.0, 1 - 1e-4)):
        with torch.no_grad():
            sae.out.bias.fill_(logit)
            m = sae.attention(x)
        assert float(m.min()) == pytest.approx(expect) and float(m.max()) == pytest.approx(expect)
    assert build_model(get_preset("tiny-polar")).sae.clamp_eps == 0.0


def test_floor_rounding_moves_the_depth_target_down_half_a_bin():
    """Depth 3.2 m with 1 m bins from 1 m: nearest -> bin 2 (frustum depth 3), floor -> bin 2 too; 3.7 m:
    nearest -> bin 3 (4 m), floor -> bin 2 (3 m). The loss of a prediction on bin 2 follows."""
    bins = DepthBins(1.0, 6.0, 1.0)
    depth = torch.tensor([[[[3.2, 3.7, 1.0, 0.6]]]])  # B, N, Hf, Wf
    assert bins.bin_index(depth, "nearest").tolist() == [[[[2, 3, 0, 0]]]]
    assert bins.bin_index(depth, "floor").tolist() == [[[[2, 2, 0, -1]]]]
    probs = F.one_hot(torch.tensor([2, 2, 0, 0]), 5).float().T.reshape(1, 1, 5, 1, 4).clamp(1e-6, 1 - 1e-6)
    assert float(depth_loss(probs, depth, bins=bins, rounding="floor")) < 1e-3
    assert float(depth_loss(probs, depth, bins=bins, rounding="nearest")) > 5.0
    model = build_model(apply_overrides(get_preset("tiny-polar"), ["depth.target_rounding=floor"]))
    assert model.depth_rounding == "floor"


def test_nan_velocity_zero_trains_unknown_velocity_as_zero(real_a):
    """The real fixture has no prev/next annotation, so the devkit's GT velocity is NaN for every box."""
    from polarbevdet.data.loading.dataset import DetectionDataset

    rec = load_samples(real_a, "v1.0-mini")
    base = get_preset("tiny-polar")
    ignore = DetectionDataset(rec, dataroot=real_a, cfg=base, train=False)[0]
    zero = DetectionDataset(rec, dataroot=real_a, cfg=apply_overrides(base, ["data.nan_velocity=zero"]),
                            train=False)[0]
    assert torch.isnan(ignore.gt_boxes[:, 7:]).all() and len(ignore.gt_boxes) > 20
    assert torch.equal(zero.gt_boxes[:, :7], ignore.gt_boxes[:, :7])
    assert torch.equal(zero.gt_boxes[:, 7:], torch.zeros_like(zero.gt_boxes[:, 7:]))
    # in the head: NaN is left out of the velocity loss, zero is a target (|pred - 0|)
    grid = PolarGrid(n_azimuth=64, n_radius=16)
    head = CenterHead(in_channels=8, grid=grid)
    rows, cols = grid.shape
    preds = {k: torch.full((1, c, rows, cols), 0.5) for k, c in (("heatmap", 10), ("reg", 2), ("height", 1),
                                                                     ("dim", 3), ("rot", 2), ("vel", 2))}
    boxes, labels = ignore.gt_boxes, ignore.gt_labels
    assert float(head.loss(preds, [boxes], [labels])["loss_vel"]) == 0.0
    assert float(head.loss(preds, [zero.gt_boxes], [labels])["loss_vel"]) > 0.5


@pytest.mark.parametrize("base", ["tiny-temporal-polar",
                                  pytest.param("tiny-temporal-cartesian", marks=pytest.mark.slow)])
def test_all_official_switches_together_train_two_steps(base, real_a):
    """official_switches on a tiny temporal model (DCN included): two training steps with memory on the real
    fixture (augmented), finite losses, gradients into the DCN offsets, the occlusion-filtered 2D targets."""
    from polarbevdet.data.loading.dataset import DetectionDataset, collate
    from polarbevdet.model.presets import official_switches

    torch.manual_seed(0)
    cfg = official_switches(get_preset(base))
    assert cfg.depth.dcn and not cfg.grid.circular and cfg.bev_encoder.fpn_align_corners
    model = build_model(cfg).train()
    ds = DetectionDataset(load_samples(real_a, "v1.0-mini"), dataroot=real_a, cfg=cfg, train=True, seed=0)
    batch = collate([ds[0]])
    assert torch.equal(batch.gt_boxes[0][:, 7:], torch.zeros_like(batch.gt_boxes[0][:, 7:]))  # NaN -> 0
    memory = None
    for _ in range(2):
        model.zero_grad()
        out = model(batch, memory=memory)
        losses = model.loss(batch, out)
        assert losses["loss_vel"] > 0 and all(torch.isfinite(v) for v in losses.values())
        sum(losses.values()).backward()
        memory = out.memory
    offset_grad = model.depth_net.refine[0].conv_offset.weight.grad
    assert offset_grad is not None and float(offset_grad.abs().sum()) > 0
    tg = model.aux_head.targets(batch.gt_boxes, batch.gt_labels, batch.geometry, tuple(batch.images.shape[-2:]))
    plain = [len(t) for t in build_model(get_preset(base)).aux_head.targets(
        batch.gt_boxes, batch.gt_labels, batch.geometry, tuple(batch.images.shape[-2:]))[0]]
    assert sum(len(t) for t in tg[0]) < sum(plain)  # occluded boxes are gone

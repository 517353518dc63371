"""`model.official_checkpoint`: the authors' state dicts <-> ours, proved without their weights.

- the fold: their temporal 1x1 conv bias before a BatchNorm, folded into our running mean, gives their output in eval
  mode (their module written here from their definition); dropping the bias instead would shift it by γ·b/σ;
- their fixed tensors, computed as their code does, equal ours; a config whose tensors differ is an error naming the
  field;
- nesting, `module.` prefixes, `ema_*` buffers (ignored, EMA-only, `ema_buffers`), one-line mismatch errors;
- (a) ours -> their layout -> ours is the identity, so the outputs on a real frame are identical;
- (b) the full `paper-r50-polar-official` key list of their module definitions — the mmdet ResNet-50, SECOND-FPN and
  CenterHead names enumerated here, independently of `official_key` — converts with no missing or unexpected key.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from official_cases import SMALL_OFFICIAL, real_frames, run_frames, small_official_cfg, their_fixed_tensors, their_state
from noisy_checkpoints import perturb
from polarbevdet.errors import UserError
from polarbevdet.model.config import apply_overrides
from polarbevdet.model.presets import get_preset
from polarbevdet.model.detector import build_model
from polarbevdet.model.official_checkpoint import (
    FIXED_TENSORS,
    fixed_tensors,
    fold_bias,
    from_official,
    select_weights,
    to_official,
    unnest,
)
from polarbevdet.model.official_keys import official_state_dict_spec
from polarbevdet.model.temporal.fusion import TemporalFusion
from polarbevdet.geometry.grids import PolarGrid


def _convert(theirs, cfg, model=None):
    model = model if model is not None else build_model(cfg)
    return from_official(theirs, model.state_dict(), cfg, source="theirs.pth", preset="small")


# ----------------------------------------------------------------------------------------------- the fold
def test_folding_the_conv_bias_into_the_running_mean_gives_their_output():
    torch.manual_seed(0)
    theirs = nn.Sequential(nn.Conv2d(5, 4, 1, bias=True), nn.BatchNorm2d(4), nn.ReLU())  # their time conv
    with torch.no_grad():
        theirs[0].bias.copy_(torch.randn(4) * 2)
        theirs[1].running_mean.copy_(torch.randn(4))
        theirs[1].running_var.copy_(torch.rand(4) + 0.1)
        theirs[1].weight.copy_(torch.randn(4))
    ours = nn.Sequential(nn.Conv2d(5, 4, 1, bias=False), nn.BatchNorm2d(4), nn.ReLU())
    state = {k: v.clone() for k, v in theirs.state_dict().items() if k != "0.bias"}
    dropped = nn.Sequential(nn.Conv2d(5, 4, 1, bias=False), nn.BatchNorm2d(4), nn.ReLU()).eval()
    dropped.load_state_dict(state)
    state["1.running_mean"] = fold_bias(state["1.running_mean"], theirs[0].bias.detach())
    ours.load_state_dict(state)
    x = torch.randn(2, 5, 6, 7)
    theirs.eval(), ours.eval()
    torch.testing.assert_close(ours(x), theirs(x), rtol=1e-5, atol=1e-5)
    # dropping the bias instead shifts the pre-ReLU output by γ·b/σ
    pre_t, pre_d = theirs[1](theirs[0](x)), dropped[1](dropped[0](x))
    shift = (theirs[1].weight * theirs[0].bias / torch.sqrt(theirs[1].running_var + theirs[1].eps)).detach()
    torch.testing.assert_close(pre_t - pre_d, shift.view(1, 4, 1, 1).expand_as(pre_t), rtol=1e-4, atol=1e-4)
    assert float(shift.abs().max()) > 0.5


def test_the_temporal_fusion_after_conversion_is_their_fuse_history():
    """Our TemporalFusion with converted weights = their two convs (biases included) on the same frames."""
    torch.manual_seed(1)
    c, t, fused = 6, 2, 8
    time_conv = nn.Sequential(nn.Conv2d(c + 1, c, 1), nn.BatchNorm2d(c), nn.ReLU())
    cat_conv = nn.Sequential(nn.Conv2d(c * (t + 1), fused, 1), nn.BatchNorm2d(fused), nn.ReLU())
    for m in (time_conv, cat_conv):
        with torch.no_grad():
            m[0].bias.copy_(torch.randn_like(m[0].bias))
            m[1].running_mean.copy_(torch.randn_like(m[1].running_mean))
            m[1].running_var.copy_(torch.rand_like(m[1].running_var) + 0.2)
        m.eval()
    ours = TemporalFusion(grid=PolarGrid(n_azimuth=16, n_radius=4), in_channels=c, history_frames=t,
                          frame_channels=c, fused_channels=fused, circular_azimuth=False).eval()
    state = {}
    for mine, m in (("frame_conv", time_conv), ("fuse_conv", cat_conv)):
        for k, v in m.state_dict().items():
            if k != "0.bias":
                state[f"{mine}.{k}"] = v.clone()
        state[f"{mine}.1.running_mean"] = fold_bias(m[1].running_mean, m[0].bias.detach())
    ours.load_state_dict(state)
    bev, aligned = torch.randn(1, c, 4, 16), torch.randn(1, t, c, 4, 16)
    now = torch.tensor([2_000_000])
    stamps = torch.tensor([[1_500_000, 1_000_000]])
    got = ours.fuse_frames(bev, aligned, now, stamps)
    frames = torch.cat([bev.unsqueeze(1), aligned], dim=1)  # their feats_cat as (B, 1 + T, C, H, W)
    times = torch.tensor([0.0, 0.5, 1.0]).view(1, 3, 1, 1, 1).expand(1, 3, 1, 4, 16)
    x = time_conv(torch.cat([frames, times], dim=2).reshape(3, c + 1, 4, 16)).reshape(1, 3 * c, 4, 16)
    torch.testing.assert_close(got, cat_conv(x), rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------------ fixed tensors
def test_their_fixed_tensors_equal_ours_for_the_paper_config():
    cfg = get_preset("paper-r50-polar-official")
    table, centres = their_fixed_tensors(102, 2.0, 1.0, 52.0, 0.5)
    ours = fixed_tensors(cfg)
    torch.testing.assert_close(ours[FIXED_TENSORS[0]], table, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ours[FIXED_TENSORS[1]], centres, rtol=0, atol=1e-6)


def test_fixed_tensors_are_checked_not_ignored():
    cfg = small_official_cfg()
    theirs = their_state(cfg)
    conv = _convert(theirs, cfg)
    assert conv.checked == list(FIXED_TENSORS) and len(conv.folded) == 2
    for ours, t in (("frame_conv", "time_conv"), ("fuse_conv", "cat_conv")):  # the biases are folded, not dropped
        expect = theirs[f"history_keyframe_{t}.1.running_mean"] - theirs[f"history_keyframe_{t}.0.bias"]
        assert torch.equal(conv.state[f"temporal.{ours}.1.running_mean"], expect)
    wrong = dict(theirs)
    wrong[FIXED_TENSORS[0]] = their_fixed_tensors(cfg.depth.num_bins, 3.0, 1.0, 52.0, 2.0)[0]  # their sigma 3
    with pytest.raises(UserError, match="log_inv_gaussians differs .* stereo.sigma"):
        _convert(wrong, cfg)
    nearest = small_official_cfg("depth.target_rounding=nearest")  # our bin centres: half a bin lower than theirs
    with pytest.raises(UserError, match="bin_centers differs .* depth.target_rounding=floor"):
        _convert(theirs, nearest)


# ------------------------------------------------------------------------------------ reading and errors
def test_nesting_and_prefixes():
    w = {"a.weight": torch.ones(1)}
    assert unnest({"meta": {}, "state_dict": {"module." + k: v for k, v in w.items()}}, source="f") == w
    assert unnest({"model": w}, source="f") == w and unnest(w, source="f") == w
    with pytest.raises(UserError, match="not tensors"):
        unnest({"state_dict": {"a": 1}}, source="f")
    with pytest.raises(UserError, match="polarbev checkpoint already"):
        unnest({"format": "polarbevdet-checkpoint", "model": w}, source="f")
    with pytest.raises(UserError, match="no state dict"):
        unnest({"meta": {}}, source="f")


def test_ema_buffers():
    w, e = torch.zeros(2), torch.ones(2)
    both = {"head.conv.weight": w, "ema_head_conv_weight": e, "head.bn.running_mean": w}
    regular, notes = select_weights(both, ["head.conv.weight", "head.bn.running_mean"])
    assert torch.equal(regular["head.conv.weight"], w) and "ema_" not in "".join(regular) and "ignored" in notes[0]
    swapped, notes = select_weights(both, ["head.conv.weight", "head.bn.running_mean"], ema_buffers=True)
    assert torch.equal(swapped["head.conv.weight"], e) and torch.equal(swapped["head.bn.running_mean"], w)
    only, notes = select_weights({"ema_head_conv_weight": e}, ["head.conv.weight"])
    assert torch.equal(only["head.conv.weight"], e) and notes[0].startswith("EMA-only file")
    with pytest.raises(UserError, match="no ema_"):
        select_weights({"head.conv.weight": w}, ["head.conv.weight"], ema_buffers=True)


def test_a_mismatch_is_one_line_naming_the_first_keys_and_shapes():
    cfg = small_official_cfg()
    theirs = their_state(cfg)
    del theirs["pts_bbox_head.shared_conv.conv.weight"]
    theirs["seg_head.seg_conv.0.weight"] = torch.zeros(3, 3, 3, 3)
    theirs["extra.thing"] = torch.zeros(5)
    with pytest.raises(UserError) as err:
        _convert(theirs, cfg)
    msg = str(err.value)
    assert "\n" not in msg and "does not fit preset small" in msg
    assert "pts_bbox_head.shared_conv.conv.weight for head.shared.0.weight [16, 32, 3, 3]" in msg
    assert "extra.thing [5]" in msg and "seg_head.seg_conv.0.weight: theirs [3, 3, 3, 3], ours [16, 32, 3, 3]" in msg


# -------------------------------------------------------------------------------------------- (a) and (b)
def test_round_trip_ours_theirs_ours_is_the_identity(real_a):
    cfg = small_official_cfg()
    torch.manual_seed(0)
    model = perturb(build_model(cfg).eval(), seed=3)
    theirs = to_official(model.state_dict(), cfg)
    assert set(theirs) == set(official_state_dict_spec(cfg))  # their whole key list, nothing else
    back = _convert(theirs, cfg).state
    mine = model.state_dict()
    assert back.keys() == mine.keys() and all(torch.equal(back[k], mine[k]) for k in mine)
    again = build_model(cfg).eval()
    again.load_state_dict(back)
    frames = real_frames(cfg, real_a)
    for a, b in zip(run_frames(model, frames), run_frames(again, frames)):
        for k in a.head_out:
            assert torch.equal(a.head_out[k], b.head_out[k]), k


def _bn(prefix: str, c: int) -> dict:
    return {f"{prefix}.{n}": ((c,) if n != "num_batches_tracked" else ()) for n in
            ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")}


def _mmdet_resnet50() -> dict:
    """mmdet's ResNet-50 (Bottleneck, style pytorch) state-dict names, from its definition."""
    out = {"img_backbone.conv1.weight": (64, 3, 7, 7), **_bn("img_backbone.bn1", 64)}
    cin = 64
    for stage, (blocks, planes) in enumerate(zip((3, 4, 6, 3), (64, 128, 256, 512)), start=1):
        for b in range(blocks):
            p = f"img_backbone.layer{stage}.{b}"
            out.update({f"{p}.conv1.weight": (planes, cin, 1, 1), **_bn(f"{p}.bn1", planes),
                        f"{p}.conv2.weight": (planes, planes, 3, 3), **_bn(f"{p}.bn2", planes),
                        f"{p}.conv3.weight": (planes * 4, planes, 1, 1), **_bn(f"{p}.bn3", planes * 4)})
            if b == 0:
                out.update({f"{p}.downsample.0.weight": (planes * 4, cin, 1, 1), **_bn(f"{p}.downsample.1", planes * 4)})
            cin = planes * 4
    return out


def _second_fpn(prefix: str, strides, out_channels: int) -> dict:
    """SECONDFPN's deblocks: a deconv (in, out, s, s) for stride s >= 1, else a conv (out, in, 1/s, 1/s); BN."""
    out = {}
    for i, (cin, s) in enumerate(zip((256, 512, 1024, 2048), strides)):
        k = int(s) if s >= 1 else int(round(1 / s))
        out[f"{prefix}.deblocks.{i}.0.weight"] = (cin, out_channels, k, k) if s >= 1 else (out_channels, cin, k, k)
        out.update(_bn(f"{prefix}.deblocks.{i}.1", out_channels))
    return out


def _center_head() -> dict:
    """Polar_CenterHead: shared ConvModule 256 -> 64, one SeparateHead (ConvModule + final 3x3 conv per output)."""
    out = {"pts_bbox_head.shared_conv.conv.weight": (64, 256, 3, 3), **_bn("pts_bbox_head.shared_conv.bn", 64)}
    for name, n in (("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2), ("heatmap", 10)):
        p = f"pts_bbox_head.task_heads.0.{name}"
        out.update({f"{p}.0.conv.weight": (64, 64, 3, 3), **_bn(f"{p}.0.bn", 64), f"{p}.1.weight": (n, 64, 3, 3),
                    f"{p}.1.bias": (n,)})
    return out


def test_the_full_key_list_of_their_modules_converts_with_nothing_missing_or_unexpected():
    cfg = apply_overrides(get_preset("paper-r50-polar-official"), ["data.image_size=128,352"])  # sizes: unchanged
    spec = official_state_dict_spec(cfg)
    independent = {**_mmdet_resnet50(), **_second_fpn("img_neck", (0.25, 0.5, 1, 2), 128),
                   **_second_fpn("stereo_neck", (1, 2, 4, 8), 64), **_center_head()}
    prefixes = ("img_backbone.", "img_neck.", "stereo_neck.deblocks.", "pts_bbox_head.")
    assert independent == {k: s for k, s in spec.items() if k.startswith(prefixes)}  # the two readings agree
    names = {**{k: s for k, s in spec.items() if not k.startswith(prefixes)}, **independent}
    theirs = {k: torch.empty(s, device="meta") for k, s in names.items() if k not in FIXED_TENSORS}
    theirs.update(zip(FIXED_TENSORS, their_fixed_tensors(102, 2.0, 1.0, 52.0, 0.5)))
    model = build_model(cfg)
    conv = _convert(theirs, cfg, model)  # raises on any missing, unexpected or misshapen key
    template = model.state_dict()
    assert conv.state.keys() == template.keys() and len(conv.folded) == 2 and len(conv.checked) == 2
    assert all(tuple(conv.state[k].shape) == tuple(v.shape) for k, v in template.items())
    assert len(names) == len(template) + 4  # + the two folded biases and the two fixed tensors


def test_small_official_overrides_keep_every_switch():
    from polarbevdet.model.config import config_to_dict

    small, full = config_to_dict(small_official_cfg()), config_to_dict(get_preset("paper-r50-polar-official"))
    changed = {f"{s}.{k}" for s in full if isinstance(full[s], dict) for k in full[s] if small[s][k] != full[s][k]}
    assert changed == {o.split("=")[0] for o in SMALL_OFFICIAL} - {"image_encoder.pretrained"}

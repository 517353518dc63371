"""The exact-official presets and the authors' parameter keys (`polarbevdet.model.official_keys`); the R101 presets.

- `paper-r50-polar-official` / `-cartesian-official` switch every documented difference to the authors' value;
- their state dict maps key by key onto the authors' key list (rebuilt from their module definitions, with
  shapes): the only differences are `DOCUMENTED_DIFFERENCES`, each of which actually occurs;
- a state dict made from the authors' key list alone (random tensors of their shapes) loads strictly into ours;
- configs saved before these switches existed load with the old behaviour (old checkpoints keep their keys).
"""

from __future__ import annotations

import pytest
import torch

from polarbevdet.errors import UserError
from polarbevdet.model.config import apply_overrides, config_from_dict, config_to_dict, validate_config
from polarbevdet.model.presets import PRESETS, get_preset
from polarbevdet.model.detector import build_model
from polarbevdet.model.official_keys import (
    DOCUMENTED_DIFFERENCES,
    key_diff,
    load_official_state_dict,
    official_key,
    official_state_dict_spec,
)

# field -> (official value, our default-preset value); the table in docs/model.md lists the same keys
OFFICIAL_VALUES = {
    "view_transformer.frustum_placement": ("official", "centre"),
    "depth.target_rounding": ("floor", "nearest"),
    "depth.dcn": (True, True),
    "depth.first_block_conv_shortcut": (True, False),
    "grid.circular_azimuth": (False, True),
    "bev_encoder.fpn_align_corners": (True, False),
    "bev_encoder.pre_conv_shortcut": (True, False),
    "bev_encoder.embed_bias": (True, False),
    "sae.clamp_eps": (1e-4, 0.0),
    "aux2d.min_visible": (1e-6, 0.0),
    "aux2d.occlusion_stride": (1, 8),
    "aux2d.occlusion_keep_farthest": (True, False),
    "aux2d.tower_bias": (True, False),
    "data.nan_velocity": ("zero", "ignore"),
    "temporal.align_mode": ("recursive", "direct"),
    "stereo.start_mode": ("self", "skip"),
    "stereo.pixel_grid": ("official", "centre"),
    "temporal.sample_positions": ("edge", "centre"),
    "temporal.outer_padding": ("zeros", "inside"),
    "temporal.time_channel": ("frames", "timestamps"),
    "view_transformer.binning": ("truncate", "floor"),
    "image_encoder.channel_order": ("bgr", "rgb"),
    "data.image_aug_matrix": ("official", "exact"),
}


def _get(cfg, dotted: str):
    section, name = dotted.split(".")
    return getattr(getattr(cfg, section), name)


def _shapes(model) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


@pytest.fixture(scope="module")
def official_polar():
    cfg = get_preset("paper-r50-polar-official")
    return cfg, build_model(cfg)


@pytest.mark.parametrize("name,base", [("paper-r50-polar-official", "polarbevdet-r50"),
                                       ("paper-r50-cartesian-official", "polarbevdet-r50-cartesian")])
def test_official_presets_switch_every_documented_difference(name, base):
    cfg, default = get_preset(name), get_preset(base)
    for key, (official, ours) in OFFICIAL_VALUES.items():
        assert _get(cfg, key) == official, key
        assert _get(default, key) == ours, key
    # nothing else differs from the temporal paper preset
    got, ref = config_to_dict(cfg), config_to_dict(default)
    changed = {f"{s}.{k}" for s in ref if isinstance(ref[s], dict) for k in ref[s] if got[s][k] != ref[s][k]}
    assert changed == {k for k, (o, d) in OFFICIAL_VALUES.items() if o != d}
    assert cfg.temporal.history_frames == 16 and cfg.temporal.fused_channels == 160  # history_cat_num, 160 ch


def test_official_key_diff_is_exactly_the_documented_set(official_polar):
    cfg, model = official_polar
    diff = key_diff(_shapes(model), cfg)
    assert diff.undocumented() == []
    assert diff.shape_mismatch == [] and diff.ours_only == []
    # every documented difference occurs (the list is not stale)
    for pattern in DOCUMENTED_DIFFERENCES:
        hits = [k for k in diff.theirs_only if k == pattern or (pattern.endswith("*") and k.startswith(pattern[:-1]))]
        assert hits, pattern
    spec = official_state_dict_spec(cfg)
    n_params = sum(torch.Size(s).numel() for k, s in spec.items() if k not in diff.theirs_only)
    assert len(spec) - len(diff.theirs_only) == len(model.state_dict())
    assert n_params == sum(v.numel() for v in model.state_dict().values())


def test_the_authors_key_list_carries_the_numbers_of_the_facts():
    """Shapes of the rebuilt list checked against the facts' numbers (§2), independently of our model."""
    spec = official_state_dict_spec(get_preset("paper-r50-polar-official"))
    dn = "img_view_transformer.depth_net"
    assert spec[f"{dn}.featnet.weight"] == (80, 512, 1, 1) and spec[f"{dn}.se.input_conv.weight"] == (256, 512, 1, 1)
    assert spec[f"{dn}.se.fc.1.weight"] == (256, 33) and spec[f"{dn}.depthnet.weight"] == (102, 256, 1, 1)
    assert spec[f"{dn}.dcn.0.conv_offset.weight"] == (27, 256, 3, 3)  # 3 x 9 taps: Δrow, Δcol, mask
    assert len({k.split(".")[5] for k in spec if k.startswith(f"{dn}.extra_depthnet.layers.0.")}) == 3  # 3 blocks
    assert spec["img_neck.deblocks.3.0.weight"] == (2048, 128, 2, 2)  # stride-32 level: deconv x2, 128 ch
    assert spec["stereo_neck.final_conv.3.weight"] == (64, 128, 1, 1)  # 4 x 64 -> 128 -> 64
    assert spec["stereo_neck.deblocks.3.0.weight"] == (2048, 64, 8, 8)  # stride 32 -> 4: deconv x8
    assert spec["stereo_neck.deblocks.0.0.weight"] == (256, 64, 1, 1)  # stride 4: a 1x1 deconv
    assert spec[f"{dn}.similarity_net.0.conv.weight"] == (16, 8, 1, 1, 1)  # 8 groups -> 16, 1x1x1 Conv3d
    assert spec[f"{dn}.similarity_net.2.bias"] == (1,) and spec[f"{dn}.log_inv_gaussians"] == (102, 102)
    assert spec["history_keyframe_time_conv.0.weight"] == (80, 81, 1, 1)  # 80 + time channel -> 80
    assert spec["history_keyframe_cat_conv.0.weight"] == (160, 1360, 1, 1)  # 17 x 80 -> 160
    assert spec["seg_head.seg_conv.0.weight"] == (128, 160, 3, 3) and spec["seg_head.seg_conv.3.weight"] == (1, 128, 1, 1)
    assert spec["img_bev_encoder_backbone.layers.2.0.downsample.weight"] == (640, 320, 3, 3)  # 160/320/640
    assert spec["img_bev_encoder_neck.conv.0.weight"] == (512, 800, 3, 3)  # FPN_LSS in 800
    assert spec["img_bev_encoder_neck.up2.4.weight"] == (256, 256, 1, 1)
    assert spec["pts_bbox_head.shared_conv.conv.weight"] == (64, 256, 3, 3)
    assert spec["pts_bbox_head.task_heads.0.heatmap.1.bias"] == (10,)
    assert spec["aux_img_head.shared_cls.0.weight"] == (256, 512, 3, 3) and spec["aux_img_head.cls.weight"] == (10, 256, 1, 1)


def test_cartesian_official_keys_equal_the_polar_ones():
    polar, cart = get_preset("paper-r50-polar-official"), get_preset("paper-r50-cartesian-official")
    assert official_state_dict_spec(polar).keys() == official_state_dict_spec(cart).keys()
    diff = key_diff(_shapes(build_model(cart)), cart)
    assert diff.undocumented() == []


def test_a_state_dict_of_the_authors_names_loads_strictly(official_polar):
    cfg, model = official_polar
    gen = torch.Generator().manual_seed(0)
    spec = official_state_dict_spec(cfg)
    theirs = {k: (torch.randint(0, 100, s, generator=gen) if k.endswith("num_batches_tracked")
                  else torch.randn(s, generator=gen)) for k, s in spec.items()}
    ours, missing = load_official_state_dict(theirs, list(model.state_dict()))
    assert missing == []
    model.load_state_dict(ours, strict=True)
    sd = model.state_dict()
    assert torch.equal(sd["depth_net.refine.0.conv_offset.weight"], theirs["img_view_transformer.depth_net.dcn.0.conv_offset.weight"])
    assert torch.equal(sd["bev_preprocess.embed.1.0.bias"], theirs["embed.3.bias"])
    assert torch.equal(sd["head.branches.heatmap.3.bias"], theirs["pts_bbox_head.task_heads.0.heatmap.1.bias"])
    assert torch.equal(sd["stereo.neck.fpn.branches.3.0.weight"], theirs["stereo_neck.deblocks.3.0.weight"])
    assert torch.equal(sd["stereo.similarity_net.0.0.weight"],
                       theirs["img_view_transformer.depth_net.similarity_net.0.conv.weight"])


def test_key_mapping_examples():
    assert official_key("image_encoder.layer3.5.conv2.weight") == "img_backbone.layer3.5.conv2.weight"
    assert official_key("depth_net.refine.0.weight") == "img_view_transformer.depth_net.dcn.0.weight"
    assert official_key("depth_net.res_blocks.0.downsample.bias") == \
        "img_view_transformer.depth_net.extra_depthnet.layers.0.0.downsample.bias"
    assert official_key("bev_encoder.head.1.weight") == "img_bev_encoder_neck.up2.4.weight"
    assert official_key("head.branches.vel.1.running_var") == "pts_bbox_head.task_heads.0.vel.0.bn.running_var"
    assert official_key("head.branches.vel.3.weight") == "pts_bbox_head.task_heads.0.vel.1.weight"
    assert official_key("sae.out.bias") == "seg_head.seg_conv.3.bias"
    assert official_key("stereo.neck.fpn.branches.2.1.running_mean") == "stereo_neck.deblocks.2.1.running_mean"
    assert official_key("stereo.neck.final_conv.3.weight") == "stereo_neck.final_conv.3.weight"
    assert official_key("stereo.similarity_net.1.1.weight") == \
        "img_view_transformer.depth_net.similarity_net.1.bn.weight"
    assert official_key("stereo.similarity_net.2.bias") == "img_view_transformer.depth_net.similarity_net.2.bias"
    assert official_key("not.a.key") is None


def test_default_preset_differs_exactly_by_the_switched_parameters():
    """paper-r50-polar-official vs polarbevdet-r50: the extra keys are the switches' shortcuts and biases."""
    official = set(build_model(get_preset("paper-r50-polar-official")).state_dict())
    default = set(build_model(get_preset("polarbevdet-r50")).state_dict())
    assert default <= official
    assert sorted(official - default) == sorted([
        "aux_head.shared_cls.0.bias", "aux_head.shared_reg.0.bias",
        "bev_preprocess.blocks.0.downsample.bias", "bev_preprocess.blocks.0.downsample.weight",
        "bev_preprocess.embed.0.0.bias", "bev_preprocess.embed.1.0.bias",
        "depth_net.res_blocks.0.downsample.bias", "depth_net.res_blocks.0.downsample.weight"])


def test_configs_saved_before_the_switches_load_with_the_old_behaviour():
    new_fields = {"depth": ("dcn", "first_block_conv_shortcut"),
                  "bev_encoder": ("pre_conv_shortcut", "embed_bias", "fpn_align_corners"),
                  "sae": ("clamp_eps",),
                  "aux2d": ("min_visible", "occlusion_stride", "occlusion_keep_farthest", "tower_bias"),
                  "data": ("nan_velocity",)}
    for name in ("paper-r50-polar", "tiny-polar"):
        old = config_to_dict(get_preset(name))
        for section, names in new_fields.items():
            for n in names:
                del old[section][n]
        cfg = validate_config(config_from_dict(old))
        assert not cfg.depth.dcn and not cfg.bev_encoder.pre_conv_shortcut and cfg.sae.clamp_eps == 0.0
        assert cfg.data.nan_velocity == "ignore" and cfg.aux2d.min_visible == 0.0
    keys = build_model(get_preset("tiny-polar")).state_dict().keys()
    assert not any("conv_offset" in k or k.endswith("downsample.bias") and "res_blocks" in k for k in keys)


def test_align_corners_needs_zero_padding_at_the_seam():
    with pytest.raises(UserError, match="fpn_align_corners"):
        apply_overrides(get_preset("tiny-polar"), ["bev_encoder.fpn_align_corners=true"])
    apply_overrides(get_preset("tiny-polar"), ["bev_encoder.fpn_align_corners=true", "grid.circular_azimuth=false"])
    apply_overrides(get_preset("tiny-cartesian"), ["bev_encoder.fpn_align_corners=true"])  # Cartesian: fine


@pytest.mark.parametrize("name,kind,shape,history", [
    ("paper-r101-polar", "polar", (96, 384), 16), ("paper-r101-cartesian", "cartesian", (192, 192), 16),
    ("paper-r101-polar-single-frame", "polar", (96, 384), 0),
    ("paper-r101-cartesian-single-frame", "cartesian", (192, 192), 0)])
def test_r101_presets_validate(name, kind, shape, history):
    cfg = get_preset(name)
    assert cfg.image_encoder.arch == "resnet101" and cfg.data.image_size == (512, 1408)
    assert cfg.temporal.history_frames == history and cfg.stereo.enabled == (history > 0)  # the paper's R101 model is
    # the full temporal + stereo one; the single-frame ablation says so in its name
    assert cfg.feature_size == (32, 88) and cfg.depth.dcn
    grid = cfg.grid.build()
    assert grid.kind == kind and grid.shape == shape
    rows, cols = shape
    assert rows * cols == 384 * 96  # the twins have the same number of cells (as the R50 ones: 128² = 256·64)
    assert name in PRESETS


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-r101-polar-single-frame", "paper-r101-cartesian-single-frame"])
def test_r101_presets_build_and_map_onto_the_authors_keys(name):
    cfg = get_preset(name)
    model = build_model(cfg)
    assert sum(p.numel() for p in model.image_encoder.parameters()) > 42e6  # ResNet-101 trunk
    official = apply_overrides(cfg, [f"{k}={str(v[0]).lower()}" for k, v in OFFICIAL_VALUES.items()
                                     if not k.startswith("temporal.")])
    diff = key_diff(_shapes(build_model(official)), official)
    assert diff.ours_only == [] and diff.shape_mismatch == []
    assert all(k.startswith(("stereo_neck", "img_view_transformer.depth_net.similarity_net"))  # single frame:
               or k.endswith(("log_inv_gaussians", "bin_centers")) for k in diff.theirs_only)  # no stereo here

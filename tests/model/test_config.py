"""Model config: presets, overrides (typed parsing, one-line errors), dict/JSON round trip."""

from __future__ import annotations

import json

import pytest

from polarbevdet.errors import UserError
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.model.config import apply_overrides, config_from_dict, config_from_json, config_to_dict, config_to_json
from polarbevdet.model.presets import PRESETS, get_preset


def test_paper_preset_numbers():
    cfg = get_preset("paper-r50-polar")
    assert cfg.image_encoder.arch == "resnet50" and cfg.image_encoder.frozen_stages == 0
    assert cfg.data.image_size == (256, 704) and cfg.feature_size == (16, 44)
    assert cfg.depth.num_bins == 102 and cfg.depth.context_channels == 80 and cfg.depth.loss_weight == 3.0
    grid = cfg.grid.build()
    assert isinstance(grid, PolarGrid) and grid.shape == (64, 256) and grid.r_max == 51.2
    assert cfg.grid.circular
    assert cfg.sae.position == "before_bev_encoder"
    assert cfg.bev_encoder.layers == (2, 2, 2) and cfg.bev_encoder.out_channels == 256
    assert cfg.augment.rot_deg == (-5.4, 5.4) and cfg.augment.bda_rot_deg == (-22.5, 22.5)
    cart = get_preset("paper-r50-cartesian")
    g = cart.grid.build()
    assert isinstance(g, CartesianGrid) and g.shape == (128, 128) and not cart.grid.circular
    same = {"name": "x", "grid": {}}  # the twin differs only in its name and grid
    assert config_to_dict(cart) | same == config_to_dict(get_preset("paper-r50-polar")) | same


def test_tiny_presets_are_small_and_fair_twins():
    """The CPU presets: small inputs, a from-scratch tiny encoder, and polar/Cartesian grids of equal cell count
    (the paper's fairness rule: 256x64 vs 128x128), everything else identical."""
    from polarbevdet.model.config import config_to_dict

    polar, cart = get_preset("tiny-polar"), get_preset("tiny-cartesian")
    for cfg in (polar, cart):
        h, w = cfg.data.image_size
        assert h * w <= 128 * 352 and cfg.depth.num_bins <= 64
        assert cfg.image_encoder.arch == "tiny" and cfg.image_encoder.pretrained is None
        rows, cols = cfg.grid.build().shape
        assert rows * cols <= 4096
    assert polar.grid.build().shape[0] * polar.grid.build().shape[1] == cart.grid.n_x * cart.grid.n_y
    a, b = config_to_dict(polar), config_to_dict(cart)
    a.pop("name"), b.pop("name")
    a["grid"].pop("kind"), b["grid"].pop("kind")
    assert a == b


def test_unknown_preset():
    with pytest.raises(UserError, match="unknown model preset 'paper'"):
        get_preset("paper")


def test_overrides_parse_by_type():
    cfg = get_preset("tiny-polar")
    out = apply_overrides(cfg, ["depth.step=0.5", "grid.kind=cartesian", "grid.circular_azimuth=false",
                                "data.image_size=256,704", "image_encoder.stem=conv7",
                                "image_encoder.pretrained=/tmp/r50.pth",
                                "bev_encoder.channels=(8, 16, 32)", "image_encoder.frozen_stages=-1",
                                "augment.rot_deg=[-1,1]"])
    assert out.depth.step == 0.5 and isinstance(out.depth.step, float) and out.depth.num_bins == 102
    assert out.grid.kind == "cartesian" and out.grid.circular_azimuth is False
    assert out.data.image_size == (256, 704) and out.bev_encoder.channels == (8, 16, 32)
    assert out.image_encoder.pretrained == "/tmp/r50.pth" and out.image_encoder.frozen_stages == -1
    assert out.augment.rot_deg == (-1.0, 1.0)
    assert cfg.depth.step == 1.0  # the input is not modified
    assert apply_overrides(out, ["image_encoder.pretrained=none"]).image_encoder.pretrained is None
    assert apply_overrides(out, ["bev_encoder.channels=null"]).bev_encoder.channels is None


@pytest.mark.parametrize("override,pattern", [
    ("depth.stepp=0.5", r"unknown key 'stepp' in depth"),
    ("dept.step=0.5", r"unknown key 'dept' in the model config"),
    ("depth.step", r"expected key=value"),
    ("depth.step=half", r"depth.step=half: expected a number"),
    ("depth.num_res_blocks=2.5", r"expected an integer"),
    ("grid.kind=spherical", r"expected one of polar, cartesian"),
    ("grid.circular_azimuth=maybe", r"expected a boolean"),
    ("data.image_size=256", r"expected 2 comma-separated values"),
    ("data.image_size=250,704", r"multiples of 32"),
    ("depth=3", r"is a section"),
    ("sae.position=E", r"expected one of none, before_temporal"),
    ("augment.flip_prob=1.5", r"probability"),
    ("depth.step=nan", r"finite"),
    ("grid.n_azimuth=100", r"divisible by 8"),
])
def test_override_errors_are_one_line(override, pattern):
    with pytest.raises(UserError, match=pattern) as exc:
        apply_overrides(get_preset("tiny-polar"), [override])
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_dict_and_json_round_trip(name):
    cfg = get_preset(name)
    assert config_from_dict(config_to_dict(cfg)) == cfg
    text = config_to_json(cfg)
    assert config_from_json(text) == cfg
    json.loads(text)  # plain JSON


def test_from_dict_strict_and_defaults():
    d = config_to_dict(get_preset("tiny-polar"))
    d["depth"]["bogus"] = 1
    with pytest.raises(UserError, match="config depth: unknown key 'bogus'"):
        config_from_dict(d)
    d = config_to_dict(get_preset("tiny-polar"))
    del d["depth"]["loss_weight"]  # an older checkpoint without the field -> default
    assert config_from_dict(d).depth.loss_weight == 3.0
    d["depth"]["step"] = "x"
    with pytest.raises(UserError, match="depth.step"):
        config_from_dict(d)
    with pytest.raises(UserError, match="not valid JSON"):
        config_from_json("{")

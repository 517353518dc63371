"""Our state-dict keys ↔ the authors' (Yzichen/PolarBEVDet, an mmdet3d plugin) parameter names, with shapes.

Where the names come from. The facts file (`../shared/specs/official_implementation_facts.md`) names the
authors' modules and their layer order (§1–§6: `PolarBEVDet(BEVDet)`, SECOND-FPN, `DepthNetSOLOFusion` with
SE / `ResNetForBEVDet` / DCNv2, `pre_process_net` + `embed`, the history 1x1 convs, `SegHead`, CustomResNet +
FPN_LSS, `Polar_CenterHead` with `SeparateHead`, the `AuxHead`). It does not publish a parameter-key list, so
the attribute names below were read from the authors' module definitions (file per block, commit ce9e9fe):
`models/detectors/polarbevdet.py` (`embed`, `pre_process_net`, `history_keyframe_{time,cat}_conv`,
`stereo_neck`, `aux_img_head`, `seg_head`), `models/necks/polar_view_transformer.py` (`depth_net`),
`models/model_utils/depthnet_solofusion.py` (`featnet`, `depthnet`, `dcn`, `se.input_conv`, `se.fc`,
`extra_depthnet`, `similarity_net`, `log_inv_gaussians`, `bin_centers`), `models/backbones/resnet.py` and
`resnet1.py` (`layers.<stage>.<block>`, a 3x3 conv `downsample` with bias on every stage's first block),
`models/necks/second_fpn.py` (`deblocks`, `final_conv`), `models/necks/lss_fpn.py` (`conv`, `up2`),
`models/dense_heads/seg_head.py` (`seg_conv`), `models/dense_heads/polar_centerpoint_head.py`
(`shared_conv`, `task_heads.0.<name>`), `models/dense_heads/aux_head.py`; mmcv / mmdet conventions for the
rest (ConvModule = `conv` + `bn`, mmdet BasicBlock/Bottleneck = torchvision names, DCNv2 =
`ModulatedDeformConv2dPack`: `weight`, `conv_offset.{weight,bias}`). `official_state_dict_spec` rebuilds the
authors' key list with shapes from those definitions and a config's sizes; no checkpoint of theirs was read.

- `official_key(our_key) -> str | None`: the authors' name of one of our keys (None: no counterpart).
- `map_to_official(state_dict_shapes) -> (mapping, unmapped_ours)`.
- `official_state_dict_spec(cfg, *, stereo=True) -> {key: shape}` for the authors' model with cfg's sizes.
- `key_diff(model_shapes, cfg)` -> `KeyDiff`: ours without counterpart, theirs without counterpart, shape
  mismatches. The temporal-stereo branch (`model.stereo`) maps onto `stereo_neck.{deblocks,final_conv}.*` and
  `img_view_transformer.depth_net.similarity_net.*`; their `log_inv_gaussians` / `bin_centers` are constants we compute. For `paper-r50-polar-official` the only differences are `DOCUMENTED_DIFFERENCES`
  (tests/model/test_official_preset.py); `load_official_state_dict` renames an official state dict to ours.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Mapping

Shape = tuple[int, ...]

_DN = "img_view_transformer.depth_net"
_SEP_NAMES = ("reg", "height", "dim", "rot", "vel", "heatmap")  # SeparateHead order (common heads, heatmap)


# (pattern on our key, replacement template; None = the CenterHead branch rule of `official_key`); first match wins
_RULES: tuple[tuple[str, str | None], ...] = (
    (r"image_encoder\.(.+)", r"img_backbone.\1"),
    (r"image_neck\.branches\.(\d+)\.(.+)", r"img_neck.deblocks.\1.\2"),
    (r"depth_net\.context_conv\.(.+)", _DN + r".featnet.\1"),
    (r"depth_net\.reduce_conv\.(.+)", _DN + r".se.input_conv.\1"),
    (r"depth_net\.camera_bn\.(.+)", _DN + r".se.fc.0.\1"),
    (r"depth_net\.camera_fc\.(.+)", _DN + r".se.fc.1.\1"),
    (r"depth_net\.res_blocks\.(\d+)\.(.+)", _DN + r".extra_depthnet.layers.0.\1.\2"),
    (r"depth_net\.refine\.([01])\.(.+)", _DN + r".dcn.\1.\2"),
    (r"depth_net\.depth_conv\.(.+)", _DN + r".depthnet.\1"),
    (r"bev_preprocess\.blocks\.(\d+)\.(.+)", r"pre_process_net.layers.0.\1.\2"),
    (r"bev_preprocess\.embed\.0\.0\.(.+)", r"embed.0.\1"),
    (r"bev_preprocess\.embed\.0\.1\.(.+)", r"embed.1.\1"),
    (r"bev_preprocess\.embed\.1\.0\.(.+)", r"embed.3.\1"),
    (r"bev_preprocess\.embed\.1\.1\.(.+)", r"embed.4.\1"),
    (r"temporal\.frame_conv\.([01])\.(.+)", r"history_keyframe_time_conv.\1.\2"),
    (r"temporal\.fuse_conv\.([01])\.(.+)", r"history_keyframe_cat_conv.\1.\2"),
    (r"sae\.conv\.(.+)", r"seg_head.seg_conv.0.\1"),
    (r"sae\.bn\.(.+)", r"seg_head.seg_conv.1.\1"),
    (r"sae\.out\.(.+)", r"seg_head.seg_conv.3.\1"),
    (r"bev_encoder\.stages\.(\d+)\.(.+)", r"img_bev_encoder_backbone.layers.\1.\2"),
    (r"bev_encoder\.fuse\.0\.0\.(.+)", r"img_bev_encoder_neck.conv.0.\1"),
    (r"bev_encoder\.fuse\.0\.1\.(.+)", r"img_bev_encoder_neck.conv.1.\1"),
    (r"bev_encoder\.fuse\.1\.0\.(.+)", r"img_bev_encoder_neck.conv.3.\1"),
    (r"bev_encoder\.fuse\.1\.1\.(.+)", r"img_bev_encoder_neck.conv.4.\1"),
    (r"bev_encoder\.head\.0\.0\.(.+)", r"img_bev_encoder_neck.up2.1.\1"),
    (r"bev_encoder\.head\.0\.1\.(.+)", r"img_bev_encoder_neck.up2.2.\1"),
    (r"bev_encoder\.head\.1\.(.+)", r"img_bev_encoder_neck.up2.4.\1"),
    (r"head\.shared\.0\.(.+)", r"pts_bbox_head.shared_conv.conv.\1"),
    (r"head\.shared\.1\.(.+)", r"pts_bbox_head.shared_conv.bn.\1"),
    (r"head\.branches\.(\w+)\.(\d+)\.(.+)", None),
    (r"aux_head\.(shared_cls|shared_reg|cls|centerness|ltrb|center2d)\.(.+)", r"aux_img_head.\1.\2"),
    (r"stereo\.neck\.fpn\.branches\.(\d+)\.(.+)", r"stereo_neck.deblocks.\1.\2"),
    (r"stereo\.neck\.final_conv\.([013])\.(.+)", r"stereo_neck.final_conv.\1.\2"),
    (r"stereo\.similarity_net\.([01])\.0\.(.+)", _DN + r".similarity_net.\1.conv.\2"),
    (r"stereo\.similarity_net\.([01])\.1\.(.+)", _DN + r".similarity_net.\1.bn.\2"),
    (r"stereo\.similarity_net\.2\.(.+)", _DN + r".similarity_net.2.\1"),
)
_COMPILED = tuple((re.compile(p + r"\Z"), r) for p, r in _RULES)


def official_key(key: str, *, num_convs: int = 2) -> str | None:
    """The authors' name of our state-dict key, None where there is no counterpart (e.g. `head.code_weights`).

    CenterHead branches are mapped for `num_convs` layers: ours `<i>` = 3·layer + (0 conv, 1 BN); the final conv
    sits at 3·(num_convs − 1) and is their `<num_convs − 1>` (a plain conv with bias)."""
    for pattern, repl in _COMPILED:
        m = pattern.match(key)
        if m is None:
            continue
        if repl is None:
            name, i, rest = m.group(1), int(m.group(2)), m.group(3)
            if i == 3 * (num_convs - 1):
                return f"pts_bbox_head.task_heads.0.{name}.{num_convs - 1}.{rest}"
            layer, part = divmod(i, 3)
            if part == 2:
                return None
            return f"pts_bbox_head.task_heads.0.{name}.{layer}.{('conv', 'bn')[part]}.{rest}"
        return m.expand(repl)
    return None


def map_to_official(keys: Mapping[str, Shape] | list[str]) -> tuple[dict[str, str], list[str]]:
    """-> ({our key: their key}, [our keys without counterpart])."""
    mapping, unmapped = {}, []
    for k in keys:
        theirs = official_key(k)
        if theirs is None:
            unmapped.append(k)
        else:
            mapping[k] = theirs
    return mapping, unmapped


# --------------------------------------------------------------------------------- the authors' key list
def _bn(prefix: str, c: int, out: dict[str, Shape]) -> None:
    out.update({f"{prefix}.weight": (c,), f"{prefix}.bias": (c,), f"{prefix}.running_mean": (c,),
                f"{prefix}.running_var": (c,), f"{prefix}.num_batches_tracked": ()})


def _conv(prefix: str, cout: int, cin: int, k: int | tuple[int, ...], out: dict[str, Shape], *, bias: bool) -> None:
    ks = (k, k) if isinstance(k, int) else tuple(k)
    out[f"{prefix}.weight"] = (cout, cin, *ks)
    if bias:
        out[f"{prefix}.bias"] = (cout,)


def _basic_block(prefix: str, cin: int, c: int, out: dict[str, Shape], *, conv_downsample: bool) -> None:
    _conv(f"{prefix}.conv1", c, cin, 3, out, bias=False)
    _bn(f"{prefix}.bn1", c, out)
    _conv(f"{prefix}.conv2", c, c, 3, out, bias=False)
    _bn(f"{prefix}.bn2", c, out)
    if conv_downsample:  # CustomResNet / ResNetForBEVDet: nn.Conv2d(cin, c, 3, stride, 1), bias
        _conv(f"{prefix}.downsample", c, cin, 3, out, bias=True)


def _custom_resnet(prefix: str, cin: int, layers: tuple[int, ...], channels: tuple[int, ...], out) -> None:
    for i, (n, c) in enumerate(zip(layers, channels)):
        for j in range(n):
            _basic_block(f"{prefix}.layers.{i}.{j}", cin if j == 0 else c, c, out, conv_downsample=j == 0)
        cin = c


_RESNET = {"resnet18": ("basic", (2, 2, 2, 2)), "resnet34": ("basic", (3, 4, 6, 3)),
           "resnet50": ("bottleneck", (3, 4, 6, 3)), "resnet101": ("bottleneck", (3, 4, 23, 3)),
           "tiny": ("basic", (1, 1, 1, 1))}  # tiny: the same naming, one block per stage (small test models)


def _mmdet_resnet(prefix: str, arch: str, out: dict[str, Shape],
                  widths: tuple[int, ...] = (64, 128, 256, 512)) -> list[int]:
    """mmdet ResNet (= torchvision names, conv7 stem); returns the output channels of layer1..4. `widths`: the
    planes of layer1..4 (the ResNets' 64·2^i; `arch="tiny"`: `image_encoder.tiny_widths`, stem = widths[0])."""
    kind, blocks = _RESNET[arch]
    exp = 4 if kind == "bottleneck" else 1
    _conv(f"{prefix}.conv1", widths[0], 3, 7, out, bias=False)
    _bn(f"{prefix}.bn1", widths[0], out)
    cin, outs = widths[0], []
    for i, n in enumerate(blocks):
        planes = widths[i]
        for j in range(n):
            p = f"{prefix}.layer{i + 1}.{j}"
            if kind == "bottleneck":
                _conv(f"{p}.conv1", planes, cin, 1, out, bias=False)
                _bn(f"{p}.bn1", planes, out)
                _conv(f"{p}.conv2", planes, planes, 3, out, bias=False)
                _bn(f"{p}.bn2", planes, out)
                _conv(f"{p}.conv3", planes * 4, planes, 1, out, bias=False)
                _bn(f"{p}.bn3", planes * 4, out)
            else:
                _basic_block(p, cin, planes, out, conv_downsample=False)
            if j == 0 and (cin != planes * exp or i > 0):
                _conv(f"{p}.downsample.0", planes * exp, cin, 1, out, bias=False)
                _bn(f"{p}.downsample.1", planes * exp, out)
            cin = planes * exp
        outs.append(cin)
    return outs


def _second_fpn(prefix: str, in_channels: list[int], strides: list[float], c: int, out: dict[str, Shape]) -> None:
    for i, (cin, s) in enumerate(zip(in_channels, strides)):
        if s >= 1:  # deconv, weight (in, out, k, k)
            out[f"{prefix}.deblocks.{i}.0.weight"] = (cin, c, int(s), int(s))
        else:
            k = int(round(1 / s))
            out[f"{prefix}.deblocks.{i}.0.weight"] = (c, cin, k, k)
        _bn(f"{prefix}.deblocks.{i}.1", c, out)


def official_state_dict_spec(cfg, *, stereo: bool = True) -> dict[str, Shape]:
    """The authors' state-dict keys and shapes for a `ModelConfig`'s sizes (R50/R101 backbones; the temporal
    convs for `temporal.history_frames` (their history_cat_num); the stereo branch with `stereo`)."""
    out: dict[str, Shape] = {}
    enc = cfg.image_encoder
    widths = tuple(enc.tiny_widths) if enc.arch == "tiny" else (64, 128, 256, 512)
    level_channels = _mmdet_resnet("img_backbone", enc.arch, out, widths)
    cpl = cfg.image_neck.channels_per_level
    _second_fpn("img_neck", level_channels, [0.25, 0.5, 1, 2], cpl, out)
    c_img, mid, c, d = cpl * len(level_channels), cfg.depth.mid_channels, cfg.depth.context_channels, cfg.depth.num_bins
    _conv(f"{_DN}.featnet", c, c_img, 1, out, bias=True)
    _conv(f"{_DN}.depthnet", d, mid, 1, out, bias=True)
    _conv(f"{_DN}.dcn.0", mid, mid, 3, out, bias=False)
    _conv(f"{_DN}.dcn.0.conv_offset", 27, mid, 3, out, bias=True)
    _bn(f"{_DN}.dcn.1", mid, out)
    _conv(f"{_DN}.se.input_conv", mid, c_img, 1, out, bias=True)
    _bn(f"{_DN}.se.fc.0", 33, out)
    out[f"{_DN}.se.fc.1.weight"], out[f"{_DN}.se.fc.1.bias"] = (mid, 33), (mid,)
    _custom_resnet(f"{_DN}.extra_depthnet", mid, (cfg.depth.num_res_blocks,), (mid,), out)
    if stereo:  # similarity net (ConvModules G -> 16 -> 8, conv 8 -> 1), fixed tensors, the stereo neck
        st = cfg.stereo  # the authors' sizes by default: 4 x 64 at stride 4 -> 128 -> 64, 8 groups
        _conv(f"{_DN}.similarity_net.0.conv", 16, st.groups, (1, 1, 1), out, bias=False)
        _bn(f"{_DN}.similarity_net.0.bn", 16, out)
        _conv(f"{_DN}.similarity_net.1.conv", 8, 16, (1, 1, 1), out, bias=False)
        _bn(f"{_DN}.similarity_net.1.bn", 8, out)
        _conv(f"{_DN}.similarity_net.2", 1, 8, (1, 1, 1), out, bias=True)
        out[f"{_DN}.log_inv_gaussians"], out[f"{_DN}.bin_centers"] = (d, d), (d,)
        ups = [s / st.stride for s in (4, 8, 16, 32)]  # SECOND-FPN upsample strides (the authors' [1, 2, 4, 8])
        _second_fpn("stereo_neck", level_channels, ups, st.neck_channels_per_level, out)
        _conv("stereo_neck.final_conv.0", st.neck_mid_channels, 4 * st.neck_channels_per_level, 3, out, bias=False)
        _bn("stereo_neck.final_conv.1", st.neck_mid_channels, out)
        _conv("stereo_neck.final_conv.3", st.channels, st.neck_mid_channels, 1, out, bias=False)
    b = cfg.bev_encoder
    _custom_resnet("pre_process_net", c, (b.pre_blocks,), (c,), out)
    for i in (0, 3):
        _conv(f"embed.{i}", c, c, 1, out, bias=True)
        _bn(f"embed.{i + 1}", c, out)
    t = cfg.temporal.history_frames
    fused = c
    if t:
        _conv("history_keyframe_time_conv.0", c, c + 1, 1, out, bias=True)
        _bn("history_keyframe_time_conv.1", c, out)
        fused = cfg.temporal.fused_channels
        _conv("history_keyframe_cat_conv.0", fused, c * (t + 1), 1, out, bias=True)
        _bn("history_keyframe_cat_conv.1", fused, out)
    sm = cfg.sae.mid_channels
    _conv("seg_head.seg_conv.0", sm, fused, 3, out, bias=False)
    _bn("seg_head.seg_conv.1", sm, out)
    _conv("seg_head.seg_conv.3", 1, sm, 1, out, bias=True)
    chans = tuple(b.channels) if b.channels is not None else tuple(fused * 2**i for i in range(len(b.layers)))
    _custom_resnet("img_bev_encoder_backbone", fused, tuple(b.layers), chans, out)
    nm, oc = b.neck_mid_channels, b.out_channels
    _conv("img_bev_encoder_neck.conv.0", nm, chans[0] + chans[-1], 3, out, bias=False)
    _bn("img_bev_encoder_neck.conv.1", nm, out)
    _conv("img_bev_encoder_neck.conv.3", nm, nm, 3, out, bias=False)
    _bn("img_bev_encoder_neck.conv.4", nm, out)
    _conv("img_bev_encoder_neck.up2.1", oc, nm, 3, out, bias=False)
    _bn("img_bev_encoder_neck.up2.2", oc, out)
    _conv("img_bev_encoder_neck.up2.4", oc, oc, 1, out, bias=True)
    h = cfg.head
    _conv("pts_bbox_head.shared_conv.conv", h.share_channels, oc, 3, out, bias=False)
    _bn("pts_bbox_head.shared_conv.bn", h.share_channels, out)
    for name, n_out in zip(_SEP_NAMES, (2, 1, 3, 2, 2, 10)):
        p = f"pts_bbox_head.task_heads.0.{name}"
        _conv(f"{p}.0.conv", h.head_channels, h.share_channels, 3, out, bias=False)
        _bn(f"{p}.0.bn", h.head_channels, out)
        _conv(f"{p}.1", n_out, h.head_channels, 3, out, bias=True)
    am = cfg.aux2d.mid_channels
    for tower in ("shared_cls", "shared_reg"):
        _conv(f"aux_img_head.{tower}.0", am, c_img, 3, out, bias=True)
        out[f"aux_img_head.{tower}.1.weight"], out[f"aux_img_head.{tower}.1.bias"] = (am,), (am,)  # GroupNorm(32)
    for name, n_out in (("cls", 10), ("centerness", 1), ("ltrb", 4), ("center2d", 2)):
        _conv(f"aux_img_head.{name}", n_out, am, 1, out, bias=True)
    return out


# ------------------------------------------------------------------------------------------------- diff
# Keys that legitimately differ for `paper-r50-polar-official` (each with the reason; docs/model.md):
DOCUMENTED_DIFFERENCES: dict[str, str] = {
    # theirs only (ours only: none): the stereo branch's two fixed tensors, the temporal 1x1 conv biases
    f"{_DN}.log_inv_gaussians": "a constant of the config, computed (model.stereo.suppression_table), not state",
    f"{_DN}.bin_centers": "a constant of the config, computed (model.stereo.stereo_bin_centres), not state",
    "history_keyframe_time_conv.0.bias": "our temporal fusion's 1x1 convs have no bias (BatchNorm follows)",
    "history_keyframe_cat_conv.0.bias": "our temporal fusion's 1x1 convs have no bias (BatchNorm follows)",
}


@dataclass
class KeyDiff:
    ours_only: list[str] = field(default_factory=list)  # our keys without a counterpart
    theirs_only: list[str] = field(default_factory=list)  # their keys nothing of ours maps to
    shape_mismatch: list[tuple[str, str, Shape, Shape]] = field(default_factory=list)  # ours, theirs, shapes

    def undocumented(self) -> list[str]:
        """Differences not covered by `DOCUMENTED_DIFFERENCES` (wildcards `*` match a suffix)."""
        def documented(key: str) -> bool:
            return any(key == p or (p.endswith("*") and key.startswith(p[:-1])) for p in DOCUMENTED_DIFFERENCES)

        bad = [k for k in self.ours_only + self.theirs_only if not documented(k)]
        return bad + [f"{o} -> {t}: ours {so}, theirs {st}" for o, t, so, st in self.shape_mismatch]


def key_diff(model_shapes: Mapping[str, Shape], cfg, *, stereo: bool = True) -> KeyDiff:
    """Compare our state-dict shapes {key: shape} with `official_state_dict_spec(cfg)`."""
    theirs = official_state_dict_spec(cfg, stereo=stereo)
    mapping, unmapped = map_to_official(list(model_shapes))
    diff = KeyDiff(ours_only=[k for k in unmapped])
    hit = set()
    for ours, t in mapping.items():
        if t not in theirs:
            diff.ours_only.append(ours)
            continue
        hit.add(t)
        if tuple(model_shapes[ours]) != tuple(theirs[t]):
            diff.shape_mismatch.append((ours, t, tuple(model_shapes[ours]), tuple(theirs[t])))
    diff.theirs_only = sorted(k for k in theirs if k not in hit)
    return diff


def load_official_state_dict(official: Mapping[str, object], our_keys: list[str]) -> tuple[dict, list[str]]:
    """Rename an official state dict to our keys: -> ({our key: tensor}, [our keys it does not provide])."""
    out, missing = {}, []
    for k in our_keys:
        t = official_key(k)
        if t is not None and t in official:
            out[k] = official[t]
        else:
            missing.append(k)
    return out, missing

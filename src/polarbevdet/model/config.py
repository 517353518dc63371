"""Typed model configuration: nested dataclasses, their validation, `key=value` overrides, dict/JSON round trip.

- `ModelConfig` holds one section per component (`image_encoder`, `image_neck`, `depth`, `grid`,
  `view_transformer`, `bev_encoder`, `sae`, `temporal`, `stereo`, `head`, `aux2d`, `data`, `augment`); the
  named presets that fill it are `model.presets` (`get_preset(name)`).
- `apply_overrides(cfg, ["depth.step=0.5", "grid.kind=cartesian"])` returns a new, validated config; the
  value is parsed from the field's annotation (int, float, bool, str, Literal choices, tuples, `None`).
- `config_to_dict` / `config_from_dict` (and the JSON helpers) round-trip exactly; unknown keys are errors,
  missing keys take the dataclass default (so older checkpoints still load).
"""

from __future__ import annotations

import json
import typing
from dataclasses import dataclass, field
from typing import Any, Literal, Sequence

from polarbevdet.errors import UserError
from polarbevdet.utils import strict_json, typed_config
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid, check_azimuth_range, is_full_turn

if typing.TYPE_CHECKING:  # pragma: no cover
    from polarbevdet.model.frustum import DepthBins

ResNetArch = Literal["resnet18", "resnet34", "resnet50", "resnet101", "tiny"]
StemKind = Literal["conv7", "patch4"]
SAEPosition = Literal["none", "before_temporal", "before_bev_encoder", "after_bev_encoder"]
GridKind = Literal["polar", "cartesian"]
DepthRounding = Literal["nearest", "floor"]
FrustumPlacement = Literal["centre", "official"]
NanVelocity = Literal["ignore", "zero"]
TemporalAlignMode = Literal["direct", "recursive"]
StereoStartMode = Literal["skip", "self"]
ChannelOrder = Literal["rgb", "bgr"]
ImageAugMatrix = Literal["exact", "official"]
BEVBinning = Literal["floor", "truncate"]
SamplePositions = Literal["centre", "edge"]
OuterPadding = Literal["inside", "zeros"]
TimeChannel = Literal["timestamps", "frames"]
StereoPixelGrid = Literal["centre", "official"]


@dataclass
class ImageEncoderConfig:
    arch: ResNetArch = "resnet50"
    pretrained: str | None = None  # local torchvision-format ImageNet checkpoint (.pth); never downloaded
    frozen_stages: int = 0  # mmdet semantics: -1 nothing, 0 stem (conv1/bn1), k stem + layer1..k
    norm_eval: bool = False  # keep every BatchNorm in eval mode while training (nuImages variant: True)
    with_checkpoint: bool = False  # gradient checkpointing of the residual blocks (official with_cp=True)
    tiny_widths: tuple[int, int, int, int] = (16, 32, 64, 128)  # arch=tiny: channels of layer1..4
    # "conv7": the ResNet stem (7x7 conv stride 2 + 3x3 max-pool); "patch4": 4x4 space-to-depth + 1x1 conv (no
    # torchvision weights: from scratch only; ~5x cheaper on a CPU, half the cost of the tiny encoder)
    stem: StemKind = "conv7"
    channels_last: bool = False  # run the encoder in NHWC memory layout (faster oneDNN convolutions on CPUs)
    # "bgr": the authors' input: mmcv's imnormalize(to_rgb=True) on PIL's RGB array swaps R and B before the RGB
    # mean/std, so their networks see (B - 123.675)/58.395, (G - ...), (R - 103.53)/57.375 (model.inputs)
    channel_order: ChannelOrder = "rgb"


@dataclass
class ImageNeckConfig:
    channels_per_level: int = 128  # SECOND-FPN: 4 levels x 128 -> 512 ch at stride 16


@dataclass
class DepthConfig:
    start: float = 1.0  # depth bins [start, stop) in steps of `step` (paper: 1-52 m, 0.5 -> 102 bins)
    stop: float = 52.0
    step: float = 0.5
    mid_channels: int = 256
    context_channels: int = 80  # C of the BEV features
    num_res_blocks: int = 3
    camera_aware: bool = True  # SE gating by the 33 camera parameters
    loss_weight: float = 3.0
    # LiDAR depth -> bin: "nearest" centres bin k on its frustum depth (unbiased); "floor" = official
    target_rounding: DepthRounding = "nearest"
    dcn: bool = False  # DCNv2 3x3 refinement (the authors'; paper presets: on) instead of a plain 3x3 conv
    first_block_conv_shortcut: bool = False  # official ResNetForBEVDet: 3x3 conv shortcut on the first block

    def bins(self) -> "DepthBins":
        from polarbevdet.model.frustum import DepthBins

        return DepthBins(start=self.start, stop=self.stop, step=self.step)

    @property
    def num_bins(self) -> int:
        return self.bins().num_bins


@dataclass
class GridConfig:
    """The BEV grid of a model; its defaults are the grid classes' own (`geometry.grids`: the paper's polar
    256 azimuth x 64 radius bins over 0-51.2 m and its Cartesian twin 128 x 128 over ±51.2 m), written once there.

    `azimuth_range` = (θ0, θ1) in radians, θ0 ∈ [-π, π), θ0 < θ1 ≤ θ0 + 2π: the polar columns cover [θ0, θ1). The
    default full turn (-π, π) is periodic; a partial range (the authors' Waymo grid: ±0.64π) has two ends, and on
    it `circular_azimuth` has nothing to wrap: every BEV convolution, heatmap and temporal alignment then uses zeros
    beyond the ends (`circular` is False), whatever `circular_azimuth` says (docs/conventions.md)."""

    kind: GridKind = "polar"
    n_azimuth: int = PolarGrid.n_azimuth  # polar columns
    n_radius: int = PolarGrid.n_radius  # polar rows
    r_min: float = PolarGrid.r_min
    r_max: float = PolarGrid.r_max
    n_x: int = CartesianGrid.n_x  # Cartesian columns
    n_y: int = CartesianGrid.n_y  # Cartesian rows
    x_min: float = CartesianGrid.x_min
    x_max: float = CartesianGrid.x_max
    y_min: float = CartesianGrid.y_min
    y_max: float = CartesianGrid.y_max
    z_min: float = PolarGrid.z_min  # (the same z window for both kinds)
    z_max: float = PolarGrid.z_max
    circular_azimuth: bool = True  # periodic padding along θ for polar maps (official code: zero padding)
    azimuth_range: tuple[float, float] = (PolarGrid.theta_min, PolarGrid.theta_max)  # polar [θ0, θ1), radians

    def build(self) -> PolarGrid | CartesianGrid:
        if self.kind == "polar":
            theta_min, theta_max = self.azimuth_range
            return PolarGrid(n_azimuth=self.n_azimuth, n_radius=self.n_radius, r_min=self.r_min,
                             r_max=self.r_max, z_min=self.z_min, z_max=self.z_max, theta_min=theta_min,
                             theta_max=theta_max)
        return CartesianGrid(n_x=self.n_x, n_y=self.n_y, x_min=self.x_min, x_max=self.x_max,
                             y_min=self.y_min, y_max=self.y_max, z_min=self.z_min, z_max=self.z_max)

    @property
    def circular(self) -> bool:
        """Whether BEV convolutions wrap along columns: only a polar grid over a full turn, with `circular_azimuth`."""
        return self.kind == "polar" and self.circular_azimuth and self.full_turn

    @property
    def full_turn(self) -> bool:
        """The polar azimuth range is a whole turn (periodic columns; `geometry.grids.PolarGrid.periodic`)."""
        return is_full_turn(*self.azimuth_range)


@dataclass
class ViewTransformerConfig:
    fast_pooling: bool = True
    cache_plan: bool = True
    # frustum columns at feature-cell centres ("centre") or end-aligned as the official code ("official")
    frustum_placement: FrustumPlacement = "centre"
    # BEV cell of a lifted point: "floor" (θ = π wraps to column 0) or "truncate" (the authors' `.long()`: φ = π
    # dropped, z ∈ (z_min - Δz, z_max) kept in the single height bin; geometry.grids_torch.cell_index)
    binning: BEVBinning = "floor"


@dataclass
class BEVEncoderConfig:
    pre_blocks: int = 2  # BasicBlocks at C channels, stride 1, before temporal fusion (official CustomResNet)
    pre_embed: bool = True  # then two 1x1 conv + BN + ReLU (official `embed`)
    layers: tuple[int, ...] = (2, 2, 2)  # CustomResNet: blocks per stage, each stage stride 2
    channels: tuple[int, ...] | None = None  # per stage; None -> (C, 2C, 4C) with C the input channels
    neck_mid_channels: int = 512  # FPN-LSS
    out_channels: int = 256  # what the head sees, at full grid resolution
    pre_conv_shortcut: bool = False  # official CustomResNet: first pre-process block has a 3x3 conv shortcut
    embed_bias: bool = False  # official `embed`: its 1x1 convs have a bias (redundant before BatchNorm)
    fpn_align_corners: bool = False  # official FPN-LSS upsampling (not periodic: needs circular_azimuth off)


@dataclass
class SAEConfig:
    position: SAEPosition = "before_bev_encoder"  # paper Tab. SAE: C (before the BEV encoder) is best
    mid_channels: int = 128
    clamp_eps: float = 0.0  # official SegHead: sigmoid clamped to [1e-4, 1 - 1e-4]; 0 = the paper's formula


@dataclass
class TemporalConfig:
    """Temporal fusion (`polarbevdet.model.temporal`, docs/temporal.md); history_frames = 0: single frame."""

    history_frames: int = 0  # N_t: 0 single frame, 1 BEVDet4D-like, 16 the paper (official history_cat_num)
    frame_channels: int = 80  # per-frame 1x1 conv (C + 1 time channel -> this), official 81 -> 80
    fused_channels: int = 160  # 1x1 conv of the (N_t + 1) concatenated frames -> this, official 160
    time_scale: float = 1.0  # time channel = time_scale x Δt in seconds (official: Δframes x 0.5 s)
    # "direct": each history map keeps its own pose, aligned once to the current frame; "recursive": the
    # authors' aligned maps re-warped every step (compounding resampling)
    align_mode: TemporalAlignMode = "direct"
    # where the current cells are sampled in the previous map: "centre" (cell centres, the pooling's convention) or
    # "edge" (the authors' gen_grid: −π + iΔθ, r_min + jΔr, integers taken as positions in both maps)
    sample_positions: SamplePositions = "centre"
    # beyond the outermost sample positions: "inside" (rows clamped, zero only past r_max / outside the square) or
    # "zeros" (the authors' grid_sample zero padding: the last row blends with zeros; polar columns follow
    # grid.circular_azimuth)
    outer_padding: OuterPadding = "inside"
    # the time channel: "timestamps" (Δt of the key frames in s) or "frames" (Δframes × 0.5 s, the authors')
    time_channel: TimeChannel = "timestamps"


@dataclass
class StereoConfig:
    """Short-term temporal stereo in the depth net (`polarbevdet.model.stereo`, docs/stereo.md); needs
    temporal.history_frames >= 1 (its previous frame lives in the temporal memory). Defaults: the authors' sizes."""

    enabled: bool = False
    stride: int = 4  # output stride of the stereo features (the authors' 4: 64 x 176 at 256 x 704)
    neck_channels_per_level: int = 64  # SECOND-FPN on the detached encoder levels (4 x 64)
    neck_mid_channels: int = 128  # final 3x3 conv + BN + ReLU
    channels: int = 64  # final 1x1 conv -> C, L2-normalised
    hypotheses: int = 7  # K depth hypotheses per cell from the mono logits
    groups: int = 8  # group-wise correlation (C / groups channels per group)
    sigma: float = 2.0  # Gaussian suppression around each chosen bin, in bins
    # no previous frame (start of a sequence): "skip" adds no stereo term; "self" matches a copy of the frame (authors)
    start_mode: StereoStartMode = "skip"
    # the stride-s pixel grid: "centre" (cell j at pixel s·j + s/2 − ½, integer pixels are centres) or "official"
    # (the authors': s·j + s/2, sampled at u′/W·2 − 1: pixel centres at +½; docs/stereo.md)
    pixel_grid: StereoPixelGrid = "centre"


@dataclass
class HeadConfig:
    enabled: bool = True
    share_channels: int = 64
    head_channels: int = 64
    heatmap_weight: float = 6.0  # Gaussian focal loss weight (official loss_cls weight)
    reg_weight: float = 1.5  # L1 weight of each regression group
    velocity_weight: float = 1.0  # multiplies the velocity group (official single-frame phase: 0.2)
    num_convs: int = 2  # convs per output branch incl. the final one (official SeparateHead: 2)
    final_kernel: int = 3  # kernel of each branch's final conv (official: 3)
    min_radius: int = 2
    gaussian_overlap: float = 0.1
    score_threshold: float = 0.1
    top_k: int = 500
    nms_iou: float = 0.2
    weight: float = 1.0  # multiplies every head loss term in `BEVDetector.loss`


@dataclass
class Aux2DConfig:
    enabled: bool = True  # training-only 2D branch on the stride-16 image features
    mid_channels: int = 256
    cls_weight: float = 2.0  # quality focal loss
    l1_weight: float = 5.0
    giou_weight: float = 2.0
    center_weight: float = 10.0
    heatmap_weight: float = 1.0
    weight: float = 1.0  # multiplies every aux loss term in `BEVDetector.loss`
    # painter's occlusion filter of the 2D targets: keep a box if >= min_visible of it is not covered by
    # nearer boxes (0 = off). The authors': 1e-6 ("any pixel visible") at stride 1 + keep_farthest (heads.md)
    min_visible: float = 0.0
    occlusion_stride: int = 8  # raster cell of the occlusion test in pixels
    occlusion_keep_farthest: bool = False  # the authors' quirk: the farthest box always survives
    tower_bias: bool = False  # official AuxHead: the 3x3 tower convs have a bias (before GroupNorm)


@dataclass
class DataConfig:
    image_size: tuple[int, int] = (256, 704)  # (H, W) of the network input (augmented image)
    mean: tuple[float, float, float] = (123.675, 116.28, 103.53)  # RGB, 0-255 scale
    std: tuple[float, float, float] = (58.395, 57.12, 57.375)
    align_camera_center: bool = True  # BEV origin at the mean xy of the camera positions (facts §9.1)
    filter_empty_gt: bool = True  # drop GT boxes with 0 LiDAR + radar points (as the authors' infos)
    gt_xy_range: tuple[float, float, float, float] = (-51.2, -51.2, 51.2, 51.2)  # x0, y0, x1, y1 in BEV
    depth_stride: int = 16  # LiDAR depth target cell = image-neck feature cell
    # unknown (NaN) GT velocity: "ignore" leaves it out of the loss; "zero" trains it as 0 m/s (the authors')
    nan_velocity: NanVelocity = "ignore"
    # how the model reads `post_T_img`: "exact" (pixel centres at integers, as the data layer writes it) or
    # "official" (the authors' BEVDet post_rot/post_tran, written for pixel corners and applied to the intrinsics'
    # centres: T(½)·post_T_img·T(−½), model.inputs); the images are unchanged
    image_aug_matrix: ImageAugMatrix = "exact"


@dataclass
class AugmentConfig:
    # image (train); resize = W_in / W_src + U(resize_jitter); test: W_in / W_src + test_resize_jitter
    image_aug: bool = True
    resize_jitter: tuple[float, float] = (-0.06, 0.11)
    bottom_crop_frac: tuple[float, float] = (0.0, 0.0)  # fraction of the resized height cut off the bottom
    flip_prob: float = 0.5
    rot_deg: tuple[float, float] = (-5.4, 5.4)
    test_resize_jitter: float = 0.0
    # BEV (BDA, train only)
    bda: bool = True
    bda_rot_deg: tuple[float, float] = (-22.5, 22.5)
    bda_scale: tuple[float, float] = (0.95, 1.05)
    bda_flip_dx_prob: float = 0.5
    bda_flip_dy_prob: float = 0.5


@dataclass
class ModelConfig:
    name: str = "custom"
    image_encoder: ImageEncoderConfig = field(default_factory=ImageEncoderConfig)
    image_neck: ImageNeckConfig = field(default_factory=ImageNeckConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    view_transformer: ViewTransformerConfig = field(default_factory=ViewTransformerConfig)
    bev_encoder: BEVEncoderConfig = field(default_factory=BEVEncoderConfig)
    sae: SAEConfig = field(default_factory=SAEConfig)
    temporal: TemporalConfig = field(default_factory=TemporalConfig)
    stereo: StereoConfig = field(default_factory=StereoConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    aux2d: Aux2DConfig = field(default_factory=Aux2DConfig)
    data: DataConfig = field(default_factory=DataConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    @property
    def feature_size(self) -> tuple[int, int]:
        """(Hf, Wf) of the stride-16 image features."""
        h, w = self.data.image_size
        return (h // 16, w // 16)


# ------------------------------------------------------------------------------------------ validation
def validate_config(cfg: ModelConfig) -> ModelConfig:
    """Check cross-field constraints; raise a one-line UserError naming the field. Returns cfg."""
    h, w = cfg.data.image_size
    if h <= 0 or w <= 0 or h % 32 or w % 32:
        raise UserError(f"data.image_size={h},{w}: both sides must be positive multiples of 32 "
                        "(the encoder has stride 32)")
    d = cfg.depth
    if not (0 < d.start < d.stop) or d.step <= 0:
        raise UserError(f"depth: need 0 < start < stop and step > 0, got start={d.start} stop={d.stop} step={d.step}")
    g = cfg.grid
    if g.kind == "polar" and (g.n_azimuth <= 0 or g.n_radius <= 0 or not 0 <= g.r_min < g.r_max):
        raise UserError(f"grid: invalid polar grid n_azimuth={g.n_azimuth} n_radius={g.n_radius} "
                        f"r=[{g.r_min}, {g.r_max})")
    why = check_azimuth_range(*g.azimuth_range)
    if why is not None:
        raise UserError(f"grid.azimuth_range={g.azimuth_range[0]!r},{g.azimuth_range[1]!r} (radians): {why}")
    if g.kind == "cartesian" and (g.n_x <= 0 or g.n_y <= 0 or g.x_min >= g.x_max or g.y_min >= g.y_max):
        raise UserError("grid: invalid Cartesian grid extents or sizes")
    if g.z_min >= g.z_max:
        raise UserError(f"grid: z_min={g.z_min} must be below z_max={g.z_max}")
    rows, cols = (g.n_radius, g.n_azimuth) if g.kind == "polar" else (g.n_y, g.n_x)
    levels = len(cfg.bev_encoder.layers)
    if levels < 1:
        raise UserError("bev_encoder.layers: need at least one stage")
    if cfg.bev_encoder.channels is not None and len(cfg.bev_encoder.channels) != levels:
        raise UserError(f"bev_encoder.channels: {len(cfg.bev_encoder.channels)} values for {levels} stages")
    div = 2**levels
    if rows % div or cols % div:
        raise UserError(f"grid: {rows}x{cols} cells must be divisible by {div} (2^{levels} BEV encoder stages)")
    if cfg.image_encoder.stem != "conv7" and cfg.image_encoder.pretrained is not None:
        raise UserError(f"image_encoder.stem={cfg.image_encoder.stem}: torchvision weights need the conv7 stem; "
                        "train this stem from scratch (image_encoder.pretrained=none)")
    if cfg.head.num_convs < 1 or cfg.head.final_kernel not in (1, 3, 5):
        raise UserError(f"head: num_convs={cfg.head.num_convs} (expected >= 1) and final_kernel="
                        f"{cfg.head.final_kernel} (expected 1, 3 or 5)")
    if cfg.image_encoder.frozen_stages < -1 or cfg.image_encoder.frozen_stages > 4:
        raise UserError(f"image_encoder.frozen_stages={cfg.image_encoder.frozen_stages}: expected -1..4")
    t = cfg.temporal
    if not 0 <= t.history_frames <= 64:
        raise UserError(f"temporal.history_frames={t.history_frames}: expected 0 (single frame) to 64")
    if t.history_frames and (t.frame_channels < 1 or t.fused_channels < 1):
        raise UserError(f"temporal: frame_channels={t.frame_channels} and fused_channels={t.fused_channels} "
                        "must be positive")
    st = cfg.stereo
    if st.enabled:
        if not t.history_frames:
            raise UserError("stereo.enabled=true needs temporal.history_frames >= 1: the previous frame's stereo "
                            "features live in the temporal memory")
        if st.stride not in (4, 8, 16) or min(st.neck_channels_per_level, st.neck_mid_channels, st.channels) < 1:
            raise UserError(f"stereo: stride={st.stride} must be 4, 8 or 16 and the neck channels positive")
        if st.groups < 1 or st.channels % st.groups:
            raise UserError(f"stereo.groups={st.groups} must divide stereo.channels={st.channels}")
        if not 1 <= st.hypotheses <= d.bins().num_bins or st.sigma <= 0:
            raise UserError(f"stereo: hypotheses={st.hypotheses} must be in 1..{d.bins().num_bins} (the depth bins) "
                            f"and sigma={st.sigma} positive")
    if cfg.bev_encoder.fpn_align_corners and g.circular:
        raise UserError("bev_encoder.fpn_align_corners=true is not periodic in azimuth: it needs "
                        "grid.circular_azimuth=false on a polar grid")
    if not 0.0 <= cfg.sae.clamp_eps < 0.5:
        raise UserError(f"sae.clamp_eps={cfg.sae.clamp_eps}: expected 0 <= eps < 0.5")
    if not 0.0 <= cfg.aux2d.min_visible <= 1.0 or cfg.aux2d.occlusion_stride < 1:
        raise UserError(f"aux2d: min_visible={cfg.aux2d.min_visible} must be in [0, 1] and "
                        f"occlusion_stride={cfg.aux2d.occlusion_stride} at least 1")
    if cfg.data.depth_stride != 16:
        raise UserError(f"data.depth_stride={cfg.data.depth_stride}: the image neck works at stride 16")
    for name in ("resize_jitter", "rot_deg", "bda_rot_deg", "bda_scale", "bottom_crop_frac"):
        lo, hi = getattr(cfg.augment, name)
        if lo > hi:
            raise UserError(f"augment.{name}=({lo}, {hi}): lower bound above upper bound")
    for name in ("flip_prob", "bda_flip_dx_prob", "bda_flip_dy_prob"):
        p = getattr(cfg.augment, name)
        if not 0.0 <= p <= 1.0:
            raise UserError(f"augment.{name}={p}: expected a probability in [0, 1]")
    return cfg


# ------------------------------------------------------------------------------- overrides / dict / JSON
def apply_overrides(cfg: ModelConfig, overrides: Sequence[str]) -> ModelConfig:
    """Return a validated copy of `cfg` with `section.field=value` overrides applied in order."""
    return validate_config(typed_config.apply_overrides(cfg, overrides, what="the model config"))


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Nested plain dict (tuples as lists): JSON-serialisable."""
    return typed_config.to_dict(cfg)


def config_from_dict(data: dict[str, Any]) -> ModelConfig:
    return typed_config.from_dict(ModelConfig, data, what="config")


def config_to_json(cfg: ModelConfig) -> str:
    return json.dumps(config_to_dict(cfg), indent=2)


def config_from_json(text: str) -> ModelConfig:
    """A model config from JSON text, read strictly (`utils.strict_json`: repeated keys and deep nesting are errors)."""
    return validate_config(config_from_dict(strict_json.loads(text, source="model config")))

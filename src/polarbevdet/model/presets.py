"""The named model presets: `PRESETS[name]()` builds a fresh `ModelConfig`, `get_preset(name)` the same, validated,
with a one-line error for an unknown name; `official_switches(cfg)` turns every documented difference to the
authors' value (docs/model.md, "Where we differ").

Every number of the paper presets comes from `../shared/specs/official_implementation_facts.md` §2–3 (the
authors' `r50_704x256_24e.py`) or the paper's Implementation Details; where we deviate it says so. The types and
their validation are `model.config`.

Each `*-cartesian` preset is its polar twin with `grid.kind` changed, written out as a function of its own (the
repeated shape is deliberate: every preset name leads to a function that says what it is).
"""

from __future__ import annotations

import math
from typing import Callable

from polarbevdet.errors import UserError
from polarbevdet.model.config import (
    BEVEncoderConfig,
    DepthConfig,
    GridConfig,
    GridKind,
    ImageEncoderConfig,
    ModelConfig,
    StereoConfig,
    validate_config,
)


def paper_r50_polar() -> ModelConfig:
    """The authors' R50 256x704 model (facts §2), single frame (`polarbevdet-r50` adds the temporal fusion)."""
    cfg = ModelConfig(name="paper-r50-polar")
    cfg.image_encoder.with_checkpoint = True
    cfg.depth.dcn = True  # the authors' DCNv2 (pure PyTorch here; tiny presets keep the plain conv for speed)
    return cfg


def paper_r50_cartesian() -> ModelConfig:
    """The same model on the LSS Cartesian grid (128 x 128 over ±51.2 m), Cartesian head."""
    cfg = paper_r50_polar()
    cfg.name = "paper-r50-cartesian"
    cfg.grid.kind = "cartesian"
    return cfg


def tiny_polar() -> ModelConfig:
    """A model that learns fast on 2 CPU cores (tuned with scripts/learn_synthetic.py; docs/training.md):
    128x352 input, tiny ResNet with a space-to-depth stem in NHWC layout, 51 depth bins of 1 m, a 128x32 polar
    grid (2.8° x 1.6 m cells), a 32-channel BEV encoder, single-conv head branches, no data augmentation.

    Measured at 600 steps of batch 4 on the held-out synthetic world (same budget each, one change at a
    time): no augmentation 0.066 vs 0.049 held-out mAP (the budget underfits: the model scored the same on its
    own training scenes as on held-out ones, so augmentation only slowed fitting); the 2D auxiliary head on
    0.049 vs off 0.033; the stem, NHWC, single-conv branches and 32 BEV channels ~1.9x the samples/s at
    equal or better mAP.

    The velocity loss x 4 (`head.velocity_weight`; a single-frame model keeps the recipe's x 0.2 on top): at 4800
    steps the temporal twin's held-out mAVE is 1.86, against 2.34 at x 2 and 3.50 for this single-frame preset, at
    NDS 0.267 vs 0.251 (docs/results.md §1.1); at half that budget its detection is still behind (§1.2)."""
    cfg = ModelConfig(name="tiny-polar")
    cfg.data.image_size = (128, 352)
    cfg.image_encoder = ImageEncoderConfig(arch="tiny", frozen_stages=-1, stem="patch4", channels_last=True)
    cfg.image_neck.channels_per_level = 32
    cfg.depth = DepthConfig(start=1.0, stop=52.0, step=1.0, mid_channels=64, context_channels=32,
                            num_res_blocks=1)
    cfg.grid = GridConfig(kind="polar", n_azimuth=128, n_radius=32, n_x=64, n_y=64)  # 4096 cells either way
    cfg.bev_encoder = BEVEncoderConfig(pre_blocks=1, layers=(1, 1, 1), neck_mid_channels=32, out_channels=32)
    cfg.sae.mid_channels = 16
    cfg.head.share_channels = 32
    cfg.head.head_channels = 32
    cfg.head.num_convs = 1
    cfg.head.min_radius = 1
    cfg.head.velocity_weight = 4.0
    cfg.aux2d.mid_channels = 64
    cfg.augment.image_aug = False
    cfg.augment.bda = False
    return cfg


def tiny_cartesian() -> ModelConfig:
    cfg = tiny_polar()
    cfg.name = "tiny-cartesian"
    cfg.grid.kind = "cartesian"
    return cfg


def _with_history(cfg: ModelConfig, name: str, history_frames: int) -> ModelConfig:
    cfg.name = name
    cfg.temporal.history_frames = history_frames
    return cfg


def polarbevdet_r50() -> ModelConfig:
    """The paper's model: `paper-r50-polar` + polar temporal fusion of 16 history frames (80 per frame, 160) + the
    short-term temporal stereo of the authors' SOLOFusion-style depth net."""
    cfg = _with_history(paper_r50_polar(), "polarbevdet-r50", 16)
    cfg.stereo.enabled = True
    return cfg


def polarbevdet_r50_cartesian() -> ModelConfig:
    """Its Cartesian twin (Cartesian view transformer, alignment and head)."""
    cfg = _with_history(paper_r50_cartesian(), "polarbevdet-r50-cartesian", 16)
    cfg.stereo.enabled = True
    return cfg


def _lss_baseline(name: str, *, kind: GridKind, history_frames: int, depth_supervision: bool) -> ModelConfig:
    """The paper's generalisation table (Tab. "LSS-based baselines and their polar versions") as ports onto this
    code base: the paper-r50 pipeline (input, ResNet-50, depth bins, grid, BEV encoder, CenterHead) without
    PolarBEVDet's own additions (SAE, 2D auxiliary head); depth supervision and the camera-aware depth net are
    BEVDepth's, temporal frames BEVDet4D's. Not the baselines' original configs (their depth ranges, widths)."""
    cfg = paper_r50_polar() if kind == "polar" else paper_r50_cartesian()
    cfg.sae.position = "none"
    cfg.aux2d.enabled = False
    cfg.depth.camera_aware = depth_supervision
    cfg.depth.loss_weight = 3.0 if depth_supervision else 0.0
    return _with_history(cfg, name, history_frames)


def bevdet(kind: GridKind) -> ModelConfig:
    """BEVDet: single frame, no depth supervision."""
    return _lss_baseline(f"bevdet-{kind}", kind=kind, history_frames=0, depth_supervision=False)


def bevdet4d(kind: GridKind) -> ModelConfig:
    """BEVDet4D: BEVDet + one aligned history frame."""
    return _lss_baseline(f"bevdet4d-{kind}", kind=kind, history_frames=1, depth_supervision=False)


def bevdepth(kind: GridKind) -> ModelConfig:
    """BEVDepth: LiDAR depth supervision + camera-aware depth net, with one history key frame (its reported
    R50 results use two key frames; the table's mAVE 0.36, like BEVDet4D's, is only reachable with history)."""
    return _lss_baseline(f"bevdepth-{kind}", kind=kind, history_frames=1, depth_supervision=True)


def tiny_temporal_polar() -> ModelConfig:
    """`tiny-polar` with 2 history frames (32 channels per frame, 32 fused, so the SAE, BEV encoder and head
    are exactly tiny-polar's): a temporal model for the CPU and the single-frame twin's comparison."""
    cfg = _with_history(tiny_polar(), "tiny-temporal-polar", 2)
    cfg.temporal.frame_channels = 32
    cfg.temporal.fused_channels = 32
    return cfg


def tiny_temporal_cartesian() -> ModelConfig:
    cfg = tiny_temporal_polar()
    cfg.name = "tiny-temporal-cartesian"
    cfg.grid.kind = "cartesian"
    return cfg


def tiny_temporal_stereo_polar() -> ModelConfig:
    """`tiny-temporal-polar` + the temporal stereo with a small neck (4 x 8 -> 16 -> 16 channels at stride 4, 7
    hypotheses, 4 groups of 4 channels). `stereo.enabled=false` gives back `tiny-temporal-polar` exactly."""
    cfg = tiny_temporal_polar()
    cfg.name = "tiny-temporal-stereo-polar"
    cfg.stereo = StereoConfig(enabled=True, neck_channels_per_level=8, neck_mid_channels=16, channels=16, groups=4)
    return cfg


def tiny_temporal_stereo_cartesian() -> ModelConfig:
    cfg = tiny_temporal_stereo_polar()
    cfg.name = "tiny-temporal-stereo-cartesian"
    cfg.grid.kind = "cartesian"
    return cfg


def official_switches(cfg: ModelConfig) -> ModelConfig:
    """Switch every behaviour where our defaults deliberately differ from the authors' code to theirs (the
    table "Where we differ from the authors" in docs/model.md lists each with its reason). In place; returns cfg."""
    cfg.view_transformer.frustum_placement = "official"  # end-aligned linspace frustum
    cfg.depth.target_rounding = "floor"  # LiDAR depth -> bin by truncation
    cfg.depth.dcn = True
    cfg.depth.first_block_conv_shortcut = True  # ResNetForBEVDet's first block
    cfg.grid.circular_azimuth = False  # zero padding at the ±π seam (convs, heatmaps, temporal sampling)
    cfg.bev_encoder.fpn_align_corners = True
    cfg.bev_encoder.pre_conv_shortcut = True  # CustomResNet's first pre-process block
    cfg.bev_encoder.embed_bias = True
    cfg.sae.clamp_eps = 1e-4
    cfg.aux2d.min_visible = 1e-6  # any visible pixel, calibrated on the real fixtures (docs/heads.md)
    cfg.aux2d.occlusion_stride = 1
    cfg.aux2d.occlusion_keep_farthest = True
    cfg.aux2d.tower_bias = True
    cfg.data.nan_velocity = "zero"
    cfg.temporal.align_mode = "recursive"  # the authors' compounding re-warp (temporal fusion's switch)
    cfg.stereo.start_mode = "self"  # a sequence's first frame matched against itself (the authors' memory refill)
    cfg.stereo.pixel_grid = "official"  # the stride-4 grid at 4j + 2, sampled at u'/W·2 - 1
    cfg.temporal.sample_positions = "edge"  # gen_grid: -π + iΔθ, jΔr
    cfg.temporal.outer_padding = "zeros"  # grid_sample's zero padding
    cfg.temporal.time_channel = "frames"  # Δframes x 0.5 s
    cfg.view_transformer.binning = "truncate"  # `.long()`: φ = π dropped, their z window
    cfg.image_encoder.channel_order = "bgr"  # imnormalize(to_rgb=True) of PIL's RGB
    cfg.data.image_aug_matrix = "official"  # BEVDet's post_rot / post_tran
    return cfg


def paper_r50_polar_official() -> ModelConfig:
    """The authors' R50 model as published: 16 history frames, every official behaviour (`official_switches`).
    Includes the temporal-stereo depth branch (`polarbevdet-r50` has it on)."""
    cfg = official_switches(polarbevdet_r50())
    cfg.name = "paper-r50-polar-official"
    return cfg


def paper_r50_cartesian_official() -> ModelConfig:
    """Its Cartesian twin: the official behaviours on the 128 x 128 Cartesian grid and head."""
    cfg = official_switches(polarbevdet_r50_cartesian())
    cfg.name = "paper-r50-cartesian-official"
    return cfg


def _r101(cfg: ModelConfig, name: str) -> ModelConfig:
    """The paper's large setting on top of an R50 preset: ResNet-101 at 512 x 1408 (features 32 x 88) and the polar
    grid "increased to 384 x 96 only when a large backbone is used" (384 azimuth x 96 radius, 0-51.2 m); a
    Cartesian preset gets 192 x 192 cells over ±51.2 m (0.533 m), as many as 384 x 96 (as the R50 twins:
    128 x 128 = 256 x 64)."""
    cfg.name = name
    cfg.image_encoder.arch = "resnet101"
    cfg.data.image_size = (512, 1408)
    cfg.grid.n_azimuth, cfg.grid.n_radius = 384, 96
    cfg.grid.n_x = cfg.grid.n_y = 192
    return cfg


def paper_r101_polar() -> ModelConfig:
    """The paper's R101 model (config only, needs GPUs): `polarbevdet-r50` (16 history frames, the temporal stereo)
    with ResNet-101 at 512 x 1408 and the polar grid 384 x 96."""
    return _r101(polarbevdet_r50(), "paper-r101-polar")


def paper_r101_cartesian() -> ModelConfig:
    """Its Cartesian twin (192 x 192 cells, the same temporal and stereo branches)."""
    return _r101(polarbevdet_r50_cartesian(), "paper-r101-cartesian")


def paper_r101_polar_single_frame() -> ModelConfig:
    """The R101 setting without history and stereo (`paper-r50-polar` scaled up): the single-frame ablation."""
    return _r101(paper_r50_polar(), "paper-r101-polar-single-frame")


def paper_r101_cartesian_single_frame() -> ModelConfig:
    return _r101(paper_r50_cartesian(), "paper-r101-cartesian-single-frame")


# The authors' Waymo grid (facts §8, `polarbevdet_waymo/r101_832x1920_24e.py`): five cameras covering the front and
# sides, azimuth ±0.64π in 256 bins (π/200 each), radius 0-75 m in 96 bins, z -3...4 m, 8 history frames.
WAYMO_AZIMUTH = (-0.64 * math.pi, 0.64 * math.pi)


def waymo_r101_polar() -> ModelConfig:
    """The authors' Waymo configuration (config only, needs GPUs): the paper's temporal + stereo R101 model at
    832 x 1920 on the partial polar grid above (ends, not a seam: zero padding, clipped Gaussians), 8 history
    frames. Not given by the facts and chosen here: depth bins 1-76 m by 0.5 m (the grid's 75 m radius, the
    nuScenes step), the stereo branch kept (the nuScenes paper model's). The rig (5 cameras) comes from the data."""
    cfg = _r101(polarbevdet_r50(), "waymo-r101-polar")
    cfg.data.image_size = (832, 1920)
    cfg.grid.n_azimuth, cfg.grid.n_radius = 256, 96
    cfg.grid.r_min, cfg.grid.r_max = 0.0, 75.0
    cfg.grid.z_min, cfg.grid.z_max = -3.0, 4.0
    cfg.grid.azimuth_range = WAYMO_AZIMUTH
    cfg.temporal.history_frames = 8
    cfg.depth.start, cfg.depth.stop, cfg.depth.step = 1.0, 76.0, 0.5
    return cfg


def tiny_waymo_polar() -> ModelConfig:
    """`tiny-polar` on the Waymo grid's field of view, for the CPU: azimuth ±0.64π in 80 columns (2.9°, tiny-polar's
    2.8°), radius 0-75 m in 48 rows (1.56 m, tiny-polar's 1.6 m), z -3...4 m, 50 depth bins of 1.5 m over 1-76 m.
    Single frame, as tiny-polar; the rig (e.g. make-synthetic --rig waymo5) comes from the data."""
    cfg = tiny_polar()
    cfg.name = "tiny-waymo-polar"
    cfg.grid.n_azimuth, cfg.grid.n_radius = 80, 48
    cfg.grid.r_min, cfg.grid.r_max = 0.0, 75.0
    cfg.grid.z_min, cfg.grid.z_max = -3.0, 4.0
    cfg.grid.azimuth_range = WAYMO_AZIMUTH
    cfg.depth.start, cfg.depth.stop, cfg.depth.step = 1.0, 76.0, 1.5
    return cfg


PRESETS: dict[str, Callable[[], ModelConfig]] = {
    "paper-r50-polar": paper_r50_polar,
    "paper-r50-cartesian": paper_r50_cartesian,
    "tiny-polar": tiny_polar,
    "tiny-cartesian": tiny_cartesian,
    "polarbevdet-r50": polarbevdet_r50,
    "polarbevdet-r50-cartesian": polarbevdet_r50_cartesian,
    "bevdet-polar": lambda: bevdet("polar"),
    "bevdet-cartesian": lambda: bevdet("cartesian"),
    "bevdet4d-polar": lambda: bevdet4d("polar"),
    "bevdet4d-cartesian": lambda: bevdet4d("cartesian"),
    "bevdepth-polar": lambda: bevdepth("polar"),
    "bevdepth-cartesian": lambda: bevdepth("cartesian"),
    "tiny-temporal-polar": tiny_temporal_polar,
    "tiny-temporal-cartesian": tiny_temporal_cartesian,
    "tiny-temporal-stereo-polar": tiny_temporal_stereo_polar,
    "tiny-temporal-stereo-cartesian": tiny_temporal_stereo_cartesian,
    "paper-r50-polar-official": paper_r50_polar_official,
    "paper-r50-cartesian-official": paper_r50_cartesian_official,
    "paper-r101-polar": paper_r101_polar,
    "paper-r101-cartesian": paper_r101_cartesian,
    "paper-r101-polar-single-frame": paper_r101_polar_single_frame,
    "paper-r101-cartesian-single-frame": paper_r101_cartesian_single_frame,
    "waymo-r101-polar": waymo_r101_polar,
    "tiny-waymo-polar": tiny_waymo_polar,
}


def get_preset(name: str) -> ModelConfig:
    if name not in PRESETS:
        raise UserError(f"unknown model preset '{name}'; expected one of: {', '.join(PRESETS)}")
    return validate_config(PRESETS[name]())

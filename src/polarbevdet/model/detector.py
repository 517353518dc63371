"""`BEVDetector`: the whole model (single frame or temporal), polar or Cartesian, and `build_model(cfg)`.

Data flow (shapes for the paper preset, B samples x N = 6 cameras):
    images (B, N, 3, 256, 704)
    -> image encoder (ResNet) -> 4 levels -> SECOND-FPN neck  image_features (B, N, 512, 16, 44)
    -> depth net  depth_logits (B, N, D=102, 16, 44) -> softmax over D = depth_probs; context (B, N, 80, 16, 44)
       [temporal stereo (`model.stereo`, optional): stereo neck on the detached encoder levels (B, N, 64, 64, 176),
        cost volume against the memory's previous frame -> stereo logits added to the mono logits before the softmax]
    -> view transformer (lift, bin, sum-splat onto the grid)  (B, 80, rows, cols)  polar: 64 x 256
    -> BEV pre-processing (BasicBlocks + embed)  [SAE "before_temporal"]
    -> temporal fusion (optional, `model.temporal`): N_t aligned history maps from the memory  (B, C', rows, cols)
       [SAE "before_bev_encoder", default]
    -> BEV encoder (CustomResNet + FPN-LSS)  bev (B, 256, rows, cols)  [SAE "after_bev_encoder"]
    -> detection head (CenterHead) -> head_out dict; 2D auxiliary head on image_features (training only).

`loss(batch, out)` returns the weighted terms: `loss_depth` (depth.loss_weight x BCE on LiDAR cells), the
head's terms x head.weight and the auxiliary head's terms x aux2d.weight; the training objective is their
sum. `predict(batch)` decodes the head (boxes in the BEV frame; `batch.ego_T_bev` maps them back to ego).

Temporal models (`is_temporal`, `history_frames` > 0): `forward(batch, memory=..., use_history=...)` takes the
explicit `TemporalMemory` of the previous step (None: every slot starts a sequence) and returns the next one in
`DetectorOutput.memory`; `use_history=False` is the single-frame warm-up (history filled from the current
frame). `predict_step(batch, memory=...)` returns (detections, next memory) for sequential inference.
Passing a memory to a single-frame model is an error; its `out.memory` is None. With the temporal stereo
(`stereo`, temporal models only) the memory also carries the previous frame's stereo features and camera geometry
(`TemporalMemory.stereo`); `use_history=False` refills the BEV history only: the stereo still matches the previous
frame, as the authors' warm-up does (docs/stereo.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from polarbevdet.data.loading.batch import Batch
from polarbevdet.model.depth_net import depth_loss
from polarbevdet.model.inputs import ModelInputs
from polarbevdet.model.precision import float32_region, to_float32
from polarbevdet.model.sae import SAE_POSITIONS
from polarbevdet.model.temporal.memory import TemporalMemory


@dataclass
class DetectorOutput:
    image_features: torch.Tensor  # B, N, C_img, Hf, Wf
    depth_logits: torch.Tensor  # B, N, D, Hf, Wf
    depth_probs: torch.Tensor  # B, N, D, Hf, Wf  softmax over D
    context: torch.Tensor  # B, N, C, Hf, Wf
    bev: torch.Tensor  # B, C_bev, rows, cols  what the head sees
    head_out: dict[str, torch.Tensor] | None = None
    aux_out: dict[str, torch.Tensor] | None = None
    memory: TemporalMemory | None = None  # temporal models: the memory for the next step (detached)
    stereo_logits: torch.Tensor | None = None  # B, N, D, Hf, Wf  the temporal-stereo term inside depth_logits


class BEVDetector(nn.Module):
    def __init__(
        self,
        *,
        image_encoder: nn.Module,
        image_neck: nn.Module,
        depth_net: nn.Module,
        view_transformer: nn.Module,
        sae: nn.Module | None = None,
        sae_position: str = "before_bev_encoder",
        bev_encoder: nn.Module,
        bev_preprocess: nn.Module | None = None,
        temporal: nn.Module | None = None,
        stereo: nn.Module | None = None,
        head: nn.Module | None = None,
        aux_head: nn.Module | None = None,
        depth_loss_weight: float = 3.0,
        depth_rounding: str = "nearest",
        head_weight: float = 1.0,
        aux_weight: float = 1.0,
        inputs: ModelInputs | None = None,
    ) -> None:
        """Submodules are built by the caller (`build_model`). `temporal`, if given (a
        `model.temporal.TemporalFusion`), is called as `temporal(bev (B, C, rows, cols), global_T_bev=,
        timestamps=, sequence_start=, memory=, use_history=) -> ((B, C', rows, cols), next memory)` between the
        BEV pre-processing and the BEV encoder. `sae_position` is one of `SAE_POSITIONS`; with `sae=None` it must be "none" (or is ignored
        when "none"). `stereo` (a `model.stereo.TemporalStereo`, temporal models only) adds the temporal-stereo
        term to the depth logits. `inputs` (`model.inputs.ModelInputs`): the authors' input conventions (channel
        order, image-augmentation matrix), applied to the batch's images and geometry; None: ours (unchanged)."""
        super().__init__()
        self.inputs = inputs if inputs is not None else ModelInputs()
        if sae_position not in SAE_POSITIONS:
            raise ValueError(f"sae_position '{sae_position}': expected one of {', '.join(SAE_POSITIONS)}")
        if (sae is None) != (sae_position == "none"):
            raise ValueError(f"sae_position '{sae_position}' needs an SAE module exactly when it is not 'none'")
        self.image_encoder = image_encoder
        self.image_neck = image_neck
        self.depth_net = depth_net
        self.view_transformer = view_transformer
        self.bev_preprocess = bev_preprocess if bev_preprocess is not None else nn.Identity()
        if stereo is not None and temporal is None:
            raise ValueError("the temporal stereo needs a temporal model: its previous frame lives in the memory")
        self.temporal = temporal
        self.stereo = stereo
        self.sae = sae
        self.sae_position = sae_position
        self.bev_encoder = bev_encoder
        self.head = head
        self.aux_head = aux_head
        self.depth_loss_weight = float(depth_loss_weight)
        self.depth_rounding = depth_rounding
        self.head_weight = float(head_weight)
        self.aux_weight = float(aux_weight)

    # ------------------------------------------------------------------------------------------ forward
    def encode_images(self, images: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        """(B, N, 3, H, W) -> (encoder levels 4 x (B·N, c_i, H/s_i, W/s_i), features (B, N, C_img, H/16, W/16))."""
        b, n = images.shape[:2]
        images = self.inputs.images(images)  # B, N, 3, H, W  (the authors' channel order with channel_order=bgr)
        levels = self.image_encoder(images.flatten(0, 1))  # 4 x (B·N, c_i, H/s_i, W/s_i)
        feats = self.image_neck(levels)  # B·N, C_img, Hf, Wf
        return levels, feats.reshape(b, n, *feats.shape[1:])

    def extract_image_features(self, images: torch.Tensor) -> torch.Tensor:
        """(B, N, 3, H, W) -> (B, N, C_img, H/16, W/16)."""
        return self.encode_images(images)[1]

    def _sae(self, x: torch.Tensor, position: str) -> torch.Tensor:
        return self.sae(x) if self.sae is not None and self.sae_position == position else x

    @property
    def is_temporal(self) -> bool:
        return self.temporal is not None

    @property
    def history_frames(self) -> int:
        """N_t: history frames fused with the current one (0 for a single-frame model)."""
        return int(self.temporal.history_frames) if self.temporal is not None else 0

    def bev_stages(
        self,
        bev: torch.Tensor,
        *,
        global_T_bev: torch.Tensor | None = None,
        timestamps: torch.Tensor | None = None,
        sequence_start: torch.Tensor | None = None,
        memory: TemporalMemory | None = None,
        use_history: bool = True,
    ) -> tuple[torch.Tensor, TemporalMemory | None]:
        """View-transformer output (B, C, rows, cols) -> what the head sees (B, C_bev, rows, cols), and the next
        memory (None for single-frame models): pre-processing, SAE, temporal fusion, BEV encoder. The pose,
        timestamps (B,) and sequence starts (B,) are needed by temporal models only."""
        if self.temporal is None and memory is not None:
            raise ValueError("this detector is single-frame (no temporal fusion): it takes no memory")
        bev = self.bev_before_temporal(bev)  # B, C, rows, cols
        next_memory = None
        if self.temporal is not None:
            if global_T_bev is None or timestamps is None:
                raise ValueError("a temporal model needs global_T_bev and timestamps (Batch fields, data.dataset.collate)")
            bev, next_memory = self.temporal(bev, global_T_bev=global_T_bev, timestamps=timestamps,
                                             sequence_start=sequence_start, memory=memory,
                                             use_history=use_history)  # B, C', rows, cols
        return self.bev_after_temporal(bev), next_memory

    def bev_before_temporal(self, bev: torch.Tensor) -> torch.Tensor:
        """The part of `bev_stages` before the temporal fusion: pre-processing, SAE "before_temporal"."""
        return self._sae(self.bev_preprocess(bev), "before_temporal")

    def bev_after_temporal(self, bev: torch.Tensor) -> torch.Tensor:
        """The part of `bev_stages` after the temporal fusion: SAE "before_bev_encoder", the BEV encoder, SAE
        "after_bev_encoder" -> (B, C_bev, rows, cols). (`deploy.graph` runs the fusion between the two halves.)"""
        bev = self._sae(bev, "before_bev_encoder")
        bev = self.bev_encoder(bev)  # B, C_bev, rows, cols
        return self._sae(bev, "after_bev_encoder")

    def forward(self, batch: Batch, *, memory: TemporalMemory | None = None,
                use_history: bool = True) -> DetectorOutput:
        """`memory`/`use_history` only for temporal models (see the module docstring)."""
        if self.temporal is None and memory is not None:
            raise ValueError("this detector is single-frame (no temporal fusion): it takes no memory")
        if self.temporal is not None and batch.sequence_start is None:
            raise ValueError("a temporal model needs batch.sequence_start (data.dataset.collate sets it)")
        geometry = self.inputs.geometry(batch.geometry)  # the authors' post_T_img with image_aug_matrix=official
        levels, image_features = self.encode_images(batch.images)  # 4 x (B·N, ...), (B, N, C_img, Hf, Wf)
        depth_logits, context = self.depth_net(image_features, geometry)  # B, N, D, Hf, Wf / B, N, C, Hf, Wf
        stereo_logits = stereo_state = None
        if self.stereo is not None:
            if batch.global_T_bev is None:
                raise ValueError("the temporal stereo needs batch.global_T_bev (data.dataset.collate sets it)")
            stereo_features = self.stereo.features(levels, batch.images.shape[0])  # B, N, C_s, H/4, W/4 (detached in)
            stereo_logits, stereo_state = self.stereo(
                depth_logits, stereo_features, geometry, batch.global_T_bev,
                previous=None if memory is None else memory.stereo, sequence_start=batch.sequence_start)
            depth_logits = depth_logits + stereo_logits  # B, N, D, Hf, Wf  mono + stereo, before the softmax
        with float32_region(depth_logits.device):  # the depth distribution and its pooling (model.precision)
            depth_probs = to_float32(depth_logits).softmax(dim=2)  # B, N, D, Hf, Wf  float32
            bev = self.view_transformer(depth_probs, to_float32(context), geometry)  # B, C, rows, cols  float32
        bev, next_memory = self.bev_stages(bev, global_T_bev=batch.global_T_bev, timestamps=batch.timestamps,
                                           sequence_start=batch.sequence_start, memory=memory,
                                           use_history=use_history)  # B, C_bev, rows, cols
        if stereo_state is not None:
            next_memory = next_memory.with_stereo(stereo_state)
        head_out = self.head(bev) if self.head is not None else None
        aux_out = self.aux_head(image_features) if self.aux_head is not None and self.training else None
        return DetectorOutput(image_features=image_features, depth_logits=depth_logits, depth_probs=depth_probs,
                              context=context, bev=bev, head_out=head_out, aux_out=aux_out, memory=next_memory,
                              stereo_logits=stereo_logits)

    # --------------------------------------------------------------------------------------------- loss
    def heatmap_peaks(self, batch: Batch) -> torch.Tensor | None:
        """The focal-loss normaliser of this batch (heatmap cells equal to 1), or None without a head: the engine
        averages it over micro-batches and processes (`engine.step.heatmap_normalizer`)."""
        return None if self.head is None else self.head.count_peaks(batch.gt_boxes, batch.gt_labels)

    def loss(self, batch: Batch, out: DetectorOutput, *, heatmap_normalizer: torch.Tensor | float | None = None,
             velocity_weight: float | None = None) -> dict[str, torch.Tensor]:
        """Weighted loss terms (sum them for the objective), float32 with autocast off whatever the step's precision
        (`model.precision.POLICY`). `heatmap_normalizer`, `velocity_weight` (this step's weight of the velocity
        term, the engine's phase): see `CenterHead.loss`."""
        with float32_region(out.depth_probs.device):
            return self._loss(batch, out, heatmap_normalizer=heatmap_normalizer, velocity_weight=velocity_weight)

    def _loss(self, batch: Batch, out: DetectorOutput, *, heatmap_normalizer: torch.Tensor | float | None,
              velocity_weight: float | None) -> dict[str, torch.Tensor]:
        losses: dict[str, torch.Tensor] = {}
        if batch.depth_target is not None and self.depth_loss_weight > 0:
            target = batch.depth_target.to(out.depth_probs.device)
            losses["loss_depth"] = self.depth_loss_weight * depth_loss(
                out.depth_probs, target, bins=self.view_transformer.depth_bins, rounding=self.depth_rounding)
        if self.head is not None and out.head_out is not None and self.head_weight > 0:
            for k, v in self.head.loss(out.head_out, batch.gt_boxes, batch.gt_labels,
                                       heatmap_normalizer=heatmap_normalizer, velocity_weight=velocity_weight).items():
                losses[k] = self.head_weight * v
        if self.aux_head is not None and out.aux_out is not None and self.aux_weight > 0:
            image_size = tuple(batch.images.shape[-2:])
            for k, v in self.aux_head.loss(out.aux_out, batch.gt_boxes, batch.gt_labels, batch.geometry,
                                           image_size).items():
                losses[k] = self.aux_weight * v
        return losses

    @torch.no_grad()
    def predict(self, batch: Batch, *, memory: TemporalMemory | None = None, **decode_kwargs: Any) -> list:
        """Decoded detections per sample (the head's `Detections`: boxes (K, 9) in the BEV frame)."""
        return self.predict_step(batch, memory=memory, **decode_kwargs)[0]

    @torch.no_grad()
    def predict_step(self, batch: Batch, *, memory: TemporalMemory | None = None,
                     **decode_kwargs: Any) -> tuple[list, TemporalMemory | None]:
        """(detections per sample, the memory for the next frame): sequential inference carries the memory."""
        if self.head is None:
            raise RuntimeError("this detector has no detection head")
        out = self.forward(batch, memory=memory)
        with float32_region(out.bev.device):  # box decoding and NMS in float32 (model.precision.POLICY)
            return self.head.decode(out.head_out, **decode_kwargs), out.memory


def build_model(cfg) -> BEVDetector:
    """Build the detector described by a `ModelConfig` (validated first)."""
    from polarbevdet.model.bev_encoder import build_bev_encoder, build_bev_preprocess
    from polarbevdet.model.config import validate_config
    from polarbevdet.model.depth_net import build_depth_net
    from polarbevdet.model.image_encoder import build_image_encoder
    from polarbevdet.model.image_neck import build_image_neck
    from polarbevdet.model.sae import SpatialAttention
    from polarbevdet.model.stereo import build_stereo
    from polarbevdet.model.temporal import build_temporal_fusion
    from polarbevdet.model.view_transformer import ViewTransformer

    cfg = validate_config(cfg)
    encoder = build_image_encoder(cfg.image_encoder)
    neck = build_image_neck(cfg.image_neck, in_channels=encoder.out_channels, in_strides=encoder.out_strides)
    depth_net = build_depth_net(cfg.depth, in_channels=neck.out_channels)
    stereo = build_stereo(cfg, in_channels=encoder.out_channels, in_strides=encoder.out_strides)
    grid = cfg.grid.build()
    circular = cfg.grid.circular
    vt = ViewTransformer(grid=grid, depth_bins=cfg.depth.bins(), image_size=tuple(cfg.data.image_size),
                         feature_size=cfg.feature_size, fast_pooling=cfg.view_transformer.fast_pooling,
                         cache_plan=cfg.view_transformer.cache_plan,
                         frustum_placement=cfg.view_transformer.frustum_placement,
                         binning=cfg.view_transformer.binning)
    c = cfg.depth.context_channels
    pre = build_bev_preprocess(cfg.bev_encoder, channels=c, circular_azimuth=circular)
    temporal = build_temporal_fusion(cfg.temporal, grid=grid, in_channels=c, circular_azimuth=circular)
    c_fused = temporal.out_channels if temporal is not None else c  # what the positions after fusion see
    bev_encoder = build_bev_encoder(cfg.bev_encoder, in_channels=c_fused, circular_azimuth=circular)
    sae = None
    if cfg.sae.position != "none":
        sae_channels = {"before_temporal": c, "before_bev_encoder": c_fused}.get(cfg.sae.position,
                                                                                 bev_encoder.out_channels)
        sae = SpatialAttention(channels=sae_channels, mid_channels=cfg.sae.mid_channels, circular_azimuth=circular,
                               clamp_eps=cfg.sae.clamp_eps)
    head = None
    if cfg.head.enabled:
        from polarbevdet.model.heads.center_head import CenterHead

        h = cfg.head
        head = CenterHead(in_channels=bev_encoder.out_channels, grid=grid, share_channels=h.share_channels,
                          head_channels=h.head_channels, circular_azimuth=circular, heatmap_weight=h.heatmap_weight,
                          reg_weight=h.reg_weight, velocity_weight=h.velocity_weight, min_radius=h.min_radius,
                          gaussian_overlap=h.gaussian_overlap, score_threshold=h.score_threshold, top_k=h.top_k,
                          nms_iou=h.nms_iou, num_convs=h.num_convs, final_kernel=h.final_kernel)
    aux = None
    if cfg.aux2d.enabled:
        from polarbevdet.model.heads.aux2d import Aux2DHead

        a = cfg.aux2d
        aux = Aux2DHead(in_channels=neck.out_channels, stride=neck.out_stride, mid_channels=a.mid_channels,
                        cls_weight=a.cls_weight, l1_weight=a.l1_weight, giou_weight=a.giou_weight,
                        center_weight=a.center_weight, heatmap_weight=a.heatmap_weight, min_visible=a.min_visible,
                        occlusion_stride=a.occlusion_stride, occlusion_keep_farthest=a.occlusion_keep_farthest,
                        tower_bias=a.tower_bias)
    return BEVDetector(image_encoder=encoder, image_neck=neck, depth_net=depth_net, view_transformer=vt,
                       sae=sae, sae_position=cfg.sae.position, bev_encoder=bev_encoder, bev_preprocess=pre,
                       temporal=temporal, stereo=stereo,
                       head=head, aux_head=aux, depth_loss_weight=cfg.depth.loss_weight,
                       depth_rounding=cfg.depth.target_rounding, head_weight=cfg.head.weight,
                       aux_weight=cfg.aux2d.weight if cfg.aux2d.enabled else 0.0,
                       inputs=ModelInputs(channel_order=cfg.image_encoder.channel_order,
                                          image_aug_matrix=cfg.data.image_aug_matrix, mean=tuple(cfg.data.mean),
                                          std=tuple(cfg.data.std)))

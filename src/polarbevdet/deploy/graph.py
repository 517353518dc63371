"""`ExportGraph`: a `BEVDetector` as a function of explicit tensors, the form `torch.onnx.export` traces.

    images (B, N, 3, H, W) float32, pix_T_cam / post_T_img (B, N, 3, 3) and bev_T_cam (B, N, 4, 4) float64
    [temporal: global_T_bev (B, 4, 4) float64, timestamp (B,) int64 µs, sequence_start (B,) bool,
     memory_maps (B, T, C, rows, cols) float32, memory_global_T_bev (B, T, 4, 4) float64,
     memory_timestamps (B, T) int64, memory_valid (B, T) bool
     [stereo: stereo_features (B, N, C_s, H/4, W/4) float32, stereo_pix_T_cam, stereo_post_T_img (B, N, 3, 3),
      stereo_bev_T_cam (B, N, 4, 4), stereo_global_T_bev (B, 4, 4) float64]]
 -> heatmap (B, K, rows, cols) logits, reg (B, 2, ·), height (B, 1, ·), dim (B, 3, ·), rot (B, 2, ·), vel (B, 2, ·)
    [depth (B, N, D, Hf, Wf): the depth distribution, with `with_depth`]
    [temporal: next_memory_* / next_stereo_*: the same memory tensors for the next frame]

It runs the model's own submodules (image encoder + neck, depth net, stereo neck and similarity net, BEV
pre-processing, SAE, temporal 1x1 convs, BEV encoder, head) and replaces only what a trace cannot carry: the
view transformer's cached sparse plan (`deploy.pooling`: cells from the geometry in the graph, or baked with
fixed geometry) and the memory objects (`deploy.graph_temporal`). The depth distribution and its pooling are
float32, the geometry float64, as in the model (`model.precision.POLICY`).

`graph_inputs` / `graph_outputs` list the names, shapes and dtypes in the graph's order (export.json records
them).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.deploy import graph_ops
from polarbevdet.deploy.graph_temporal import MEMORY_KEYS, STEREO_KEYS, stereo_term, temporal_fuse
from polarbevdet.deploy.pooling import scatter_index, splat
from polarbevdet.model.heads.center_head import REG_GROUPS
from polarbevdet.model.stereo import suppression_table

HEAD_OUTPUTS: tuple[str, ...] = ("heatmap",) + tuple(name for name, _ in REG_GROUPS)


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output: its name, static shape, numpy dtype name and what it holds."""

    name: str
    shape: tuple[int, ...]
    dtype: str  # float32 | float64 | int64 | bool
    doc: str

    def as_dict(self) -> dict:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype, "doc": self.doc}


def graph_inputs(model, cfg, batch: int = 1, cameras: int = 6) -> list[TensorSpec]:
    """The inputs of the exported graph, in order."""
    b, n = int(batch), int(cameras)
    h, w = (int(s) for s in cfg.data.image_size)
    specs = [
        TensorSpec("images", (b, n, 3, h, w), "float32", "normalised RGB of the test-time resized and cropped images: "
                   "(pixel - data.mean) / data.std, camera order of the training data"),
        TensorSpec("pix_T_cam", (b, n, 3, 3), "float64", "intrinsics of the original images"),
        TensorSpec("post_T_img", (b, n, 3, 3), "float64", "image augmentation (resize, crop) as a pixel affine"),
        TensorSpec("bev_T_cam", (b, n, 4, 4), "float64", "camera -> BEV frame (key ego, origin shift, BDA)"),
    ]
    if model.is_temporal:
        t = model.history_frames
        rows, cols = cfg.grid.build().shape
        c = model.temporal.in_channels
        specs += [
            TensorSpec("global_T_bev", (b, 4, 4), "float64", "BEV frame -> global (the ego pose, BDA included)"),
            TensorSpec("timestamp", (b,), "int64", "key-frame timestamp, microseconds"),
            TensorSpec("sequence_start", (b,), "bool", "first frame of a sequence: the memory inputs are ignored"),
            TensorSpec("memory_maps", (b, t, c, rows, cols), "float32", "history BEV maps, newest first"),
            TensorSpec("memory_global_T_bev", (b, t, 4, 4), "float64", "BEV frame -> global of each history map"),
            TensorSpec("memory_timestamps", (b, t), "int64", "timestamp of each history map, microseconds"),
            TensorSpec("memory_valid", (b, t), "bool", "a genuine past frame (False: a warm-up copy)"),
        ]
        if model.stereo is not None:
            s = model.stereo
            hs, ws = h // s.neck.stride, w // s.neck.stride
            specs += [
                TensorSpec("stereo_features", (b, n, s.neck.out_channels, hs, ws), "float32",
                           "previous frame's L2-normalised stereo features"),
                TensorSpec("stereo_pix_T_cam", (b, n, 3, 3), "float64", "previous frame's intrinsics"),
                TensorSpec("stereo_post_T_img", (b, n, 3, 3), "float64", "previous frame's image augmentation"),
                TensorSpec("stereo_bev_T_cam", (b, n, 4, 4), "float64", "previous frame's camera -> its BEV frame"),
                TensorSpec("stereo_global_T_bev", (b, 4, 4), "float64", "previous frame's BEV frame -> global"),
            ]
    return specs


def graph_outputs(model, cfg, batch: int = 1, cameras: int = 6, with_depth: bool = False) -> list[TensorSpec]:
    """The outputs of the exported graph, in order (head maps, [depth], [next memory])."""
    b, n = int(batch), int(cameras)
    rows, cols = cfg.grid.build().shape
    channels = {"heatmap": model.head.num_classes, **dict(REG_GROUPS)}
    docs = {"heatmap": "class heatmap logits (before the sigmoid)", "reg": "centre offset in cells (column, row)",
            "height": "box centre z", "dim": "log of l, w, h", "rot": "sin, cos of the parameterised heading",
            "vel": "parameterised velocity"}
    specs = [TensorSpec(name, (b, channels[name], rows, cols), "float32", docs[name]) for name in HEAD_OUTPUTS]
    if with_depth:
        hf, wf = cfg.feature_size
        specs.append(TensorSpec("depth", (b, n, cfg.depth.num_bins, hf, wf), "float32",
                                "depth distribution (softmax over the bins, the mono + stereo logits)"))
    if model.is_temporal:
        specs += [TensorSpec("next_" + s.name, s.shape, s.dtype, "for the next frame's " + s.name)
                  for s in graph_inputs(model, cfg, batch, cameras) if s.name.startswith(("memory_", "stereo_"))]
    return specs


class ExportGraph(nn.Module):
    """forward(*inputs in `graph_inputs` order) -> outputs in `graph_outputs` order (module docstring).

    `fixed_cells` (B, N, D, Hf, Wf) int64: the view transformer's cells of one calibration, baked into the graph
    (`--fixed-geometry`); None: computed from the geometry inputs in the graph.
    """

    def __init__(self, model: nn.Module, *, with_depth: bool = False, fixed_cells: torch.Tensor | None = None) -> None:
        super().__init__()
        if model.head is None:
            raise ValueError("the detector has no detection head: nothing to export")
        self.model = model.eval()
        self.with_depth = bool(with_depth)
        vt = model.view_transformer
        self.grid = vt.grid
        self.frustum = vt.frustum  # D, Hf, Wf, 3 float64 (a constant of the graph)
        self.stereo_table = (None if model.stereo is None else
                             suppression_table(vt.depth_bins.num_bins, model.stereo.sigma))  # D, D (a constant)
        self.fixed_index = None if fixed_cells is None else scatter_index(fixed_cells, self.grid.shape)
        self.view_transform = _Scope(self._view_transform)
        self.stereo_term = _Scope(self._stereo_term)
        self.temporal_fusion = _Scope(self._temporal_fusion)
        self.eval()

    def train(self, mode: bool = True) -> "ExportGraph":
        """Always in eval mode (BatchNorm statistics, no dropout): torch.onnx.export restores the mode it found."""
        return super().train(False)

    def forward(self, images: torch.Tensor, pix_T_cam: torch.Tensor, post_T_img: torch.Tensor,
                bev_T_cam: torch.Tensor, *temporal_inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        m = self.model
        geometry = m.inputs.geometry(CameraGeometry(pix_T_cam=pix_T_cam, post_T_img=post_T_img, bev_T_cam=bev_T_cam))
        pix_T_cam, post_T_img, bev_T_cam = geometry.pix_T_cam, geometry.post_T_img, geometry.bev_T_cam
        levels, image_features = m.encode_images(images)  # 4 x (B·N, ...), B, N, C_img, Hf, Wf (channel order in)
        depth_logits, context = m.depth_net(image_features, geometry)  # B, N, D, Hf, Wf / B, N, C, Hf, Wf
        next_memory: tuple[torch.Tensor, ...] = ()
        if m.is_temporal:
            global_T_bev, timestamp, start = temporal_inputs[:3]
            memory = temporal_inputs[3:3 + len(MEMORY_KEYS)]
            if m.stereo is not None:
                depth_logits, stereo_next = self.stereo_term(levels, depth_logits, geometry, global_T_bev, start,
                                                             temporal_inputs[3 + len(MEMORY_KEYS):])
        depth_probs, bev = self.view_transform(depth_logits, context, pix_T_cam, post_T_img, bev_T_cam)
        bev = m.bev_before_temporal(bev)  # B, C, rows, cols
        if m.is_temporal:
            bev, next_memory = self.temporal_fusion(bev.float(), global_T_bev, timestamp, start, *memory)
            if m.stereo is not None:
                next_memory = next_memory + stereo_next
        bev = m.bev_after_temporal(bev)  # B, C_bev, rows, cols
        head = m.head(bev)
        outputs = tuple(head[name] for name in HEAD_OUTPUTS)
        if self.with_depth:
            outputs = outputs + (depth_probs,)
        return outputs + tuple(next_memory)

    # the graph's own stages, each run through a `_Scope` so that its nodes are named /view_transform/..., etc.
    def _view_transform(self, depth_logits, context, pix_T_cam, post_T_img, bev_T_cam):
        depth_probs = depth_logits.float().softmax(dim=2)  # B, N, D, Hf, Wf  float32 (model.precision.POLICY)
        index = self.fixed_index
        if index is None:
            points = graph_ops.frustum_points(self.frustum, pix_T_cam, post_T_img, bev_T_cam)  # B, N, D, Hf, Wf, 3
            cells = graph_ops.flat_cell_index(self.grid, points, self.model.view_transformer.binning)
            index = scatter_index(cells, self.grid.shape)
        return depth_probs, splat(depth_probs, context.float(), index, self.grid.shape)  # ..., B, C, rows, cols

    def _stereo_term(self, levels, depth_logits, geometry, global_T_bev, start, previous):
        stereo = self.model.stereo
        features = stereo.features(levels, depth_logits.shape[0])  # B, N, C_s, H/4, W/4
        term, state = stereo_term(stereo, self.stereo_table, depth_logits, features, geometry, global_T_bev, start,
                                  previous)  # B, N, D, Hf, Wf
        return depth_logits + term, state

    def _temporal_fusion(self, bev, global_T_bev, timestamp, start, *memory):
        return temporal_fuse(self.model.temporal, bev, global_T_bev, timestamp, start, *memory)


class _Scope(nn.Module):
    """Calls `fn` as a module, so that the traced nodes carry the attribute's name as their scope (ONNX Runtime's
    profile is attributed to the stages by it: scripts/bench_inference.py)."""

    def __init__(self, fn) -> None:
        super().__init__()
        self.fn = fn

    def forward(self, *args):
        return self.fn(*args)


__all__ = ["ExportGraph", "HEAD_OUTPUTS", "MEMORY_KEYS", "STEREO_KEYS", "TensorSpec", "graph_inputs",
           "graph_outputs"]

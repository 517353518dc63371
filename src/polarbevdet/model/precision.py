"""The mixed-precision policy: which operations run in float32 (or float64) whatever autocast says.

Under `torch.autocast` (bf16 / fp16 training, `train.amp`) convolutions and matrix products run in half
precision. Geometry must not: a sampling position rounded to bf16 (8 bits of mantissa) is off by up to a
quarter of a column on a 256-column polar grid, so every history frame would be misaligned in training and
aligned in (float32) evaluation. Every operation of `POLICY` therefore runs inside `float32_region(...)`: autocast
off on the tensors' device and half-precision inputs promoted to float32; its outputs are float32 (the next
convolution under autocast casts them down again). The authors reach the same with mmcv's `@force_fp32` and
explicit `.float()` casts (the column "authors" of `POLICY`; docs/training.md "Precision policy").

`POLICY` is the single list: docs/training.md renders it, `polarbev train --dry-run` prints it, and
tests/model/test_precision_policy.py runs each entry under CPU autocast (bf16) against float32.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Iterator

import torch

HALF = (torch.float16, torch.bfloat16)


@dataclass(frozen=True)
class PolicyEntry:
    op: str  # what runs in full precision
    where: str  # our code
    ours: str  # its precision under autocast
    authors: str  # the authors' precision (their public code)
    why: str


# The authors' column: Yzichen/PolarBEVDet at a8ad934 (mmcv 1.6: `Base3DDetector.forward` is `auto_fp16`, so the
# whole training forward runs under autocast and only `@force_fp32` code, which turns autocast off, is fp32;
# testing runs entirely in fp32). Where they give no guard, the op runs under autocast (read from mmcv's
# decorators and PyTorch's autocast op lists, not stated by them).
POLICY: tuple[PolicyEntry, ...] = (
    PolicyEntry("frustum and camera geometry, BEV cell indices", "model.frustum, model.view_transformer.cells",
                "float64", "no guard: `get_ego_coor`'s matmuls run under autocast (fp16); poses composed in "
                "float64 then cast to fp32", "deliberate difference: a rounded point moves across a polar cell "
                "edge at 50 m; float64 keeps the binning exact and costs nothing (computed once per geometry)"),
    PolicyEntry("depth distribution (softmax) and its BEV pooling", "model.detector (softmax), model.bev_pool",
                "float32", "float32: softmax is fp32 under autocast, `bev_pool_v2` casts depth and features "
                "`.float()`", "the splat sums hundreds of frustum points per cell; half sums lose the small ones"),
    PolicyEntry("temporal alignment: sampling positions", "model.temporal.align.sample_coords", "float64",
                "fp32 (`@force_fp32` `fuse_history` / `shift_feature`, `gen_grid` inside it; the ego-pose chain in "
                "float64)", "bf16 positions are off by up to 0.25 column (0.3 m at 50 m) after a 3 m / 10° motion"),
    PolicyEntry("temporal alignment: sampled values (grid_sample of the history)", "model.temporal.align.align_bev",
                "float32", "fp32 (`@force_fp32` `shift_feature`)",
                "the history is interpolated, not convolved: keep its values"),
    PolicyEntry("temporal fusion: time channel and the per-frame / fusing 1x1 convs",
                "model.temporal.fusion.TemporalFusion", "float32", "fp32 (inside `@force_fp32` `fuse_history`)",
                "as the authors; 1x1 convs over 17 frames are cheap, and Δt in bf16 loses the 10 ms jitter"),
    PolicyEntry("temporal memory (history maps between steps)", "model.temporal.memory.TemporalMemory", "float32",
                "fp32 (`history_bev` stored from the fp32 `fuse_history`; poses fp32 via float64)",
                "a bf16 memory would round every stored frame again at every step (16 frames)"),
    PolicyEntry("stereo projection: poses, hypotheses, epipolar positions, validity", "model.stereo_cost",
                "float64", "fp32 (`@force_fp32` `DepthNetSOLOFusion.gen_grid`, metas via float64)",
                "the positions are pixels of a 704-px image: bf16 rounds them by ~1 px"),
    PolicyEntry("stereo sampling (grid_sample of the previous features) and group correlation",
                "model.stereo_cost.cost_volume", "float32",
                "fp16 (`@auto_fp16` `calculate_cost_volumn`: the grid is cast to the fp16 features)",
                "deliberate difference: a sub-pixel position rounded to fp16 moves the match; the sampling is a "
                "small part of the step"),
    PolicyEntry("image encoder, neck, depth net, stereo 3D convs, BEV encoder, heads", "(autocast)", "bf16 / fp16",
                "fp16 (`@auto_fp16`; PolarBEVDet's BEV encoder too, where BEVDet dev2.x forces fp32)",
                "the compute: what mixed precision is for"),
    PolicyEntry("heatmap and regression targets", "model.heads.center_head.build_targets, heads.heatmap",
                "float32 (float64 radii)", "fp32 (`get_targets_single` inside the `@force_fp32` `loss`)",
                "targets are data, not activations"),
    PolicyEntry("losses (focal, L1, BCE depth, 2D auxiliary)", "model.detector.loss and the heads' loss",
                "float32", "fp32 (`@force_fp32` on `Polar_CenterHead.loss`, `AuxHead.loss`, `get_depth_loss` + "
                "`autocast(enabled=False)`)", "sums over many cells and log/exp of probabilities need the range"),
    PolicyEntry("box decoding and NMS", "model.heads.decode, model.heads.nms", "float32",
                "fp32 (`@force_fp32` `get_bboxes`; testing runs in fp32 anyway)",
                "box centres at 50 m in bf16 are off by 0.25 m; IoUs of near-duplicate boxes decide NMS"),
)


@contextlib.contextmanager
def float32_region(device: torch.device | str) -> Iterator[None]:
    """Autocast off on `device` inside the block (what mmcv's `@force_fp32` does); promote inputs with `to_float32`."""
    kind = torch.device(device).type
    if kind not in ("cpu", "cuda"):
        yield
        return
    with torch.autocast(device_type=kind, enabled=False):
        yield


def to_float32(x: torch.Tensor) -> torch.Tensor:
    """A half-precision tensor promoted to float32 (float32 and float64 are kept)."""
    return x.float() if x.dtype in HALF else x


def autocast_active(device: torch.device | str) -> bool:
    """Whether autocast is on for `device` (tests and the dry run)."""
    kind = torch.device(device).type
    if kind not in ("cpu", "cuda"):
        return False
    try:
        return bool(torch.is_autocast_enabled(kind))
    except TypeError:  # torch < 2.4: one query per device type
        return bool(torch.is_autocast_cpu_enabled() if kind == "cpu" else torch.is_autocast_enabled())


def policy_rows() -> list[dict[str, str]]:
    """`POLICY` as table rows (docs, the dry run)."""
    return [{"op": p.op, "ours": p.ours, "authors": p.authors, "where": p.where, "why": p.why} for p in POLICY]

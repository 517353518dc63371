"""The temporal fusion and the temporal stereo of a detector as functions of explicit memory tensors (export).

The model keeps its memory in `TemporalMemory` / `StereoMemory` objects and decides per batch which slots restart
(`bool(where.any())`, `nonzero`); a traced graph must compute every slot and choose with `Where`. The functions
here run the model's own modules and pure functions (`TemporalFusion.fuse_frames`, `align.align_bev` with the
fusion's sample positions, padding and time channel, the stereo neck, `select_hypotheses`, `cost_volume_reference`, the similarity net,
`interpolate_hypotheses`) on that formulation:

- a slot whose `sequence_start` is true fuses T copies of its current frame (identity motion, Δt = 0) and matches
  its stereo features against themselves, exactly as the model's `TemporalMemory.reset` / `StereoMemory.where`;
  the memory tensors given for it are ignored (zeros are fine);
- the history is aligned with `prev_T_cur = inverse_affine(global_T_bev_prev) @ global_T_bev_cur` (the model
  solves the same system with `torch.linalg.solve`);
- the stereo cost volume is the dense reference (every previous × current camera pair, `F.grid_sample` masked by
  validity), which the model's fast sparse version equals to float rounding; every slot runs it and the term is
  multiplied by the slot's `keep` (start_mode "skip": not a sequence start; "self": always), as the model does.

The next memory is returned as tensors in the order of `MEMORY_KEYS` / `STEREO_KEYS`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from polarbevdet.deploy import graph_ops
from polarbevdet.model.stereo import interpolate_hypotheses, select_hypotheses
from polarbevdet.model.stereo_cost import augmented_intrinsics, cost_volume_reference
from polarbevdet.model.temporal.align import align_bev
from polarbevdet.data.loading.batch import CameraGeometry

MEMORY_KEYS = ("maps", "global_T_bev", "timestamps", "valid")  # TemporalMemory's tensors, in this order
STEREO_KEYS = ("features", "pix_T_cam", "post_T_img", "bev_T_cam", "global_T_bev")  # StereoMemory's


def _pick(start: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    """Slot-wise choice: `new` where start (B,) is true, else `old` (same shape, leading dim B)."""
    return torch.where(start.view(-1, *([1] * (old.dim() - 1))), new, old)


def temporal_fuse(temporal, bev: torch.Tensor, global_T_bev: torch.Tensor, timestamps: torch.Tensor,
                  sequence_start: torch.Tensor, maps: torch.Tensor, poses: torch.Tensor, stamps: torch.Tensor,
                  valid: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
    """`TemporalFusion.forward` on explicit tensors.

    bev (B, C, rows, cols) float32, global_T_bev (B, 4, 4) float64, timestamps (B,) int64 µs, sequence_start (B,)
    bool; the memory: maps (B, T, C, rows, cols) float32, poses (B, T, 4, 4) float64, stamps (B, T) int64,
    valid (B, T) bool -> (fused (B, C', rows, cols), the next memory (maps, poses, stamps, valid)).
    """
    b, c, rows, cols = bev.shape
    t = temporal.history_frames
    cur = global_T_bev.to(torch.float64)  # B, 4, 4
    maps = _pick(sequence_start, bev.unsqueeze(1).expand(b, t, c, rows, cols), maps)  # B, T, C, rows, cols
    poses = _pick(sequence_start, cur.unsqueeze(1).expand(b, t, 4, 4), poses)  # B, T, 4, 4
    stamps = _pick(sequence_start, timestamps.view(b, 1).expand(b, t), stamps)  # B, T
    valid = valid & ~sequence_start.view(b, 1)  # B, T  warm-up copies are not genuine past frames
    prev_T_cur = graph_ops.inverse_affine(poses) @ cur.unsqueeze(1)  # B, T, 4, 4
    aligned = align_bev(maps.reshape(b * t, c, rows, cols), prev_T_cur.reshape(b * t, 4, 4), temporal.grid,
                        circular_azimuth=temporal.circular_azimuth, positions=temporal.sample_positions,
                        padding=temporal.outer_padding, to_polar=graph_ops.to_polar)  # B·T, C, rows, cols
    aligned = aligned.reshape(b, t, c, rows, cols)
    fused = temporal.fuse_frames(bev, aligned, timestamps, stamps, valid)  # B, C', rows, cols
    if temporal.align_mode == "recursive":  # the authors': keep the history already aligned, at the current pose
        maps, poses = aligned, cur.unsqueeze(1).expand(b, t, 4, 4)
    next_maps = torch.cat([bev.unsqueeze(1), maps[:, :t - 1]], dim=1)  # B, T, C, rows, cols
    next_poses = torch.cat([cur.unsqueeze(1), poses[:, :t - 1]], dim=1)  # B, T, 4, 4
    next_stamps = torch.cat([timestamps.view(b, 1), stamps[:, :t - 1]], dim=1)  # B, T
    next_valid = torch.cat([torch.ones(b, 1, dtype=torch.bool), valid[:, :t - 1]], dim=1)  # B, T
    return fused, (next_maps, next_poses, next_stamps, next_valid)


def stereo_projection(cur: CameraGeometry, cur_global_T_bev: torch.Tensor, prev: CameraGeometry,
                      prev_global_T_bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """`stereo_cost.stereo_projection` with explicit inverses: (L (B, M, N, 3, 3), τ (B, M, N, 3)) float64."""
    a_cur = augmented_intrinsics(cur)  # B, N, 3, 3
    a_prev = augmented_intrinsics(prev)  # B, M, 3, 3
    g_cur = cur_global_T_bev.to(torch.float64).unsqueeze(1) @ cur.bev_T_cam.to(torch.float64)  # B, N, 4, 4
    g_prev = prev_global_T_bev.to(torch.float64).unsqueeze(1) @ prev.bev_T_cam.to(torch.float64)  # B, M, 4, 4
    rel = graph_ops.inverse_affine(g_prev).unsqueeze(2) @ g_cur.unsqueeze(1)  # B, M, N, 4, 4  prevcam_T_curcam
    lin = a_prev.unsqueeze(2) @ rel[..., :3, :3] @ graph_ops.inverse3(a_cur).unsqueeze(1)  # B, M, N, 3, 3
    tau = (a_prev.unsqueeze(2) @ rel[..., :3, 3:]).squeeze(-1)  # B, M, N, 3
    return lin, tau


def stereo_term(stereo, table: torch.Tensor, mono_logits: torch.Tensor, features: torch.Tensor,
                geometry: CameraGeometry, global_T_bev: torch.Tensor, sequence_start: torch.Tensor,
                previous: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
    """`TemporalStereo.forward` on explicit tensors.

    `table`: `stereo.suppression_table(D, stereo.sigma)`, made outside the trace (a constant of the graph);
    mono_logits (B, N, D, Hf, Wf), features (B, N, C, Hs, Ws) of this frame, its geometry (float64) and
    global_T_bev (B, 4, 4); previous = the stereo memory tensors (`STEREO_KEYS` order) -> (stereo logits
    (B, N, D, Hf, Wf), this frame's stereo memory tensors).
    """
    b, n, d, hf, wf = mono_logits.shape
    f64 = lambda x: x.to(torch.float64)  # noqa: E731
    current = (features, f64(geometry.pix_T_cam), f64(geometry.post_T_img), f64(geometry.bev_T_cam),
               f64(global_T_bev))
    prev = tuple(_pick(sequence_start, cur, old.to(cur.dtype)) for cur, old in zip(current, previous))
    keep = torch.ones_like(sequence_start) if stereo.start_mode == "self" else ~sequence_start  # B
    bins = select_hypotheses(mono_logits, stereo.hypotheses, table)  # B, N, K, Hf, Wf
    centres = torch.tensor(stereo.bin_centres, dtype=torch.float64)  # D
    k, p = bins.shape[2], stereo.pool
    depth = centres[bins].reshape(b, n, k, hf, 1, wf, 1).expand(b, n, k, hf, p, wf, p)
    depth = depth.reshape(b, n, k, hf * p, wf * p)  # B, N, K, Hs, Ws  (each cell's hypothesis on its p x p pixels)
    lin, tau = stereo_projection(CameraGeometry(*current[1:4]), current[4], CameraGeometry(*prev[1:4]), prev[4])
    volume = cost_volume_reference(features, prev[0], lin, tau, depth, groups=stereo.groups,
                                   image_size=stereo.image_size, pixel_offset=stereo.pixel_offset)  # B, N, G, K, Hs, Ws
    g, hs, ws = volume.shape[2], volume.shape[4], volume.shape[5]
    score = stereo.similarity_net(volume.reshape(b * n, g, k, hs, ws)).reshape(b * n, k, hs, ws)  # B·N, K, Hs, Ws
    score = F.avg_pool2d(score, p).reshape(b, n, k, hf, wf)  # B, N, K, Hf, Wf
    term = interpolate_hypotheses(bins, score, d)  # B, N, D, Hf, Wf
    return term * keep.to(term.dtype).view(b, 1, 1, 1, 1), current

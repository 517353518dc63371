"""A model `Batch` as the named numpy inputs of an exported graph, and padding to the graph's fixed batch.

    images (B, N, 3, H, W) float32, pix_T_cam / post_T_img (B, N, 3, 3), bev_T_cam (B, N, 4, 4) float64,
    [temporal] global_T_bev (B, 4, 4) float64, timestamp (B,) int64 µs, sequence_start (B,) bool

The graph's batch is fixed when it is exported; a shorter batch (the last one of a split, or the last scenes of a
temporal evaluation) is padded by repeating its last sample, whose outputs are then dropped (`pad_frame`). A
temporal batch only ever shrinks from its end (slot b stays slot b, `data.sequence_sampler`), so the memory needs no
selection: the padded slots' memory is never read again.
"""

from __future__ import annotations

import numpy as np

FRAME_INPUTS = ("images", "pix_T_cam", "post_T_img", "bev_T_cam")
TEMPORAL_INPUTS = ("global_T_bev", "timestamp", "sequence_start")


def batch_to_frame(batch, *, temporal: bool) -> dict[str, np.ndarray]:
    """`data.batch.Batch` -> the graph's frame inputs (memory excluded) as contiguous numpy arrays."""
    g = batch.geometry
    f64 = lambda t: np.ascontiguousarray(t.detach().cpu().numpy().astype(np.float64))  # noqa: E731
    frame = {"images": np.ascontiguousarray(batch.images.detach().cpu().numpy().astype(np.float32)),
             "pix_T_cam": f64(g.pix_T_cam), "post_T_img": f64(g.post_T_img), "bev_T_cam": f64(g.bev_T_cam)}
    if temporal:
        frame["global_T_bev"] = f64(batch.global_T_bev)
        frame["timestamp"] = batch.timestamps.detach().cpu().numpy().astype(np.int64)
        frame["sequence_start"] = batch.sequence_start.detach().cpu().numpy().astype(bool)
    return frame


def pad_frame(frame: dict[str, np.ndarray], batch: int) -> tuple[dict[str, np.ndarray], int]:
    """(the frame padded to `batch` samples by repeating its last one, the number of real samples)."""
    n = int(next(iter(frame.values())).shape[0])
    if n > batch:
        raise ValueError(f"{n} samples for a graph of batch {batch}")
    if n == batch:
        return frame, n
    pick = np.concatenate([np.arange(n), np.full(batch - n, n - 1)])
    return {k: np.ascontiguousarray(v[pick]) for k, v in frame.items()}, n


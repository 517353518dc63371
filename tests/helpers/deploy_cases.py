"""Shared pieces of the deployment tests: exports made once per process, data_samples frames, the comparison of
two detection lists, and streaming a sequence through PyTorch and ONNX Runtime side by side."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

_EXPORTS: dict[tuple, Path] = {}


def export_once(checkpoint: Path, work: Path, **options) -> Path:
    """`deploy.export.export_checkpoint(checkpoint, **options)` into a folder of `work`, made once per process;
    returns the folder (model.onnx + export.json)."""
    from polarbevdet.deploy.export import export_checkpoint

    key = (str(checkpoint), str(work), tuple(sorted((k, str(v)) for k, v in options.items())))
    if key in _EXPORTS and (_EXPORTS[key] / "model.onnx").is_file():
        return _EXPORTS[key]
    out = Path(work) / f"export-{len(_EXPORTS)}"
    out.mkdir(parents=True)
    threads = torch.get_num_threads()
    try:
        export_checkpoint(checkpoint=checkpoint, out_dir=out, **options)
    finally:
        torch.set_num_threads(threads)
    _EXPORTS[key] = out
    return out


def scene_frames(cfg, infos_file: Path, dataroot: Path, count: int, *, scene: int = 0) -> list:
    """The first `count` key frames (test-time batches of one) of the `scene`-th scene of an info file, in time
    order, the first one starting the sequence."""
    from polarbevdet.data.loading.dataset import DetectionDataset, SampleKey, collate
    from polarbevdet.data.infofiles.infos import load_infos

    records = load_infos(infos_file)
    scenes = sorted({r.scene_token for r in records})
    chain = sorted((r for r in records if r.scene_token == scenes[scene]), key=lambda r: r.timestamp)[:count]
    assert len(chain) == count, f"scene {scene} has {len(chain)} frames, {count} wanted"
    dataset = DetectionDataset(chain, dataroot=dataroot, cfg=cfg, train=False, with_depth=False)
    return [collate([dataset[SampleKey(index=i, epoch=0, sequence_start=i == 0)]]) for i in range(count)]


def stream(model, detector, frames: list) -> list[tuple]:
    """Each frame through the model (its memory object carried) and the ONNX graph (its memory through the graph's
    outputs): [(model output, ONNX maps, ONNX memory after the frame), ...]."""
    from polarbevdet.deploy.frames import batch_to_frame

    out, memory_t, memory_o = [], None, None
    for batch in frames:
        with torch.no_grad():
            ref = model(batch, memory=memory_t) if model.is_temporal else model(batch)
        memory_t = ref.memory
        maps, memory_o = detector.run(batch_to_frame(batch, temporal=model.is_temporal), memory_o)
        out.append((ref, maps, memory_o))
    return out


def max_head_diff(ref, maps: dict) -> dict[str, float]:
    return {k: float(np.abs(maps[k] - v.float().numpy()).max()) for k, v in ref.head_out.items()}


def assert_same_detections(a, b, *, score_tol: float = 1e-5, box_tol: float = 1e-3, tie: float = 1e-6) -> int:
    """Two detection lists (boxes (K, 9), scores, labels; torch or numpy) hold the same boxes: the same count, the
    same scores (sorted, within `score_tol`) and labels, and every box of `a` has a box of `b` of its label and score
    within the tolerances. A box without such a partner is accepted only if `b` has a box of the same label whose
    score is within `tie` of it (equal scores whose order, and so which of two near-duplicates NMS keeps, float
    rounding decides); returns the number of those."""
    def arrays(d):
        f = lambda t: t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)  # noqa: E731
        return f(d.boxes).astype(np.float64), f(d.scores).astype(np.float64), f(d.labels).astype(np.int64)

    (ba, sa, la), (bb, sb, lb) = arrays(a), arrays(b)
    assert len(sa) == len(sb), f"{len(sa)} boxes vs {len(sb)}"
    assert np.allclose(np.sort(sa), np.sort(sb), atol=score_tol, rtol=0), float(np.abs(np.sort(sa) - np.sort(sb)).max())
    assert sorted(la.tolist()) == sorted(lb.tolist())
    used = np.zeros(len(sb), dtype=bool)
    swaps = 0
    for i in range(len(sa)):
        cand = np.nonzero((lb == la[i]) & (np.abs(sb - sa[i]) <= score_tol) & ~used)[0]
        close = [j for j in cand if _box_close(ba[i], bb[j], box_tol)]
        if close:
            used[close[0]] = True
            continue
        tied = np.nonzero((lb == la[i]) & (np.abs(sb - sa[i]) <= tie))[0]
        assert tied.size, f"box {i} (label {la[i]}, score {sa[i]:.6f}, {ba[i][:3]}) has no counterpart"
        swaps += 1
    return swaps


def _box_close(x: np.ndarray, y: np.ndarray, tol: float) -> bool:
    if not np.allclose(x[:6], y[:6], atol=tol, rtol=0):
        return False
    dyaw = (x[6] - y[6] + np.pi) % (2 * np.pi) - np.pi
    vel_ok = np.allclose(x[7:], y[7:], atol=tol, rtol=0, equal_nan=True)
    return abs(dyaw) <= tol and vel_ok

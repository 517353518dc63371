"""Benchmark temporal fusion: the tiny temporal preset against its single-frame baseline, and the alignment kernel.

1. Model step (forward + loss + backward, train mode) on one `data_samples/` batch: `tiny-temporal-polar`
   (2 history frames, memory carried from a previous step) against the baseline `tiny-polar`, presets alternated
   in every repeat so that load from other processes hits both alike; median of the repeats.
2. Alignment of N_t history maps at the paper's size (80 channels, 256 x 64 polar / 128 x 128 Cartesian grid):
   the grid_sample path against the gather reference (forward only: the history is detached in the model).

The last line is `temporal_step_vs_single_frame=X.XX`. Usage:
    python scripts/bench_temporal.py [--batch 2] [--repeats 5] [--threads 1] [--frames 16] [--device cpu]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from polarbevdet.data.loading.dataset import DetectionDataset, SampleKey, collate
from polarbevdet.data.nuscenes.dataroot import default_dataroot, detect_version
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.data.loading.sequence_sampler import find_sequences
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.model.presets import get_preset
from polarbevdet.model.detector import build_model
from polarbevdet.model.temporal.align import align_bev, relative_motion


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def model_steps(batch_size: int, repeats: int, device: torch.device) -> dict[str, float]:
    root = default_dataroot()
    samples = load_samples(root, detect_version(root))
    firsts = [seq for seq in find_sequences(samples) if len(seq) >= 2][:batch_size]
    if len(firsts) < batch_size:
        raise SystemExit(f"data_samples has only {len(firsts)} sequences; use --batch {len(firsts)} or less")
    out: dict[str, list[float]] = {"tiny-polar": [], "tiny-temporal-polar": []}
    setups = {}
    for name in out:
        cfg = get_preset(name)
        torch.manual_seed(0)
        model = build_model(cfg).to(device).train()
        ds = DetectionDataset(samples, dataroot=root, cfg=cfg, train=True, seed=0)
        first = collate([ds[SampleKey(int(s[0]), 0, True)] for s in firsts]).to(device)
        second = collate([ds[SampleKey(int(s[1]), 0, False)] for s in firsts]).to(device)
        memory = model(first).memory if model.is_temporal else None
        setups[name] = (model, second, memory)
    for _ in range(repeats + 1):  # the first round is a warm-up
        for name, (model, batch, memory) in setups.items():
            _sync(device)
            t0 = time.perf_counter()
            res = model(batch, memory=memory) if model.is_temporal else model(batch)
            sum(model.loss(batch, res).values()).backward()
            model.zero_grad(set_to_none=True)
            _sync(device)
            out[name].append(time.perf_counter() - t0)
    return {k: statistics.median(v[1:]) for k, v in out.items()}


def alignment(frames: int, repeats: int, device: torch.device) -> list[tuple[str, float, float]]:
    rows = []
    gen = torch.Generator().manual_seed(0)
    for grid in (PolarGrid(), CartesianGrid()):
        maps = torch.randn(frames, 80, *grid.shape, generator=gen).to(device)
        prev = torch.eye(4, dtype=torch.float64).repeat(frames, 1, 1)
        prev[:, 0, 3] = -torch.arange(frames, dtype=torch.float64) * 4.0  # the ego drove 4 m per frame
        m = relative_motion(prev, torch.eye(4, dtype=torch.float64).expand(frames, 4, 4)).to(device)
        times = {}
        for ref in (False, True):
            t = []
            for _ in range(repeats + 1):
                _sync(device)
                t0 = time.perf_counter()
                with torch.no_grad():
                    align_bev(maps, m, grid, circular_azimuth=True, reference=ref)
                _sync(device)
                t.append(time.perf_counter() - t0)
            times[ref] = statistics.median(t[1:])
        rows.append((f"{grid.kind} {grid.shape[0]}x{grid.shape[1]}", times[False], times[True]))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    steps = model_steps(args.batch, args.repeats, device)
    print(f"model step (forward + loss + backward), batch {args.batch}, {args.threads} thread(s), {device}:")
    for name, sec in steps.items():
        print(f"  {name:<22} {sec * 1000:8.1f} ms")
    rows = alignment(args.frames, args.repeats, device)
    print(f"alignment of {args.frames} history maps x 80 channels (forward):")
    print(f"  {'grid':<18} {'grid_sample':>12} {'reference':>12}")
    for name, fast, ref in rows:
        print(f"  {name:<18} {fast * 1000:9.1f} ms {ref * 1000:9.1f} ms")
    print(f"temporal_step_vs_single_frame={steps['tiny-temporal-polar'] / steps['tiny-polar']:.2f}")


if __name__ == "__main__":
    main()

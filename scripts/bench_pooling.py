"""Benchmark BEV pooling at the paper's size: ours (sparse product) vs the naive materialised index_add_ and
the Lift-Splat-Shoot cumsum trick.

Setting: 6 cameras of a real nuScenes rig (package resource, test-time augmentation 256 × 704), D = 102 depth
bins (1–52 m, step 0.5), 16 × 44 features, C = 80 channels, the 256 × 64 polar grid (0–51.2 m); batch 1 and 8.
Inputs are random (softmax depth, Gaussian context); every method gets the same frustum-point cells.

Timing: forward + backward (out.backward(G) with a fixed random G) of each method, methods interleaved in every
repeat so that load from other processes hits all of them alike; the median of the repeats is reported. The
structures that depend only on the geometry (our plan, the cumsum trick's sort order) are built once outside
the timed region — the cached case (fixed rig). A second table gives the uncached cost per step when the
geometry changes every step (training with augmentation): geometry + structure + forward + backward.

Peak memory: the extra memory a method needs for one forward + backward beyond its inputs.
- CPU: each (method, batch) runs in a fresh subprocess with glibc's mmap threshold fixed at 64 KiB
  (MALLOC_MMAP_THRESHOLD_), so every tensor buffer is mmap'ed and returned to the OS when freed and the resident
  set size follows the live tensors. After a warm-up iteration the process resets its RSS high-water mark
  (writing 5 to /proc/self/clear_refs), runs one forward + backward and reports VmHWM - VmRSS(before). This sees
  all torch allocations (tracemalloc does not). Without clear_refs it falls back to ru_maxrss without warm-up.
- CUDA: torch.cuda.max_memory_allocated() - memory_allocated() before, after reset_peak_memory_stats().

The last line is `speedup_vs_cumsum=X.XX speedup_vs_naive=X.XX peak_memory_vs_naive=Y.YY` (batch 1, forward +
backward, cached structures). Usage: python scripts/bench_pooling.py [--batch 1 8] [--repeats 7] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import time

import torch

from polarbevdet.geometry.grids import PolarGrid
from polarbevdet.geometry.grids_torch import flat_cell_index
from polarbevdet.model.bev_pool import bev_pool, bev_pool_cumsum, bev_pool_naive, cumsum_order, make_plan
from polarbevdet.model.frustum import DepthBins, frustum_to_bev, make_frustum, reference_rig_geometry

IMAGE, FEAT, CHANNELS = (256, 704), (16, 44), 80
METHODS = ("ours", "naive", "cumsum")
LABELS = {"ours": "ours (sparse CSR product)", "naive": "naive (materialise, index_add_)", "cumsum": "LSS cumsum trick"}


def setup(batch: int, device: torch.device, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    grid, bins = PolarGrid(), DepthBins()
    geom = reference_rig_geometry(batch, image_size=IMAGE).to(device)
    frustum = make_frustum(IMAGE, FEAT, bins)
    depth = torch.randn((batch, 6, bins.num_bins, *FEAT), generator=gen).softmax(dim=2).to(device)
    context = torch.randn((batch, 6, CHANNELS, *FEAT), generator=gen).to(device)
    grad = torch.randn((batch, CHANNELS, *grid.shape), generator=gen).to(device)
    return grid, geom, frustum, depth, context, grad


def structure(method: str, cells: torch.Tensor, grid: PolarGrid):
    if method == "ours":
        return make_plan(cells, grid.shape)
    if method == "cumsum":
        return cumsum_order(cells, grid.shape)
    return None  # the naive path uses the cells as they are


def run(method: str, depth, context, cells, grid, struct, grad) -> None:
    d = depth.detach().requires_grad_(True)
    c = context.detach().requires_grad_(True)
    if method == "ours":
        out = bev_pool(d, c, struct)
    elif method == "naive":
        out = bev_pool_naive(d, c, cells, grid.shape)
    else:
        out = bev_pool_cumsum(d, c, cells, grid.shape, order=struct)
    out.backward(grad)


def uncached_step(method: str, frustum, geom, depth, context, grid, grad) -> None:
    """One training step's pooling when the geometry changed: lift + bin, build the structure, fwd + bwd."""
    cells = flat_cell_index(grid, frustum_to_bev(frustum, geom))
    run(method, depth, context, cells, grid, structure(method, cells, grid), grad)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device) -> tuple[float, float]:
    """(wall seconds, process CPU seconds summed over threads) of fn()."""
    sync(device)
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    sync(device)
    return time.perf_counter() - t0, time.process_time() - c0


def time_methods(batch: int, device: torch.device, repeats: int) -> dict:
    grid, geom, frustum, depth, context, grad = setup(batch, device)
    cells = flat_cell_index(grid, frustum_to_bev(frustum, geom))
    structs = {m: structure(m, cells, grid) for m in METHODS}
    cached = {m: [] for m in METHODS}
    uncached = {m: [] for m in METHODS}
    build = {m: [] for m in METHODS}
    geometry = []
    for m in METHODS:  # warm-up
        run(m, depth, context, cells, grid, structs[m], grad)
    for _ in range(repeats):
        geometry.append(timed(lambda: flat_cell_index(grid, frustum_to_bev(frustum, geom)), device))
        for m in METHODS:
            cached[m].append(timed(lambda: run(m, depth, context, cells, grid, structs[m], grad), device))
            build[m].append(timed(lambda: structure(m, cells, grid), device))
            uncached[m].append(timed(lambda: uncached_step(m, frustum, geom, depth, context, grid, grad), device))
    med = lambda xs: 1000 * statistics.median(x[0] for x in xs)  # noqa: E731  wall clock
    plan = structs["ours"]
    return {
        "cached_ms": {m: med(v) for m, v in cached.items()},
        "cached_min_ms": {m: 1000 * min(x[0] for x in v) for m, v in cached.items()},
        "cached_cpu_ms": {m: 1000 * statistics.median(x[1] for x in v) for m, v in cached.items()},
        "uncached_ms": {m: med(v) for m, v in uncached.items()},
        "build_ms": {m: med(v) for m, v in build.items()},
        "geometry_ms": med(geometry),
        "points": plan.num_points,
        "pairs": plan.num_pairs,
    }


# -- memory --------------------------------------------------------------------------------------------
def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        return int(re.search(rf"^{field}:\s+(\d+) kB", f.read(), re.M).group(1))


def memory_child(method: str, batch: int, device_name: str) -> dict:
    """Extra peak memory (MiB) of one forward + backward of `method` (runs in a fresh process on CPU)."""
    device = torch.device(device_name)
    grid, geom, frustum, depth, context, grad = setup(batch, device)
    cells = flat_cell_index(grid, frustum_to_bev(frustum, geom))
    struct = structure(method, cells, grid)
    if device.type == "cuda":
        run(method, depth, context, cells, grid, struct, grad)
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
        run(method, depth, context, cells, grid, struct, grad)
        torch.cuda.synchronize(device)
        peak = (torch.cuda.max_memory_allocated(device) - before) / 2**20
        return {"peak_mib": peak, "how": "cuda.max_memory_allocated"}
    try:
        run(method, depth, context, cells, grid, struct, grad)  # warm-up (lazy init, thread pools)
        before = _status_kib("VmRSS")
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset VmHWM to the current RSS
        run(method, depth, context, cells, grid, struct, grad)
        return {"peak_mib": (_status_kib("VmHWM") - before) / 1024, "how": "VmHWM after clear_refs"}
    except OSError:  # no /proc/self/clear_refs: high-water mark of the whole process (an upper bound)
        before = _status_kib("VmRSS")
        run(method, depth, context, cells, grid, struct, grad)
        peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
        return {"peak_mib": peak, "how": "ru_maxrss (upper bound)"}


def measure_memory(method: str, batch: int, device: torch.device, threads: int) -> dict:
    if device.type == "cuda":
        return memory_child(method, batch, str(device))
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", MALLOC_TRIM_THRESHOLD_="0")
    cmd = [sys.executable, __file__, "--memory-child", method, str(batch), "--threads", str(threads), "--device", "cpu"]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


# -- report --------------------------------------------------------------------------------------------
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--memory-child", nargs=2, metavar=("METHOD", "BATCH"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.memory_child:
        print(json.dumps(memory_child(args.memory_child[0], int(args.memory_child[1]), args.device)))
        return
    device = torch.device(args.device)
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {args.threads} threads"
    print(f"BEV pooling, 6 cams × 102 depth × 16×44 features × {CHANNELS} ch -> 256×64 polar grid; {where}; "
          f"torch {torch.__version__}; median of {args.repeats}")
    summary = {}
    for b in args.batch:
        t = time_methods(b, device, args.repeats)
        mem = {m: measure_memory(m, b, device, args.threads) for m in METHODS}
        frustum_mib = b * 6 * 102 * 16 * 44 * CHANNELS * 4 / 2**20
        print(f"\nbatch {b}: {t['points']:,} frustum points in the grid, {t['pairs']:,} (cell, pixel) pairs; "
              f"B·N·D·H·W·C float32 = {frustum_mib:.0f} MiB; peak memory by {mem['ours']['how']}")
        print(f"{'method':31s} {'fwd+bwd ms':>10s} {'x ours':>7s} {'min ms':>7s} {'cpu ms':>7s} {'peak MiB':>9s} "
              f"{'x ours':>7s} {'struct ms':>9s} {'uncached ms':>11s} {'x ours':>7s}")
        for m in METHODS:
            c, pk, u = t["cached_ms"][m], mem[m]["peak_mib"], t["uncached_ms"][m]
            print(f"{LABELS[m]:31s} {c:10.1f} {c / t['cached_ms']['ours']:7.2f} {t['cached_min_ms'][m]:7.1f} "
                  f"{t['cached_cpu_ms'][m]:7.1f} {pk:9.1f} {pk / mem['ours']['peak_mib']:7.2f} {t['build_ms'][m]:9.1f} "
                  f"{u:11.1f} {u / t['uncached_ms']['ours']:7.2f}")
        print(f"(fwd+bwd: median wall clock with cached structures; min: fastest repeat; cpu: median process CPU time, "
              f"all threads; struct: plan / sort built once per geometry; uncached: geometry {t['geometry_ms']:.1f} ms "
              f"+ struct + fwd + bwd, i.e. a training step with augmentation)")
        summary[b] = (t, mem)
    t, mem = summary[min(summary)]
    print(f"\nspeedup_vs_cumsum={t['cached_ms']['cumsum'] / t['cached_ms']['ours']:.2f} "
          f"speedup_vs_naive={t['cached_ms']['naive'] / t['cached_ms']['ours']:.2f} "
          f"peak_memory_vs_naive={mem['ours']['peak_mib'] / mem['naive']['peak_mib']:.2f}")


if __name__ == "__main__":
    main()

"""Benchmark the temporal stereo: the tiny stereo preset against the same preset without it, and the cost volume.

1. Model step (forward + loss + backward, train mode) on a `data_samples/` batch whose slots all have their
   previous frame in the memory: `tiny-temporal-stereo-polar` against the baseline `stereo.enabled=false`
   (= `tiny-temporal-polar`), alternated in every repeat so that load from other processes hits both alike;
   median of the repeats.
2. The cost volume at the paper's size (256 x 704, stride-4 features 64 x 176 x 64 channels, 6 cameras, K = 7, 8
   groups, batch 1, forward + backward w.r.t. the current features): the valid-point path against the dense
   grid_sample reference.

The last line is `stereo_step_vs_no_stereo=X.XX`. Usage:
    python scripts/bench_stereo.py [--batch 2] [--repeats 5] [--threads 1] [--device cpu]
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
from polarbevdet.model.config import apply_overrides
from polarbevdet.model.presets import get_preset
from polarbevdet.model.detector import build_model
from polarbevdet.model.frustum import reference_rig_geometry
from polarbevdet.model.stereo_cost import cost_volume, cost_volume_reference, stereo_projection

PRESET = "tiny-temporal-stereo-polar"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def model_steps(batch_size: int, repeats: int, device: torch.device) -> dict[str, float]:
    root = default_dataroot()
    samples = load_samples(root, detect_version(root))
    firsts = [seq for seq in find_sequences(samples) if len(seq) >= 2][:batch_size]
    if len(firsts) < batch_size:
        raise SystemExit(f"data_samples has only {len(firsts)} sequences; use --batch {len(firsts)} or less")
    variants = {"stereo on": [], "stereo off": ["stereo.enabled=false"]}
    setups, out = {}, {name: [] for name in variants}
    for name, overrides in variants.items():
        cfg = apply_overrides(get_preset(PRESET), overrides)
        torch.manual_seed(0)
        model = build_model(cfg).to(device).train()
        ds = DetectionDataset(samples, dataroot=root, cfg=cfg, train=True, seed=0)
        first = collate([ds[SampleKey(int(s[0]), 0, True)] for s in firsts]).to(device)
        second = collate([ds[SampleKey(int(s[1]), 0, False)] for s in firsts]).to(device)
        setups[name] = (model, second, model(first).memory)
    for _ in range(repeats + 1):  # the first round is a warm-up
        for name, (model, batch, memory) in setups.items():
            _sync(device)
            t0 = time.perf_counter()
            res = model(batch, memory=memory)
            sum(model.loss(batch, res).values()).backward()
            model.zero_grad(set_to_none=True)
            _sync(device)
            out[name].append(time.perf_counter() - t0)
    return {k: statistics.median(v[1:]) for k, v in out.items()}


def cost_volumes(repeats: int, device: torch.device) -> dict[str, float]:
    cur = reference_rig_geometry(1, image_size=(256, 704))
    prev = reference_rig_geometry(1, image_size=(256, 704))
    g_prev = torch.eye(4, dtype=torch.float64)[None]
    g_cur = g_prev.clone()
    g_cur[0, 0, 3] = 3.0  # 3 m forward
    lin, tau = stereo_projection(cur, g_cur, prev, g_prev)
    gen = torch.Generator().manual_seed(0)
    feats = lambda: torch.nn.functional.normalize(torch.randn(1, 6, 64, 64, 176, generator=gen), dim=2)  # noqa: E731
    f_cur, f_prev = feats().to(device).requires_grad_(), feats().to(device)
    depths = (torch.rand(1, 6, 7, 64, 176, generator=gen, dtype=torch.float64) * 50 + 1).to(device)
    lin, tau = lin.to(device), tau.to(device)
    times = {}
    for name, fn in (("valid points", cost_volume), ("dense reference", cost_volume_reference)):
        t = []
        for _ in range(repeats + 1):
            _sync(device)
            t0 = time.perf_counter()
            fn(f_cur, f_prev, lin, tau, depths, groups=8, image_size=(256, 704)).sum().backward()
            _sync(device)
            t.append(time.perf_counter() - t0)
        times[name] = statistics.median(t[1:])
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    steps = model_steps(args.batch, args.repeats, device)
    print(f"{PRESET} step (forward + loss + backward), batch {args.batch}, {args.threads} thread(s), {device}:")
    for name, sec in steps.items():
        print(f"  {name:<12} {sec * 1000:8.1f} ms")
    cv = cost_volumes(args.repeats, device)
    print("cost volume at 256 x 704 (64 x 176 x 64 ch, 6 cameras, K = 7, batch 1), forward + backward:")
    for name, sec in cv.items():
        print(f"  {name:<16} {sec * 1000:8.1f} ms")
    print(f"stereo_step_vs_no_stereo={steps['stereo on'] / steps['stereo off']:.2f}")


if __name__ == "__main__":
    main()

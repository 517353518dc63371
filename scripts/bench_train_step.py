"""One training step of a preset on one fixed batch: eager NCHW (the baseline), channels_last, fused AdamW, bf16, compile.

    python scripts/bench_train_step.py [--preset tiny-polar] [--steps 20] [--threads 2] [--compile-mode default]

Each variant starts from the same weights and batch (data_samples/, the preset's image size) and runs warm-up steps
then `--steps` timed steps of forward + loss + backward + AdamW; the table gives the median step time, the speed-up
against the baseline, and the largest relative difference of the loss curve from the baseline's over the timed
steps (equal results: float rounding only; the bf16 autocast row is another precision, so its difference is not
rounding and it is reported for reference). torch.compile's first steps (its compilation) are reported apart.
Variants run one after another in this process, interleaved per step block, so machine load moves them alike.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def make_batch(cfg, batch_size: int):
    from polarbevdet.data.loading.dataset import DetectionDataset, collate
    from polarbevdet.data.nuscenes.samples import load_samples

    root = ROOT / "data_samples"
    version = next(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
    ds = DetectionDataset(load_samples(root, version), dataroot=root, cfg=cfg, train=True, seed=0)
    return collate([ds[i] for i in range(batch_size)])


def make_step(cfg, state, *, compile_mode: str | None, fused: bool = False, bf16: bool = False):
    import contextlib

    from polarbevdet.model.detector import build_model

    model = build_model(cfg).train()
    model.load_state_dict(state)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, fused=fused or None)
    forward = torch.compile(model, mode=compile_mode) if compile_mode else model

    def step(batch) -> float:
        with torch.autocast("cpu", torch.bfloat16) if bf16 else contextlib.nullcontext():
            out = forward(batch)
            loss = sum(model.loss(batch, out).values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return float(loss.detach())

    return step


def main() -> None:
    from polarbevdet.model.config import apply_overrides
    from polarbevdet.model.detector import build_model
    from polarbevdet.model.presets import get_preset

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny-polar")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--compile-mode", default="default", help="torch.compile mode ('none' to skip it)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    base = get_preset(args.preset)
    nchw, nhwc = (apply_overrides(base, [f"image_encoder.channels_last={v}"]) for v in ("false", "true"))
    variants = {  # name -> (config, compile mode, fused AdamW, bf16 autocast)
        "eager NCHW (baseline)": (nchw, None, False, False),
        "eager channels_last": (nhwc, None, False, False),
        "channels_last + fused AdamW": (nhwc, None, True, False),
        "channels_last + bf16 autocast": (nhwc, None, False, True),
    }
    if args.compile_mode != "none":
        variants[f"torch.compile ({args.compile_mode}), as the preset"] = (base, args.compile_mode, False, False)
    torch.manual_seed(0)
    state = build_model(base).state_dict()
    batch = make_batch(base, args.batch_size)
    steps, times, losses, first = {}, {}, {}, {}
    for name, (cfg, mode, fused, bf16) in variants.items():
        torch.manual_seed(0)
        steps[name] = make_step(dataclasses.replace(cfg), state, compile_mode=mode, fused=fused, bf16=bf16)
        t0 = time.perf_counter()
        for _ in range(args.warmup):
            steps[name](batch)
        first[name] = time.perf_counter() - t0
        times[name], losses[name] = [], []
    for _ in range(args.steps):  # interleaved: one step of each variant per round
        for name in variants:
            t0 = time.perf_counter()
            losses[name].append(steps[name](batch))
            times[name].append(time.perf_counter() - t0)
    baseline = next(iter(variants))
    ref = losses[baseline]
    print(f"{args.preset}, batch {args.batch_size}, {args.threads} thread(s), torch {torch.__version__}, "
          f"{args.steps} timed steps after {args.warmup} warm-up steps:")
    print(f"  {'variant':<40} {'median s/step':>13} {'speed-up':>9} {'warm-up s':>10} {'max rel. loss diff':>19}")
    for name in variants:
        med = statistics.median(times[name])
        diff = max(abs(a - b) / abs(b) for a, b in zip(losses[name], ref))
        print(f"  {name:<40} {med:>13.3f} {statistics.median(times[baseline]) / med:>8.2f}x {first[name]:>10.1f} "
              f"{diff:>19.2e}")


if __name__ == "__main__":
    main()

"""One-command GPU check (at most ~5 minutes on one GPU): does the training and inference path run, how fast, in
how much memory, in which precision. Writes OUT/gpu_check.json and OUT/gpu_check.md (markdown tables).

Sections (the same report on a CPU, where `--quick` is implied: tiny presets, fewer steps, fp16 reported n/a):
1. environment: device, torch / CUDA / cuDNN versions, GPU count, bf16 support;
2. training step: `polarbevdet-r50` and `paper-r50-polar` at 256 x 704 (image_encoder.pretrained=none), batch 8
   and 1, fp32 / bf16 / fp16 (fp16 with torch's dynamic GradScaler): median step time after warm-up (CUDA
   events) and peak memory (torch.cuda.max_memory_allocated); a step that runs out of memory is reported as such;
3. inference latency at batch 1 by stage (`polarbevdet.inference.stages`: image encoder + neck, depth net with
   stereo, view-transform pooling, temporal fusion, BEV encoder, head; decoding + NMS apart, as BEVDet's tables:
   BEVDet-R50 256 x 704 is 28.9 ms in PyTorch on an RTX 3090) and FPS, fp32;
4. BEV pooling, fast (sparse plan) against naive (index_add_), forward + backward at the model's size;
5. learning: `polarbev train` (the real engine, AMP auto) for 30 steps on the embedded data_samples/ (a
   synthetic world): every logged loss finite, and the mean of the last 5 below the first 5;
6. DDP: with several visible GPUs the same 10 steps under torchrun on all of them (replicas must agree).

Usage: python scripts/gpu_check.py [--out gpu_check/] [--quick] [--device cuda|cpu] [--steps 30]
Tested on the CPU in its reduced form (tests/test_gpu_check.py), so it never rots.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parents[1]
FULL_PRESETS = ("polarbevdet-r50", "paper-r50-polar")
QUICK_PRESETS = ("tiny-temporal-stereo-polar", "tiny-polar")
PRECISIONS = ("fp32", "bf16", "fp16")


def environment(device: torch.device) -> dict[str, Any]:
    env = {"device": str(device), "torch": torch.__version__, "cuda": torch.version.cuda,
           "cudnn": torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None,
           "gpus": torch.cuda.device_count() if torch.cuda.is_available() else 0,
           "python": sys.version.split()[0], "cpu_threads": torch.get_num_threads()}
    if device.type == "cuda":
        env["name"] = torch.cuda.get_device_name(device)
        env["bf16_supported"] = bool(torch.cuda.is_bf16_supported())
        env["memory_gib"] = round(torch.cuda.get_device_properties(device).total_memory / 2 ** 30, 1)
    else:
        import platform

        env["name"] = platform.processor() or platform.machine()
    return env


def _infos(tmp: Path) -> Path:
    from polarbevdet.data.infofiles.prepare import prepare_data
    from polarbevdet.data.nuscenes.dataroot import default_dataroot, detect_version

    root = default_dataroot()
    out = tmp / "infos"
    prepare_data(dataroot=root, version=detect_version(root), out=out)
    return out


def _model_and_batch(preset: str, batch: int, infos: Path, device: torch.device, *, quick: bool, train: bool):
    from polarbevdet.data.nuscenes.dataroot import default_dataroot
    from polarbevdet.data.loading.dataset import DetectionDataset, SampleKey, collate
    from polarbevdet.data.infofiles.infos import load_infos
    from polarbevdet.model.config import apply_overrides
    from polarbevdet.model.presets import get_preset
    from polarbevdet.model.detector import build_model

    cfg = apply_overrides(get_preset(preset), [] if quick else ["image_encoder.pretrained=none"])
    torch.manual_seed(0)
    model = build_model(cfg).to(device)
    records = load_infos(infos / "infos_train.npz")
    ds = DetectionDataset(records, dataroot=default_dataroot(), cfg=cfg, train=train, seed=0)
    items = [ds[SampleKey(i % len(records), 0, True)] for i in range(batch)]
    return model, collate(items).to(device)


def _timer(device: torch.device):
    if device.type == "cuda":
        def start():
            e = torch.cuda.Event(enable_timing=True)
            e.record()
            return e

        def stop(s):
            e = torch.cuda.Event(enable_timing=True)
            e.record()
            torch.cuda.synchronize(device)
            return s.elapsed_time(e)
        return start, stop
    return time.perf_counter, lambda s: (time.perf_counter() - s) * 1000.0


def train_steps(presets, batches, infos: Path, device: torch.device, *, quick: bool, repeats: int) -> list[dict]:
    from polarbevdet.engine.distributed import DistContext
    from polarbevdet.engine.step import StepOptions, optimizer_step

    ctx = DistContext(rank=0, world_size=1, local_rank=0, local_world_size=1, device=device)
    start, stop = _timer(device)
    rows = []
    for preset in presets:
        for b in batches:
            model, batch = _model_and_batch(preset, b, infos, device, quick=quick, train=True)
            for precision in PRECISIONS:
                row: dict[str, Any] = {"preset": preset, "batch": b, "precision": precision}
                if precision == "fp16" and device.type != "cuda":
                    rows.append({**row, "status": "n/a (fp16 needs CUDA)"})
                    continue
                amp = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[precision]
                m = copy.deepcopy(model).train()
                opt = torch.optim.AdamW(m.parameters(), lr=1e-4)
                scaler = torch.amp.GradScaler("cuda") if precision == "fp16" else None
                options = StepOptions(amp_dtype=amp, grad_clip=5.0, use_history=True)
                if device.type == "cuda":
                    torch.cuda.empty_cache()
                    torch.cuda.reset_peak_memory_stats(device)
                times, memory, losses = [], None, []
                try:
                    for i in range(2 + repeats):
                        s = start()
                        r = optimizer_step(model=m, optimizer=opt, scaler=scaler, ema=None, micro_batches=[batch],
                                           step=i, ctx=ctx, options=options, memory=memory)
                        ms = stop(s)
                        memory = r.memory
                        losses.append(r.total)
                        if i >= 2:
                            times.append(ms)
                    row.update(status="ok", step_ms=statistics.median(times),
                               finite=all(map(math.isfinite, losses)))
                    if device.type == "cuda":
                        row["peak_memory_gib"] = round(torch.cuda.max_memory_allocated(device) / 2 ** 30, 2)
                except torch.cuda.OutOfMemoryError:
                    row["status"] = "out of memory"
                rows.append(row)
                del m, opt, memory
    return rows


def latency(presets, infos: Path, device: torch.device, *, quick: bool, repeats: int) -> list[dict]:
    from polarbevdet.inference.stages import stage_latency

    rows = []
    for preset in presets:
        model, batch = _model_and_batch(preset, 1, infos, device, quick=quick, train=False)
        rows.append({"preset": preset, **stage_latency(model, batch, device=device, warmup=3, repeats=repeats)})
    return rows


def pooling(preset: str, infos: Path, device: torch.device, *, quick: bool, repeats: int) -> dict[str, Any]:
    model, batch = _model_and_batch(preset, 1, infos, device, quick=quick, train=False)
    vt = model.view_transformer
    d = vt.depth_bins.num_bins
    hf, wf = vt.feature_size
    g = torch.Generator(device="cpu").manual_seed(0)
    depth = torch.rand(1, 6, d, hf, wf, generator=g).softmax(2).to(device).requires_grad_(True)
    context = torch.randn(1, 6, 80, hf, wf, generator=g).to(device).requires_grad_(True)
    start, stop = _timer(device)
    out: dict[str, Any] = {"preset": preset, "depth_bins": d, "feature_size": [hf, wf], "grid": list(vt.grid.shape)}
    for name, fast in (("fast", True), ("naive", False)):
        vt.fast_pooling = fast
        times = []
        for i in range(2 + repeats):
            s = start()
            vt(depth, context, batch.geometry).sum().backward()
            ms = stop(s)
            if i >= 2:
                times.append(ms)
        out[f"{name}_ms"] = statistics.median(times)
    vt.fast_pooling = True
    out["speedup"] = out["naive_ms"] / out["fast_ms"]
    return out


def learning(preset: str, infos: Path, device: torch.device, *, steps: int, quick: bool, tmp: Path) -> dict[str, Any]:
    from polarbevdet.data.nuscenes.dataroot import default_dataroot
    from polarbevdet.engine.config import apply_train_overrides, default_recipe, get_recipe
    from polarbevdet.engine.loop import TrainRequest, run_training
    from polarbevdet.model.config import apply_overrides
    from polarbevdet.model.presets import get_preset

    cfg = apply_overrides(get_preset(preset), [] if quick else ["image_encoder.pretrained=none"])
    train = apply_train_overrides(get_recipe(default_recipe(preset)),
                                  [f"max_steps={steps}", "log_every=1", f"checkpoint_every={steps}", "batch_size=4",
                                   "total_batch=none", "optim.lr=2e-4" if not quick else "optim.lr=2e-3"])
    run = tmp / f"learn-{preset}"
    summary = run_training(TrainRequest(preset=preset, model_cfg=cfg, train_cfg=train, infos=infos / "infos_train.npz",
                                        dataroot=default_dataroot(), run_dir=run, device=str(device), report=False))
    losses = [json.loads(x)["loss"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    first, last = statistics.mean(losses[:5]), statistics.mean(losses[-5:])
    return {"preset": preset, "steps": summary.step, "amp": train.amp, "samples_per_s": summary.samples_per_s,
            "loss_first5": first, "loss_last5": last, "finite": all(map(math.isfinite, losses)),
            "falling": last < first}


def ddp(preset: str, infos: Path, gpus: int, tmp: Path) -> dict[str, Any]:
    run = tmp / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(gpus), "-m",
           "polarbevdet_cli.main", "train", "--preset", preset, "--set", "image_encoder.pretrained=none",
           "--infos", str(infos), "--run-dir", str(run), "--max-steps", "10", "--batch-size", "2",
           "--set", "train.log_every=1"]
    t = time.perf_counter()
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=dict(os.environ, POLARBEV_PROGRESS="0"))
    out: dict[str, Any] = {"gpus": gpus, "rc": p.returncode, "seconds": time.perf_counter() - t}
    if p.returncode == 0:
        s = json.loads((run / "summary.json").read_text())
        out.update(replica_max_abs_diff=s["replica_max_abs_diff"], samples_per_s=s["samples_per_s"])
    else:
        out["stderr_tail"] = p.stderr[-1500:]
    return out


def markdown(doc: dict[str, Any]) -> str:
    env = doc["environment"]
    lines = [f"# gpu_check — {env.get('name')} ({env['device']}), torch {env['torch']}, CUDA {env['cuda']}", "",
             f"mode: {doc['mode']}; total {doc['seconds']:.0f} s", "", "## Training step (median ms, peak memory)", "",
             "| preset | batch | precision | status | step ms | peak GiB |", "|---|---|---|---|---|---|"]
    for r in doc["train_step"]:
        lines.append(f"| {r['preset']} | {r['batch']} | {r['precision']} | {r['status']} | "
                     f"{r.get('step_ms', float('nan')):.1f} | {r.get('peak_memory_gib', '-')} |")
    stages = [k for k in doc["latency"][0] if k != "preset"] if doc["latency"] else []
    lines += ["", "## Inference latency at batch 1 (median ms, fp32)", "",
              "| stage | " + " | ".join(r["preset"] for r in doc["latency"]) + " |",
              "|---|" + "---|" * len(doc["latency"])]
    for k in stages:
        lines.append(f"| {k} | " + " | ".join(f"{r[k]:.2f}" for r in doc["latency"]) + " |")
    p = doc["pooling"]
    lines += ["", "## BEV pooling (forward + backward, batch 1)", "",
              f"{p['preset']}: fast {p['fast_ms']:.2f} ms, naive {p['naive_ms']:.2f} ms, {p['speedup']:.2f}x", "",
              "## Learning (polarbev train)", "",
              f"{doc['learning']['preset']}: {doc['learning']['steps']} steps, loss {doc['learning']['loss_first5']:.3f}"
              f" -> {doc['learning']['loss_last5']:.3f} (finite {doc['learning']['finite']}, falling "
              f"{doc['learning']['falling']}), {doc['learning']['samples_per_s']:.1f} samples/s", "",
              "## DDP", "", json.dumps(doc["ddp"])]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("gpu_check"))
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--quick", action="store_true", help="tiny presets and fewer steps (implied on a CPU)")
    ap.add_argument("--steps", type=int, default=30, help="learning steps (quick: 10)")
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    quick = args.quick or device.type != "cuda"
    presets = QUICK_PRESETS if quick else FULL_PRESETS
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gpu_check.") as tmp_name:
        tmp = Path(tmp_name)
        infos = _infos(tmp)
        doc: dict[str, Any] = {"mode": "quick (tiny presets)" if quick else "full", "environment": environment(device)}
        doc["train_step"] = train_steps(presets, (2, 1) if quick else (8, 1), infos, device, quick=quick,
                                        repeats=2 if quick else 5)
        doc["latency"] = latency(presets, infos, device, quick=quick, repeats=3 if quick else 20)
        doc["pooling"] = pooling(presets[-1], infos, device, quick=quick, repeats=2 if quick else 10)
        doc["learning"] = learning(presets[-1], infos, device, steps=10 if quick else args.steps, quick=quick, tmp=tmp)
        gpus = doc["environment"]["gpus"]
        doc["ddp"] = ddp(presets[-1], infos, gpus, tmp) if device.type == "cuda" and gpus > 1 else \
            {"skipped": f"{gpus} GPU(s) visible: DDP needs 2 or more"}
    doc["seconds"] = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "gpu_check.json").write_text(json.dumps(doc, indent=2) + "\n")
    text = markdown(doc)
    (args.out / "gpu_check.md").write_text(text)
    print(text)
    ok = doc["learning"]["finite"] and doc["learning"]["falling"] and \
        all(r["status"] != "ok" or r["finite"] for r in doc["train_step"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

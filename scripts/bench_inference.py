"""Batch-1 inference latency by stage: PyTorch eager vs ONNX Runtime on the CPU, in the same run, medians.

    python scripts/bench_inference.py [--configs tiny-polar,tiny-polar@256x704,paper-r50-polar@256x704]
                                      [--repeats 10] [--warmup 3] [--threads 2] [--out bench_inference/]

For every configuration (preset[@HxW]; random weights, `image_encoder.pretrained=none`; six random images on the
reference nuScenes rig; temporal presets stream their memory through the repeats):

- PyTorch eager: `inference.stages.stage_latency` (forward hooks on the detector's own submodules: no second copy
  of the forward), post-processing = the model's decoding + NMS;
- ONNX Runtime (CPU execution provider, all graph optimisations, `--threads` intra-op threads): the graph of
  `polarbev export` (`deploy.export.export_model`, verified against the model first), once with the geometry computed
  in the graph and once with `--fixed-geometry`. End to end = session.run + the numpy decoder (`deploy.decode_numpy`),
  timed without profiling; the per-stage split comes from ONNX Runtime's profiler (a second session, the same
  repeats): every node's kernel time, attributed to a stage by its scope (`/image_encoder/...`, `/view_transform/...`,
  the module names the exporter gives the nodes), summed per run, median over the runs. The profiled sum includes the
  profiler's overhead, so the stage columns are a split, the end-to-end row the speed.

The table compares against the named baseline, eager PyTorch in the same run; the goal is ONNX Runtime ≥ 1.5× eager
end to end. Writes `bench_inference.csv` and `bench_inference.json` (machine, threads, versions, load) to `--out`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from polarbevdet.inference.stages import DECODE, STAGES, stage_latency  # noqa: E402

ORT_SCOPES: dict[str, tuple[str, ...]] = {  # stage -> first scope component of the graph's node names
    "image encoder + neck": ("image_encoder", "image_neck"),
    "depth net (+ stereo)": ("depth_net", "stereo_term"),
    "view transform (pooling)": ("view_transform",),
    "temporal fusion": ("temporal_fusion",),
    "BEV encoder": ("bev_preprocess", "sae", "bev_encoder"),
    "head": ("head",),
}
OTHER = "other (outside the stages)"
GOAL = 1.5


def _stage_of(node: str) -> str:
    parts = node.split("/")
    scope = parts[1] if len(parts) > 2 else ""
    for stage, scopes in ORT_SCOPES.items():
        if scope in scopes:
            return stage
    return OTHER


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def build(config: str):
    """'preset[@HxW]' -> (model in eval mode, its ModelConfig)."""
    from polarbevdet.model.config import apply_overrides
    from polarbevdet.model.presets import get_preset
    from polarbevdet.model.detector import build_model

    preset, _, size = config.partition("@")
    sets = ["image_encoder.pretrained=none"]
    if size:
        h, w = size.lower().split("x")
        sets.append(f"data.image_size={int(h)},{int(w)}")
    cfg = apply_overrides(get_preset(preset), sets)
    torch.manual_seed(0)
    return build_model(cfg).eval(), cfg


def eager(model, batch, *, warmup: int, repeats: int) -> dict[str, float]:
    med = stage_latency(model, batch, device=torch.device("cpu"), warmup=warmup, repeats=repeats)
    out = {stage: med[stage] for stage in STAGES}
    out[OTHER] = med["other (in the network, outside the stages)"]
    out["network"], out[DECODE], out["end to end"] = med["network"], med[DECODE], med["end to end"]
    return out


def onnx_runtime(folder: Path, frames: list, *, temporal: bool, threads: int, warmup: int,
                 repeats: int) -> dict[str, float]:  # noqa: ARG001 - temporal: the memory is in det.run
    """End to end without the profiler, the stage split with it (module docstring)."""
    from polarbevdet.deploy.decode_numpy import decode_maps
    from polarbevdet.deploy.frames import batch_to_frame
    from polarbevdet.deploy.onnx_runtime import OnnxDetector

    feeds = [batch_to_frame(b, temporal=temporal) for b in frames]
    det = OnnxDetector(folder, threads=threads)
    rows, memory = [], None
    for i in range(warmup + repeats):  # the same frame every time, the memory carried: as stage_latency does
        t0 = time.perf_counter()
        maps, memory = det.run(feeds[0], memory)
        t1 = time.perf_counter()
        decode_maps(maps, det.grid, det.decoding)
        t2 = time.perf_counter()
        if i >= warmup:
            rows.append({"network": 1e3 * (t1 - t0), DECODE: 1e3 * (t2 - t1), "end to end": 1e3 * (t2 - t0)})
    out = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    with tempfile.TemporaryDirectory() as tmp:
        prof = OnnxDetector(folder, threads=threads, profile_prefix=str(Path(tmp) / "ort"))
        memory = None
        for _ in range(warmup + repeats):
            _, memory = prof.run(feeds[0], memory)
        events = json.loads(Path(prof.end_profiling()).read_text())
    runs = [e for e in events if e.get("name") == "model_run"][warmup:]
    nodes = [e for e in events if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time")]
    per_run = []
    for run in runs:
        lo, hi = run["ts"], run["ts"] + run["dur"]
        split = {stage: 0.0 for stage in (*ORT_SCOPES, OTHER)}
        for e in nodes:
            if lo <= e["ts"] <= hi:
                split[_stage_of(e["name"][: -len("_kernel_time")])] += e["dur"] / 1e3
        per_run.append(split)
    for stage in (*ORT_SCOPES, OTHER):
        out[stage] = statistics.median(r[stage] for r in per_run)
    return out


def bench(config: str, *, threads: int, warmup: int, repeats: int, work: Path) -> dict:
    from polarbevdet.deploy.export import export_model, rig_frames

    torch.set_num_threads(threads)
    model, cfg = build(config)
    frames = rig_frames(cfg, 1, 2 if model.is_temporal else 1)
    result = {"config": config, "preset": cfg.name, "image_size": list(cfg.data.image_size),
              "eager": eager(model, frames[0], warmup=warmup, repeats=repeats)}
    for name, fixed in (("onnxruntime", False), ("onnxruntime fixed geometry", True)):
        folder = work / f"{config.replace('@', '_')}-{'fixed' if fixed else 'dynamic'}"
        folder.mkdir(parents=True, exist_ok=True)
        exp = export_model(model, cfg, frames=frames, out_dir=folder, fixed_geometry=fixed,
                           example="reference rig, random images")
        torch.set_num_threads(threads)
        result[name] = onnx_runtime(folder, frames, temporal=model.is_temporal, threads=threads, warmup=warmup,
                                    repeats=repeats)
        result[name]["max |Δ| vs eager"] = max(exp.max_abs_diff.values())
        result[name]["model MiB"] = exp.megabytes
    return result


ROWS = (*STAGES, OTHER, "network", DECODE, "end to end")


def print_table(results: list[dict], meta: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    for r in results:
        e, o, f = r["eager"], r["onnxruntime"], r["onnxruntime fixed geometry"]
        table = Table(title=f"{r['config']} ({r['image_size'][0]}x{r['image_size'][1]}), batch 1, "
                            f"{meta['threads']} threads, ms (median of {meta['repeats']})")
        for col in ("stage", "PyTorch eager", "ONNX Runtime", "ORT fixed geometry", "eager / ORT",
                    "eager / ORT fixed"):
            table.add_column(col, justify="left" if col == "stage" else "right")
        for row in ROWS:
            table.add_row(row, f"{e[row]:.1f}", f"{o[row]:.1f}", f"{f[row]:.1f}",
                          f"{e[row] / o[row]:.2f}x" if o[row] > 0.05 else "", f"{e[row] / f[row]:.2f}x"
                          if f[row] > 0.05 else "")
        table.add_row("FPS", f"{1e3 / e['end to end']:.2f}", f"{1e3 / o['end to end']:.2f}",
                      f"{1e3 / f['end to end']:.2f}", "", "")
        console.print(table)
        speed, speed_fixed = e["end to end"] / o["end to end"], e["end to end"] / f["end to end"]
        verdict = "met" if speed >= GOAL else "NOT met"
        print(f"{r['config']}: ONNX Runtime {speed:.2f}x eager end to end (fixed geometry {speed_fixed:.2f}x); "
              f"goal >= {GOAL}x: {verdict}; max |Δ| of the graph vs the model {o['max |Δ| vs eager']:.1e}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default="tiny-polar,tiny-polar@256x704,paper-r50-polar@256x704")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", default="bench_inference")
    args = parser.parse_args(argv)
    import onnxruntime

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"date": time.strftime("%Y-%m-%d %H:%M"), "cpu": _cpu_name(), "cores": os.cpu_count(),
            "threads": args.threads, "repeats": args.repeats, "warmup": args.warmup, "torch": torch.__version__,
            "onnxruntime": onnxruntime.__version__, "python": platform.python_version(),
            "load_average_before": list(os.getloadavg())}
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for config in args.configs.split(","):
            results.append(bench(config.strip(), threads=args.threads, warmup=args.warmup, repeats=args.repeats,
                                 work=Path(tmp)))
    meta["load_average_after"] = list(os.getloadavg())
    print_table(results, meta)
    (out / "bench_inference.json").write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    lines = ["config,stage,eager_ms,onnxruntime_ms,onnxruntime_fixed_geometry_ms"]
    for r in results:
        for row in ROWS:
            lines.append(f"{r['config']},{row},{r['eager'][row]:.3f},{r['onnxruntime'][row]:.3f},"
                         f"{r['onnxruntime fixed geometry'][row]:.3f}")
    (out / "bench_inference.csv").write_text("\n".join(lines) + "\n")
    print(f"machine: {meta['cpu']}, {meta['cores']} cores, {args.threads} threads; load {meta['load_average_before']}"
          f" -> {meta['load_average_after']}; wrote {out / 'bench_inference.csv'}, {out / 'bench_inference.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Proof that the tiny presets learn: train on one synthetic world, score on a held-out world of another seed.

    python scripts/learn_synthetic.py --work /tmp/learn [--minutes 30] [--variants tiny-polar,tiny-cartesian]
        [--train-scenes 40] [--train-seed 11] [--heldout-scenes 8] [--samples-per-scene 20] [--revolve] [--throughput]
        [--steps N [--checkpoints 4]] [--threads N] [--rig nuscenes|waymo5|front3|FILE.json] [--eval-fov]
    python scripts/learn_synthetic.py --work /tmp/all --combine /tmp/run-a /tmp/run-b   # one report of both

1. `make-synthetic` writes a training world (seed 11) and a held-out world (seed 22), each prepared into an
   info file of all its scenes (cached in --work; a folder with the same synthetic.json is reused).
2. Each variant (`NAME` = a model preset, or `NAME=preset:key=value;key=value` for overrides) trains with
   `polarbev train` for the same wall-clock budget on this machine (a subprocess: its own threads/workers
   policy), with checkpoints every few minutes; or, with --steps, for the same number of optimiser steps
   (--checkpoints of them, evenly spaced; --minutes and --checkpoint-minutes are then unused).
3. Every checkpoint's EMA weights are scored on every held-out sample (`eval --checkpoint`): the curve of
   held-out mAP, and of mAVE over the zero-velocity mAVE of the same detections, against training minutes
   (or optimiser steps under --steps; PNG); the last one gives the table row (NDS, mAP, TP errors, AP
   per class) beside train samples/s, inference samples/s, data-wait fraction and peak memory. With
   --train-check it is also scored on 4 of its own training scenes (under- vs over-fitting).
4. --throughput: the engine's samples/s beside (a) a pure compute step on one fixed batch and (b) a plain
   loop with torch defaults (DataLoader without workers, default threads) on the same preset, same run.
5. --rig: both worlds on that camera rig (make-synthetic --rig); --eval-fov scores within each model's grid
   (`eval --eval-fov grid`: a partial-azimuth grid such as tiny-waymo-polar's is scored on what it can see).
6. --revolve: each variant's drop from the original to the revolved view (paper Tab. revolve: polar −0.4
   NDS, Cartesian −2.4 NDS).
Writes --work/report/{learn_synthetic.csv, learn_synthetic.json, heldout_map_curve.png}.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TRAIN_SEED, HELDOUT_SEED = 11, 22


def sh(args: list[str], *, log: Path | None = None, env: dict | None = None) -> None:
    full_env = dict(os.environ, POLARBEV_PROGRESS="0", **(env or {}))
    out = open(log, "a") if log else subprocess.DEVNULL
    try:
        subprocess.run(args, check=True, stdout=out, stderr=subprocess.STDOUT if log else None, env=full_env)
    finally:
        if log:
            out.close()


def fail(message: str, *, prog: str = "learn_synthetic") -> None:
    """A bad argument: one line on stderr, exit status 2, nothing written."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def polarbev(*args: str, log: Path | None = None) -> None:
    sh([sys.executable, "-m", "polarbevdet_cli.main", *args], log=log)


# ----------------------------------------------------------------------------------------------- worlds
def load_infos(path: Path):
    from polarbevdet.data.infofiles.infos import load_infos as load

    return load(path)


def make_world(work: Path, name: str, *, seed: int, scenes: int, samples: int,
               rig: str = "nuscenes") -> tuple[Path, Path, Path]:
    """(dataroot, info file of all scenes, split file) of a synthetic world on camera rig `rig`, generated once."""
    root, infos, split_file = work / name, work / f"{name}_infos", work / f"{name}_all.json"
    want = {"seed": seed, "scenes": scenes, "samples_per_scene": samples, "rig": rig}
    meta = root / "synthetic.json"
    have = json.loads(meta.read_text()).get("config", {}) if meta.is_file() else {}
    if not all(have.get(k) == v for k, v in want.items()):
        polarbev("make-synthetic", "--out", str(root), "--seed", str(seed), "--scenes", str(scenes),
                 "--samples-per-scene", str(samples), "--rig", rig)
        if infos.exists():
            import shutil

            shutil.rmtree(infos)
    scene_names = [s["name"] for s in json.loads((root / "v1.0-synth" / "scene.json").read_text())]
    split_file.write_text(json.dumps({"all": scene_names, "check": scene_names[:4]}))
    if not (infos / "infos_all.npz").is_file():
        polarbev("prepare-data", "--dataroot", str(root), "--split-file", str(split_file), "--out", str(infos))
    return root, infos, split_file


# ------------------------------------------------------------------------------------------- variants
def parse_variant(text: str) -> tuple[str, str, list[str]]:
    """'tiny-polar' or 'name=preset:k=v;k=v' -> (name, preset, overrides)."""
    if "=" in text.split(":")[0]:
        name, rest = text.split("=", 1)
    else:
        name, rest = text, text
    preset, _, over = rest.partition(":")
    return name, preset, [o for o in over.split(";") if o]


def train_variant(work: Path, name: str, preset: str, overrides: list[str], *, world, minutes: float,
                  checkpoint_minutes: float, steps: int | None = None, checkpoints: int = 4,
                  extra_sets: tuple[str, ...] = ()) -> Path:
    run = work / "runs" / name
    if (run / "summary.json").is_file():
        return run  # already trained with this budget (delete the folder to retrain)
    if run.exists():
        import shutil

        shutil.rmtree(run)
    root, infos, _ = world
    # a checkpoint every `checkpoint_minutes` and a schedule that fits the budget need the step time: a timing run
    # on the 4 check scenes (their cache warms after one epoch of 20 steps), cold = its first 20 steps (data
    # decoded, as in the first epoch of the real run), warm = its last 20 (data from the cache)
    probe = work / "runs" / f".probe-{name}"
    if probe.exists():
        import shutil

        shutil.rmtree(probe)
    sets = [a for o in overrides for a in ("--set", o)] + [a for o in extra_sets for a in ("--set", o)]
    if steps is not None:  # a step budget: the same optimiser steps for every variant, whatever the host's speed
        every = max(20, steps // checkpoints)
        print(f"{name}: {steps} steps, a checkpoint every {every}", flush=True)
        run.parent.mkdir(parents=True, exist_ok=True)
        polarbev("train", "--preset", preset, *sets, "--infos", str(infos), "--split", "all", "--dataroot", str(root),
                 "--run-dir", str(run), "--max-steps", str(steps), "--set", f"train.checkpoint_every={every}",
                 "--set", "train.keep_checkpoints=1000", "--set", "train.epochs=1000", log=work / "runs" / f"{name}.log")
        return run
    polarbev("train", "--preset", preset, *sets, "--infos", str(infos), "--split", "check", "--dataroot", str(root),
             "--run-dir", str(probe), "--max-steps", "60", "--set", "train.log_every=20")
    lines = [json.loads(line) for line in (probe / "metrics.jsonl").read_text().splitlines()]
    cold_s, warm_s = lines[0]["step_time_s"], lines[-1]["step_time_s"]
    first_epoch = len(load_infos(infos / "infos_all.npz")) // lines[-1].get("batch_size", 4)
    every = max(20, int(checkpoint_minutes * 60 / warm_s))
    # the schedule (warm-up, constant, linear decay over the last 20 %) ends just inside the budget, so the decay
    # completes; --max-minutes only guards against a slower machine
    budget_s = minutes * 60 * 0.95
    steps = int(first_epoch + max(0.0, budget_s - first_epoch * cold_s) / warm_s)
    print(f"{name}: probe {cold_s:.3f} s/step cold, {warm_s:.3f} warm -> {steps} steps, a checkpoint every {every}",
          flush=True)
    polarbev("train", "--preset", preset, *sets, "--infos", str(infos), "--split", "all", "--dataroot", str(root),
             "--run-dir", str(run), "--max-minutes", str(minutes), "--max-steps", str(steps),
             "--set", f"train.checkpoint_every={every}", "--set", "train.keep_checkpoints=1000",
             "--set", "train.epochs=1000", log=work / "runs" / f"{name}.log")
    return run


def evaluate(run_or_ckpt: Path, world, out: Path, *, split: str = "all", revolve: int = 0,
             fov: bool = False) -> dict:
    from polarbevdet.eval.fov import GRID
    from polarbevdet.inference.evaluate_checkpoint import evaluate_checkpoint

    root, infos, split_file = world
    out.mkdir(parents=True, exist_ok=True)
    info_file = infos / f"infos_{split}.npz"  # (make_world prepares one file per split of its split file)
    step, ckpt = _checkpoint_of(run_or_ckpt)
    results = out / "results_nusc.json"
    if results.is_file() and results.stat().st_mtime > ckpt.stat().st_mtime and not fov:
        # this checkpoint's detections are already there (an earlier invocation): score them, do not infer again
        from polarbevdet.eval.evaluate import evaluate_results

        s = evaluate_results(results, dataroot=root, version="v1.0-synth", split=split,
                             split_file=split_file).summary
        speed = None
    else:
        r = evaluate_checkpoint(checkpoint=run_or_ckpt, infos=info_file, dataroot=root,
                                version="v1.0-synth", split=split, split_file=split_file, out_dir=out,
                                revolve_step=revolve, batch_size=4, eval_fov=GRID if fov else None)
        s, step, speed = r.result.summary, r.step, r.prediction.samples_per_s
    return {"step": step, "NDS": s["nd_score"], "mAP": s["mean_ap"],
            **{k: v for k, v in s["tp_errors"].items()}, "AP": s["mean_dist_aps"],
            "inference_samples_per_s": speed}


def _checkpoint_of(run_or_ckpt: Path) -> tuple[int, Path]:
    """(step, file) of a checkpoint file or of a run directory's newest checkpoint."""
    from polarbevdet.checkpoint import list_checkpoints

    path = Path(run_or_ckpt)
    if path.is_dir():
        return list_checkpoints(path / "checkpoints")[-1]
    return next((st, p) for st, p in list_checkpoints(path.parent) if p == path)


def zero_velocity_vel_err(out: Path, world) -> float:
    """mAVE of the detections in `out`/results_nusc.json with every velocity set to (0, 0): what a model that has
    not learned velocity scores (a temporal model must beat it to show that history informs velocity)."""
    from polarbevdet.eval.evaluate import evaluate_results

    root, _, split_file = world
    results = json.loads((out / "results_nusc.json").read_text())
    for boxes in results["results"].values():
        for box in boxes:
            box["velocity"] = [0.0, 0.0]
    zero = out / "zero_velocity"
    zero.mkdir(exist_ok=True)
    (zero / "results_nusc.json").write_text(json.dumps(results))
    s = evaluate_results(zero / "results_nusc.json", dataroot=root, version="v1.0-synth", split="all",
                         split_file=split_file).summary
    return float(s["tp_errors"]["vel_err"])


def curve(run: Path, world, out: Path, *, fov: bool = False) -> list[dict]:
    from polarbevdet.checkpoint import list_checkpoints

    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    points = []
    for step, path in list_checkpoints(run / "checkpoints"):
        elapsed = next((m["elapsed_s"] for m in metrics if m["step"] >= step), metrics[-1]["elapsed_s"])
        row = evaluate(path, world, out / f"step_{step}", fov=fov)
        point = {"step": step, "minutes": elapsed / 60, "mAP": row["mAP"], "NDS": row["NDS"], "car": row["AP"]["car"],
                 "mAVE": row["vel_err"]}
        if not fov:  # the zero-velocity reference is scored on the whole world
            point["zero_velocity_mAVE"] = zero_velocity_vel_err(out / f"step_{step}", world)
        points.append(point)
    return points


# ------------------------------------------------------------------------------------------ throughput
def throughput(preset: str, overrides: list[str], world, *, steps: int = 12) -> dict:
    """samples/s of a pure compute step on one fixed batch (engine threads) and of a plain torch loop (the model's
    overrides only: `train.*` ones set the engine's run, which neither of these uses)."""
    overrides = [o for o in overrides if not o.startswith("train.")]
    code = f"""
import json, time, torch
from polarbevdet.data.loading.dataset import DetectionDataset, collate
from polarbevdet.data.infofiles.infos import load_infos
from polarbevdet.engine.config import default_recipe, get_recipe
from polarbevdet.engine.resources import resolve_workers_threads
from polarbevdet.model.config import apply_overrides
from polarbevdet.model.presets import get_preset
from polarbevdet.model.detector import build_model
mode = "{{mode}}"
cfg = apply_overrides(get_preset({preset!r}), {overrides!r})
tc = get_recipe(default_recipe({preset!r}))
ds = DetectionDataset(load_infos({str(world[1] / 'infos_all.npz')!r}), dataroot={str(world[0])!r}, cfg=cfg, train=True)
torch.manual_seed(0)
model = build_model(cfg).train()
opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
def step(b):
    out = model(b); loss = sum(model.loss(b, out).values()); opt.zero_grad(); loss.backward(); opt.step()
if mode == "compute":
    w, t = resolve_workers_threads(workers=-1, threads=-1, device_type="cpu",
                                   light_data=tc.data_cache_mib > 0 and not cfg.augment.image_aug)
    torch.set_num_threads(t)
    b = collate([ds[i] for i in range(tc.batch_size)])
    step(b); step(b)
    t0 = time.perf_counter()
    for _ in range({steps}):
        step(b)
    print(json.dumps({{"samples_per_s": {steps} * tc.batch_size / (time.perf_counter() - t0), "threads": t}}))
else:  # torch defaults: no workers, default threads, a shuffled DataLoader
    dl = torch.utils.data.DataLoader(ds, batch_size=tc.batch_size, shuffle=True, collate_fn=collate)
    it = iter(dl)
    step(next(it)); step(next(it))
    t0 = time.perf_counter()
    for _ in range({steps}):
        step(next(it))
    print(json.dumps({{"samples_per_s": {steps} * tc.batch_size / (time.perf_counter() - t0),
                      "threads": torch.get_num_threads()}}))
"""
    out = {}
    for mode in ("compute", "plain"):
        p = subprocess.run([sys.executable, "-c", code.replace("{mode}", mode)], capture_output=True, text=True,
                           check=True, env=dict(os.environ, POLARBEV_PROGRESS="0"))
        out[mode] = json.loads(p.stdout.strip().splitlines()[-1])
    return out


# ------------------------------------------------------------------------------------------------- main
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--checkpoint-minutes", type=float, default=5.0)
    ap.add_argument("--variants", default="tiny-polar,tiny-cartesian")
    ap.add_argument("--train-scenes", type=int, default=40)
    ap.add_argument("--train-seed", type=int, default=TRAIN_SEED,
                    help=f"make-synthetic seed of the training world (default {TRAIN_SEED}; the held-out world is "
                         f"always seed {HELDOUT_SEED})")
    ap.add_argument("--heldout-scenes", type=int, default=8)
    ap.add_argument("--samples-per-scene", type=int, default=20)
    ap.add_argument("--revolve", action="store_true")
    ap.add_argument("--rig", default="nuscenes", help="the worlds' camera rig (make-synthetic --rig: nuscenes, "
                                                      "waymo5, front3 or FILE.json)")
    ap.add_argument("--eval-fov", action="store_true",
                    help="score GT and detections inside each model's grid only (eval --eval-fov grid)")
    ap.add_argument("--throughput", action="store_true")
    ap.add_argument("--train-check", action="store_true")
    ap.add_argument("--steps", type=int, default=None,
                    help="a step budget instead of --minutes: every variant trains this many steps, so a slower "
                         "host cannot cut a schedule")
    ap.add_argument("--checkpoints", type=int, default=4,
                    help="with --steps: checkpoints per run, evenly spaced (each one scored on the held-out world)")
    ap.add_argument("--threads", type=int, default=-1,
                    help="train.threads of every run (-1: the engine's policy); e.g. 1 for two step-budget runs at once")
    ap.add_argument("--combine", type=Path, nargs="+", default=None, metavar="WORK",
                    help="train nothing: one report in --work/report of the rows and curves of these finished --work "
                         "folders (e.g. step-budget runs made side by side, one variant each)")
    args = ap.parse_args()
    if args.steps is not None and args.steps < 1:
        fail(f"--steps {args.steps}: expected a positive number of optimiser steps")
    if args.checkpoints < 1:
        fail(f"--checkpoints {args.checkpoints}: expected a positive count")
    if args.threads == 0 or args.threads < -1:
        fail(f"--threads {args.threads}: expected a positive count, or -1 for the engine's policy")
    if args.train_seed == HELDOUT_SEED:
        fail(f"--train-seed {args.train_seed}: that is the held-out world's seed; expected another")
    for w in args.combine or ():
        if not (w / "report" / "learn_synthetic.json").is_file():
            fail(f"--combine {w}: no report/learn_synthetic.json there (a finished --work folder is expected)")
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    if args.combine:
        combine_reports(args.combine, work / "report")
        return
    train_world = make_world(work, "train_world", seed=args.train_seed, scenes=args.train_scenes, rig=args.rig,
                             samples=args.samples_per_scene)
    held_world = make_world(work, "heldout_world", seed=HELDOUT_SEED, scenes=args.heldout_scenes, rig=args.rig,
                            samples=args.samples_per_scene)
    report = work / "report"
    report.mkdir(exist_ok=True)
    rows, curves = [], {}
    # rows of an earlier invocation are reused for runs that have not changed since (same final step)
    done_file = report / "learn_synthetic.json"
    done = json.loads(done_file.read_text()) if done_file.is_file() else {"rows": [], "curves": {}}
    done_rows = {r["variant"]: r for r in done["rows"]}
    for spec in args.variants.split(","):
        name, preset, overrides = parse_variant(spec)
        t0 = time.perf_counter()
        run = train_variant(work, name, preset, overrides, world=train_world, minutes=args.minutes,
                            checkpoint_minutes=args.checkpoint_minutes, steps=args.steps, checkpoints=args.checkpoints,
                            extra_sets=(f"train.threads={args.threads}",) if args.threads > 0 else ())
        summary = json.loads((run / "summary.json").read_text())
        old = done_rows.get(name)
        if old is not None and old["steps"] == summary["step"] and name in done["curves"]:
            rows.append(old)
            curves[name] = done["curves"][name]
            continue
        metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
        curves[name] = curve(run, held_world, work / "eval" / name, fov=args.eval_fov)
        final = evaluate(run, held_world, work / "eval" / name / "final", fov=args.eval_fov)
        # (the zero-velocity reference is scored on the whole world: not comparable within a field of view)
        final["zero_velocity_vel_err"] = (None if args.eval_fov else
                                          zero_velocity_vel_err(work / "eval" / name / "final", held_world))
        row = {"variant": name, "preset": preset, "overrides": overrides, **final,
               "train_minutes": summary["elapsed_s"] / 60, "steps": summary["step"],
               "train_samples_per_s": summary["samples_per_s"], "data_wait": summary["data_wait"],
               "peak_rss_mib": summary.get("peak_rss_mib"), "peak_worker_rss_mib": summary.get("peak_worker_rss_mib"),
               "step_time_s": sum(m["step_time_s"] for m in metrics[-10:]) / len(metrics[-10:]),
               "wall_minutes": (time.perf_counter() - t0) / 60}
        if args.train_check:
            own = evaluate(run, train_world, work / "eval" / name / "train_check", split="check", fov=args.eval_fov)
            row["train_scenes_mAP"], row["train_scenes_NDS"] = own["mAP"], own["NDS"]
        if args.revolve:
            rev = evaluate(run, held_world, work / "eval" / name / "revolved", revolve=1, fov=args.eval_fov)
            row.update({"revolved_NDS": rev["NDS"], "revolved_mAP": rev["mAP"], "NDS_drop": rev["NDS"] - final["NDS"],
                        "mAP_drop": rev["mAP"] - final["mAP"]})
        if args.throughput:
            tp = throughput(preset, overrides, train_world)
            row.update({"compute_only_samples_per_s": tp["compute"]["samples_per_s"],
                        "plain_loop_samples_per_s": tp["plain"]["samples_per_s"],
                        "plain_loop_threads": tp["plain"]["threads"],
                        "speedup_vs_plain_loop": summary["samples_per_s"] / tp["plain"]["samples_per_s"]})
        rows.append(row)
        (report / "learn_synthetic.json").write_text(json.dumps({"rows": rows, "curves": curves}, indent=2))
    write_report(rows, curves, report, x_axis="step" if args.steps is not None else "minutes")


def combine_reports(works: list[Path], report: Path) -> None:
    """One report of the variants of several finished --work folders, curves against optimiser steps."""
    rows, curves = [], {}
    for w in works:
        part = json.loads((w / "report" / "learn_synthetic.json").read_text())
        clash = sorted(set(curves) & set(part["curves"]))
        if clash:
            fail(f"--combine: variant {clash[0]} is in more than one of the folders")
        rows.extend(part["rows"])
        curves.update(part["curves"])
    report.mkdir(parents=True, exist_ok=True)
    (report / "learn_synthetic.json").write_text(json.dumps({"rows": rows, "curves": curves}, indent=2))
    write_report(rows, curves, report, x_axis="step")


def write_report(rows: list[dict], curves: dict, report: Path, *, x_axis: str = "minutes") -> None:
    """Table (terminal + CSV) and curves against `x_axis` ("minutes" of training, or optimiser "step": the axis
    of step-budget runs, whose minutes depend on what else ran beside them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd
    from rich.console import Console
    from rich.table import Table

    flat = []
    for r in rows:
        f = {k: v for k, v in r.items() if k not in ("AP", "overrides")}
        f.update({f"AP_{c}": v for c, v in r["AP"].items()})
        f["overrides"] = ";".join(r["overrides"])
        flat.append(f)
    df = pd.DataFrame(flat)
    df.to_csv(report / "learn_synthetic.csv", index=False)
    table = Table(title="learn_synthetic: held-out world (seed 22), every sample")
    cols = [c for c in ("variant", "steps", "train_minutes", "NDS", "mAP", "AP_car", "trans_err", "scale_err",
                        "orient_err", "vel_err", "zero_velocity_vel_err", "attr_err", "train_samples_per_s",
                        "inference_samples_per_s", "data_wait", "peak_rss_mib", "compute_only_samples_per_s", "plain_loop_samples_per_s",
                        "speedup_vs_plain_loop", "NDS_drop", "mAP_drop", "train_scenes_mAP") if c in df]
    for c in cols:
        table.add_column(c, justify="right")
    for _, r in df.iterrows():
        table.add_row(*[f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]) for c in cols])
    Console(width=250).print(table)
    print(df[[c for c in df.columns if c.startswith("AP_")] + ["variant"]].to_string(index=False))
    # held-out mAP, and mAVE over the mAVE of the same detections with zero velocity (< 1: velocity learned)
    fig, (ax, av) = plt.subplots(1, 2, figsize=(12, 4.5))
    for name, pts in curves.items():
        xs = [p[x_axis] for p in pts]
        ax.plot(xs, [p["mAP"] for p in pts], marker="o", label=name)
        if all("zero_velocity_mAVE" in p for p in pts):  # curves of earlier versions lack it
            av.plot(xs, [p["mAVE"] / p["zero_velocity_mAVE"] for p in pts], marker="o", label=name)
    ax.set_ylabel("held-out mAP")
    av.set_ylabel("held-out mAVE / zero-velocity mAVE")
    av.axhline(1.0, color="grey", lw=0.8)
    for a in (ax, av):
        a.set_xlabel("optimiser steps" if x_axis == "step" else "training minutes (2 CPU cores)")
        a.grid(True, alpha=0.3)
        if a.get_legend_handles_labels()[0]:  # (no velocity ratio under --eval-fov: no zero-velocity reference)
            a.legend()
    fig.tight_layout()
    fig.savefig(report / "heldout_map_curve.png", dpi=110)


if __name__ == "__main__":
    main()

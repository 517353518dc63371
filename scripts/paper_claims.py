"""The paper's claims at our scale, with error bars: every variant trained on S seeds, mean and range in one table.

    python scripts/paper_claims.py --work /tmp/claims [--steps 2400] [--seeds 2] [--train-scenes 40]

Seed s (0 .. S-1) changes both the training world (`make-synthetic` seed 11 + 100 s) and the training order and
initialisation (`train.seed=s`); the held-out world is the same for all (seed 22, 8 x 20 key frames, every sample
scored with the EMA weights, as scripts/learn_synthetic.py). Every variant trains the same number of optimiser
steps (a step budget: on a shared machine wall-clock budgets are not comparable) with the tiny-cpu recipe.

Claims (paper -> the variants that test it):
- polar vs Cartesian on the same number of cells: `tiny-polar` vs `tiny-cartesian` (mAP, NDS, mATE);
- the revolving test: each of them with the rig turned by one camera slot (the NDS and mAP drops);
- temporal vs single frame: `tiny-temporal-polar` vs `tiny-polar` (mAVE, NDS);
- stereo on / off at equal steps: `tiny-temporal-stereo-polar` vs `tiny-temporal-polar` (mATE);
- the 2D auxiliary targets with the authors' occlusion filter vs without (our default): `tiny-polar` with
  `aux2d.min_visible=1e-6 aux2d.occlusion_stride=1 aux2d.occlusion_keep_farthest=true` vs `tiny-polar` (mAP);
- `distance-breakdown` of the polar and Cartesian models (every seed's checkpoint; CSV + PNG): does polar win
  near the ego, where its grid is denser?
Writes --work/report/{claims.csv, claims.md, claims.json} and --work/report/distance/ (the distance-breakdown
output). Runs already trained in --work are reused, and so are their scores (eval/<run>/row.json).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
# the authors' filter (docs/heads.md: min_visible -> 0+, keep the farthest) on a 2-px raster: at the tiny presets'
# 128 x 352 input that is a 4-px raster at the paper's 256 x 704 (the 1-px painter costs ~5 s per step here)
FILTER = ["aux2d.min_visible=1e-6", "aux2d.occlusion_stride=2", "aux2d.occlusion_keep_farthest=true"]
VARIANTS = {  # name -> (preset, overrides)
    "polar": ("tiny-polar", []),
    "cartesian": ("tiny-cartesian", []),
    "temporal": ("tiny-temporal-polar", []),
    "stereo": ("tiny-temporal-stereo-polar", []),
    "polar+occlusion-filter": ("tiny-polar", FILTER),
}
CLAIMS = (  # (claim, variant a, variant b, metrics; "revolve" rows use the drops)
    ("polar vs Cartesian (same cells)", "polar", "cartesian", ("mAP", "NDS", "trans_err")),
    ("revolving test: drop (revolved - original)", "polar", "cartesian", ("NDS_drop", "mAP_drop")),
    ("temporal vs single frame", "temporal", "polar", ("vel_err", "NDS")),
    ("stereo on vs off (equal steps)", "stereo", "temporal", ("trans_err", "mAP")),
    ("2D targets with the authors' occlusion filter vs without", "polar+occlusion-filter", "polar", ("mAP", "NDS")),
)
LABELS = {"trans_err": "mATE", "vel_err": "mAVE", "NDS_drop": "NDS drop", "mAP_drop": "mAP drop"}


def _learn_synthetic():
    spec = importlib.util.spec_from_file_location("learn_synthetic", HERE / "learn_synthetic.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _stat(values: list[float]) -> dict[str, float]:
    return {"mean": statistics.fmean(values), "min": min(values), "max": max(values), "n": len(values)}


def _fmt(s: dict[str, float]) -> str:
    return f"{s['mean']:.3f} [{s['min']:.3f}, {s['max']:.3f}]"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=2400)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--first-seed", type=int, default=0,
                    help="train seeds first-seed .. seeds-1 only (a second process can take some seeds of a variant; "
                         "the report then has those seeds only, a later run over all of them reuses every run)")
    ap.add_argument("--train-scenes", type=int, default=40)
    ap.add_argument("--heldout-scenes", type=int, default=8)
    ap.add_argument("--samples-per-scene", type=int, default=20)
    ap.add_argument("--variants", default=",".join(VARIANTS), help="a subset of: " + ", ".join(VARIANTS))
    ap.add_argument("--threads", type=int, default=-1)
    args = ap.parse_args(argv)
    ls = _learn_synthetic()
    if args.threads > 0:
        # this process scores the runs with as many threads as each run trains with: beside other runs, a
        # two-thread evaluation on an oversubscribed machine stalls at every op (docs/results.md §1.10)
        import torch

        torch.set_num_threads(args.threads)
    names = [v for v in args.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown or args.steps < 1 or args.seeds < 1 or not 0 <= args.first_seed < args.seeds:
        ls.fail(f"--variants {unknown[0]}: expected one of {', '.join(VARIANTS)}" if unknown else
                "--steps and --seeds: expected positive numbers, and 0 <= --first-seed < --seeds", prog="paper_claims")
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    held = ls.make_world(work, "heldout_world", seed=ls.HELDOUT_SEED, scenes=args.heldout_scenes,
                         samples=args.samples_per_scene)
    rows: list[dict] = []
    runs: dict[str, Path] = {}
    for seed in range(args.first_seed, args.seeds):
        world = ls.make_world(work, f"train_world_s{seed}", seed=ls.TRAIN_SEED + 100 * seed, scenes=args.train_scenes,
                              samples=args.samples_per_scene)
        for name in names:
            preset, overrides = VARIANTS[name]
            tag = f"{name}-s{seed}"
            extra = [f"train.seed={seed}"] + ([f"train.threads={args.threads}"] if args.threads > 0 else [])
            run = ls.train_variant(work, tag, preset, overrides, world=world, minutes=0, checkpoint_minutes=0,
                                   steps=args.steps, checkpoints=1, extra_sets=tuple(extra))
            runs[tag] = run
            out = work / "eval" / tag
            row_file = out / "row.json"  # the scores of this run, kept while the run is (delete both to redo)
            if row_file.is_file() and json.loads(row_file.read_text()).get("step") == \
                    json.loads((run / "summary.json").read_text())["step"]:
                row = json.loads(row_file.read_text())
            else:
                row = {"variant": name, "seed": seed, **ls.evaluate(run, held, out / "final")}
                if name in ("polar", "cartesian"):
                    rev = ls.evaluate(run, held, out / "revolved", revolve=1)
                    row["NDS_drop"], row["mAP_drop"] = rev["NDS"] - row["NDS"], rev["mAP"] - row["mAP"]
                row_file.write_text(json.dumps(row, indent=2) + "\n")
            rows.append(row)
            print(f"{tag}: NDS {row['NDS']:.3f} mAP {row['mAP']:.3f} mATE {row['trans_err']:.3f} "
                  f"mAVE {row['vel_err']:.3f}", flush=True)
    report = work / "report"
    report.mkdir(exist_ok=True)
    stats = {}
    for name in names:
        mine = [r for r in rows if r["variant"] == name]
        keys = [k for k in ("NDS", "mAP", "trans_err", "vel_err", "NDS_drop", "mAP_drop") if k in mine[0]]
        stats[name] = {k: _stat([r[k] for r in mine]) for k in keys}
    lines = [f"# The paper's claims at our scale: {args.steps} steps, {args.seeds} seed(s) each "
             f"(mean [min, max])", "", "| claim | metric | A | A | B | B |", "|---|---|---|---|---|---|"]
    csv = ["claim,metric,a,a_mean,a_min,a_max,b,b_mean,b_min,b_max"]
    for claim, a, b, metrics in CLAIMS:
        if a not in stats or b not in stats:
            continue
        for m in metrics:
            if m in stats[a] and m in stats[b]:
                sa, sb = stats[a][m], stats[b][m]
                lines.append(f"| {claim} | {LABELS.get(m, m)} | {a} | {_fmt(sa)} | {b} | {_fmt(sb)} |")
                csv.append(f"{claim},{LABELS.get(m, m)},{a},{sa['mean']},{sa['min']},{sa['max']},"
                           f"{b},{sb['mean']},{sb['min']},{sb['max']}")
    (report / "claims.md").write_text("\n".join(lines) + "\n")
    (report / "claims.csv").write_text("\n".join(csv) + "\n")
    (report / "claims.json").write_text(json.dumps({"rows": rows, "stats": stats, "steps": args.steps,
                                                    "seeds": args.seeds}, indent=2) + "\n")
    print("\n".join(lines))
    polar_cart = [t for t in runs if t.startswith(("polar-s", "cartesian-s"))]
    if polar_cart:
        root, infos, split_file = held
        ls.polarbev("distance-breakdown", *[a for t in polar_cart for a in ("--checkpoint", f"{t}={runs[t]}")],
                    "--infos", str(infos), "--dataroot", str(root), "--split", "all", "--split-file", str(split_file),
                    "--bins", "0,10,20,30,40,50", "--out", str(report / "distance"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

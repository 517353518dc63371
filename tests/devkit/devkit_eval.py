"""Oracle: run the official nuscenes-devkit 1.2.0 `DetectionEval` (runs in the devkit environment only).

One evaluation:
    python devkit_eval.py --dataroot D --version V --results R.json --eval-set NAME --out DIR
                          [--split-file F] [--config CFG.json]
Several on one dataroot (the tables are loaded once):
    python devkit_eval.py --dataroot D --version V --jobs JOBS.json
    JOBS.json = [{"results": R, "eval_set": NAME, "out": DIR, "split_file": F|null, "config": CFG|null}, ...]

Each evaluation writes DIR/metrics_summary.json exactly as the devkit does (no plots) and prints one JSON
line {"ok": true, "seconds": ..., "load_seconds": ...} or {"ok": false, "error": "..."} when the devkit raises
(tests compare which inputs the devkit refuses). `split_file` makes the devkit's custom-split path read F
instead of <dataroot>/<version>/splits.json (the devkit's own tests mock the same function).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import time


def run_job(nusc, job: dict, load_seconds: float) -> dict:
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.data_classes import DetectionConfig
    from nuscenes.eval.detection.evaluate import DetectionEval
    import nuscenes.utils.splits as splits

    t0 = time.time()
    split_file = job.get("split_file")
    original = splits._get_custom_splits_file_path
    if split_file:
        path = os.path.abspath(split_file)
        splits._get_custom_splits_file_path = lambda nusc: path  # noqa: E731
    try:
        if job.get("config"):
            with open(job["config"]) as f:
                cfg = DetectionConfig.deserialize(json.load(f))
        else:
            cfg = config_factory("detection_cvpr_2019")
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            ev = DetectionEval(nusc, config=cfg, result_path=job["results"], eval_set=job["eval_set"],
                               output_dir=job["out"], verbose=False)
            ev.main(plot_examples=0, render_curves=False)
    except Exception as exc:  # the oracle reports refusals instead of crashing
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
    finally:
        splits._get_custom_splits_file_path = original
    return {"ok": True, "seconds": time.time() - t0 + load_seconds, "load_seconds": load_seconds}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", required=True)
    ap.add_argument("--jobs", default=None)
    ap.add_argument("--results")
    ap.add_argument("--eval-set")
    ap.add_argument("--out")
    ap.add_argument("--split-file", default=None)
    ap.add_argument("--config", default=None)
    args = ap.parse_args()

    t0 = time.time()
    from nuscenes import NuScenes

    if args.jobs:
        with open(args.jobs) as f:
            jobs = json.load(f)
    else:
        jobs = [{"results": args.results, "eval_set": args.eval_set, "out": args.out,
                 "split_file": args.split_file, "config": args.config}]
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    except Exception as exc:
        for _ in jobs:
            print(json.dumps({"ok": False, "error": f"{type(exc).__name__}: {exc}"}))
        return 0
    load_seconds = time.time() - t0
    for job in jobs:
        print(json.dumps(run_job(nusc, job, load_seconds)), flush=True)
        load_seconds = 0.0
    return 0


if __name__ == "__main__":
    sys.exit(main())

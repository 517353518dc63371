"""`polarbev demo`: generate a training world -> a time-bounded, self-evaluating run -> eval of the held-out
data_samples frames -> a picture, everything under --out (here with a small world and a short budget; the
10-minute learning result is measured by the README command itself, docs/results.md)."""

from __future__ import annotations

import json
from pathlib import Path

from polarbevdet.demo import run_demo
from polarbevdet.engine.budget import PROBE_STEPS


def test_demo_runs_the_main_job_within_its_minutes(tmp_path):
    minutes = 0.3
    doc = run_demo(out=tmp_path / "demo", minutes=minutes, report=False,
                   world={"scenes": 2, "samples_per_scene": 6, "resolution": (320, 180)})
    out = Path(doc["out"])
    summary = json.loads((out / "demo_summary.json").read_text())
    assert summary["steps"] == doc["steps"] >= 1 and summary["heldout"]["split"] == "heldout"
    assert summary["heldout"]["samples"] == 18  # every data_samples frame is held out (never trained on)
    assert summary["world"]["samples"] == 12 and summary["world"]["seed"] != 0  # data_samples is seed 0
    assert 0.0 <= summary["NDS"] <= 1.0 and 0.0 <= summary["mAP"] <= 1.0
    # the schedule was sized by the timing run: the run ends when its schedule does, inside the minutes (or is
    # stopped at them on a machine that slows down)
    run = json.loads((out / "run" / "summary.json").read_text())
    assert run["total_steps"] >= PROBE_STEPS and run["stopped"] in ("completed", "max_minutes")
    assert run["elapsed_s"] <= minutes * 60 + 30
    records = [json.loads(x) for x in (out / "run" / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in records if "eval/NDS" in r]
    assert evals and evals[-1]["step"] == run["step"]  # evaluated during training, the last step included
    assert (out / "eval" / "metrics_summary.json").is_file() and (out / "eval" / "results_nusc.json").is_file()
    assert (out / "heldout_frame.png").stat().st_size > 10_000 and (out / "run" / "curves.png").is_file()
    assert (out / "run" / "best.pt").is_file()
    assert not (out / "world").exists() and not list(tmp_path.glob(".*.probe.tmp"))  # nothing else left behind

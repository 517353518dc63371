"""scripts/gpu_check.py in its reduced CPU form (tiny presets, few steps): it runs and writes the full report, so
the GPU check never rots between the sessions that have a GPU."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from conftest import REPO


def test_gpu_check_runs_on_the_cpu_and_reports_every_section(tmp_path):
    out = tmp_path / "gc"
    p = subprocess.run([sys.executable, str(REPO / "scripts" / "gpu_check.py"), "--out", str(out), "--device", "cpu"],
                       cwd=REPO, capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, POLARBEV_PROGRESS="0"))
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    doc = json.loads((out / "gpu_check.json").read_text())
    assert doc["mode"].startswith("quick") and doc["environment"]["torch"]
    rows = doc["train_step"]
    assert {(r["preset"], r["batch"], r["precision"]) for r in rows} == {
        (preset, b, prec) for preset in ("tiny-temporal-stereo-polar", "tiny-polar") for b in (2, 1)
        for prec in ("fp32", "bf16", "fp16")}
    for r in rows:
        if r["precision"] == "fp16":
            assert r["status"].startswith("n/a")  # fp16 needs CUDA
        else:
            assert r["status"] == "ok" and r["finite"] and r["step_ms"] > 0
    for r in doc["latency"]:
        stages = ("image encoder + neck", "depth net (+ stereo)", "view transform (pooling)", "BEV encoder", "head",
                  "decoding + NMS")
        assert all(r[s] > 0 for s in stages) and r["network"] >= sum(r[s] for s in stages[:-1]) * 0.99
        assert r["fps"] > 0
    temporal = next(r for r in doc["latency"] if r["preset"] == "tiny-temporal-stereo-polar")
    assert temporal["temporal fusion"] > 0
    assert doc["pooling"]["fast_ms"] > 0 and doc["pooling"]["naive_ms"] > 0
    learn = doc["learning"]
    assert learn["steps"] == 10 and learn["finite"] and learn["falling"]
    assert "skipped" in doc["ddp"]
    md = (out / "gpu_check.md").read_text()
    assert "## Training step" in md and "## Inference latency" in md and "decoding + NMS" in md

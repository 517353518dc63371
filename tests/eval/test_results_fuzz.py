"""Fuzz `polarbev eval` with mutations of a real results file (issue 12, "Results and JSON input").

The base file: noisy predictions (misses, duplicates, false positives, `num_pts` / `ego_translation` on some boxes)
for the 81 samples of the real mini_val GT fixture, run through the real CLI (`polarbevdet_cli.main.main`, in
process). For every mutation exactly one of:
- exit 2, exactly one line on stderr, naming the place (and what was expected), nothing written;
- still valid: exit 0 and a metrics_summary.json identical to nuscenes-devkit 1.2.0's (one devkit run for all).
The catalogue (`tests/helpers/results_mutations.py`) covers repeated keys at every level, nesting, malformed
text, a wrong type for every field and vector element, lengths, non-finite and overflowing numbers, value rules,
token rules, and valid edits (unknown fields, NaN velocity, integers, escapes, whitespace, key order, extremes
that stay finite). The slow sweep adds random single-value replacements, judged by the property alone.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from metric_cases import compare_summaries, gt_boxes, make_results
from results_mutations import Catalogue, random_mutations
from polarbevdet.eval import results_fast
from polarbevdet.utils import strict_json
from polarbevdet_cli.main import main
from test_metric_devkit import run_devkit

VERSION, SPLIT = "v1.0-mini", "mini_val"


@pytest.fixture(scope="module")
def base(realgt_minival) -> dict:
    from polarbevdet.data.nuscenes.tables import NuScenesTables
    from polarbevdet.eval.split import select_split

    tokens = list(select_split(NuScenesTables(realgt_minival, VERSION), SPLIT).sample_tokens)
    gt, ego = gt_boxes(realgt_minival, VERSION, tokens)
    doc = make_results("noisy", gt, ego, seed=21, fp_per_sample=8)
    for boxes in doc["results"].values():  # finite velocities: the base file takes the typed fast path
        for b in boxes:
            b["velocity"] = [0.0 if math.isnan(v) else v for v in b["velocity"]]
    return json.loads(json.dumps(doc))  # no list shared between boxes (near-duplicates share them)


def run_cli(root: Path, path: Path, out: Path, capsys) -> tuple[int, list[str]]:
    capsys.readouterr()
    rc = main(["eval", "--results", str(path), "--dataroot", str(root), "--version", VERSION, "--split", SPLIT,
               "--out", str(out)])
    err = capsys.readouterr().err
    return rc, [ln for ln in err.splitlines() if ln.strip()]


def test_base_file_is_valid_and_takes_the_typed_path(base):
    data = json.dumps(base).encode()
    doc = results_fast.decode_typed(data)
    assert doc is not None
    meta_pairs, _ = strict_json.measure(doc.meta, source="x")
    assert strict_json.count_colons(data) == 2 + meta_pairs + results_fast.typed_pairs(doc.results)
    n = sum(map(len, base["results"].values()))
    assert len(base["results"]) == 81 and n > 3000
    assert sum("num_pts" in b for v in base["results"].values() for b in v) > 20


def test_every_listed_fault_is_one_line_naming_its_place(base, realgt_minival, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("POLARBEV_EVAL_FORK", "0")  # in-process: forking the test runner costs more than parsing
    faults = [m for m in Catalogue(base, seed=3).listed() if m.needles is not None]
    problems = []
    for k, m in enumerate(faults):
        path, out = tmp_path / f"m{k}.json", tmp_path / f"out{k}"
        path.write_bytes(m.data)
        rc, lines = run_cli(realgt_minival, path, out, capsys)
        ok = rc == 2 and len(lines) == 1 and lines[0].startswith("error: ") and all(n in lines[0] for n in m.needles)
        if not ok or out.exists():
            problems.append(f"{m.name}: exit {rc}, {lines[:3]}, expected {m.needles}")
    assert problems == [], "\n".join(problems)
    assert len(faults) >= 120  # every kind of fault at every level (see the helper)


@pytest.mark.devkit
def test_still_valid_mutations_match_the_devkit(base, realgt_minival, devkit_python, tmp_path, capsys):
    valid = [m for m in Catalogue(base, seed=3).listed() if m.needles is None]
    jobs, ours = [], []
    for k, m in enumerate(valid):
        path, out = tmp_path / f"v{k}.json", tmp_path / f"ours{k}"
        path.write_bytes(m.data)
        rc, lines = run_cli(realgt_minival, path, out, capsys)
        assert rc == 0 and not [ln for ln in lines if ln.startswith("error")], (m.name, lines)
        ours.append(json.loads((out / "metrics_summary.json").read_text()))
        jobs.append({"results": str(path), "eval_set": SPLIT, "out": str(tmp_path / f"dk{k}"), "split_file": None,
                     "config": None})
    theirs = run_devkit(devkit_python, realgt_minival, VERSION, jobs, tmp_path)
    for m, a, b in zip(valid, ours, theirs):
        assert compare_summaries(a, b) == [], m.name
        assert b["mean_ap"] > 0.05, m.name
    assert len(valid) == 3


@pytest.mark.slow
@pytest.mark.devkit
def test_random_single_value_mutations(base, realgt_minival, devkit_python, tmp_path, capsys):
    """300 random replacements of a field or vector element of a random box: each is refused in one line naming
    its place, or accepted with the devkit's report (up to 40 of the accepted ones compared, one devkit run)."""
    accepted = []
    problems = []
    for k, (name, data, place) in enumerate(random_mutations(base, seed=5, n=300)):
        path, out = tmp_path / f"r{k}.json", tmp_path / f"ours{k}"
        path.write_bytes(data)
        rc, lines = run_cli(realgt_minival, path, out, capsys)
        if rc == 2:
            if not (len(lines) == 1 and lines[0].startswith(f"error: {place}")):
                problems.append(f"{name}: {lines[:3]}")
        elif rc == 0 and len(accepted) < 40:
            accepted.append((name, path, json.loads((out / "metrics_summary.json").read_text())))
        elif rc != 0:
            problems.append(f"{name}: exit {rc} {lines[:3]}")
    assert problems == []
    jobs = [{"results": str(p), "eval_set": SPLIT, "out": str(tmp_path / f"dk{k}"), "split_file": None,
             "config": None} for k, (_, p, _) in enumerate(accepted)]
    theirs = run_devkit(devkit_python, realgt_minival, VERSION, jobs, tmp_path)
    for (name, _, ours), dk in zip(accepted, theirs):
        assert compare_summaries(ours, dk) == [], name
    assert 10 <= len(accepted) <= 40

"""Our metric against the official nuscenes-devkit 1.2.0, number for number (the whole metrics_summary.json
tree except eval_time, within 1e-9), on real GT (the mini_val fixture, real-a, real-b) and synthetic dataroots.

The devkit runs once per dataroot in its own environment (tests/devkit/devkit_eval.py, all cases as jobs);
ours runs in-process, and one case through the `polarbev eval` CLI in a subprocess.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import DEVKIT_SCRIPTS

from metric_cases import compare_summaries, gt_boxes, make_results, reorder, split_samples, write_results
from polarbevdet.eval.evaluate import evaluate_results

pytestmark = pytest.mark.devkit
DEVKIT_SCRIPT = DEVKIT_SCRIPTS / "devkit_eval.py"
from conftest import REPO  # noqa: E402


def run_devkit(python: str, dataroot: Path, version: str, jobs: list[dict], work: Path) -> list[dict]:
    jobs_file = work / "jobs.json"
    jobs_file.write_text(json.dumps(jobs))
    proc = subprocess.run([python, str(DEVKIT_SCRIPT), "--dataroot", str(dataroot), "--version", version,
                           "--jobs", str(jobs_file)], capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    status = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(status) == len(jobs), proc.stdout[-2000:] + proc.stderr[-2000:]
    out = []
    for job, st in zip(jobs, status):
        assert st["ok"], f"devkit refused {job}: {st['error']}"
        out.append(json.loads((Path(job["out"]) / "metrics_summary.json").read_text()))
    return out


def build_runs(python: str, dataroot: Path, version: str, specs: list[tuple], work: Path) -> dict:
    """specs: (case_id, eval_set, split_file | None, results dict). Returns case_id -> (ours, devkit)."""
    jobs, ids = [], []
    for case_id, eval_set, split_file, sub in specs:
        res = write_results(work / f"{case_id}.json", sub)
        jobs.append({"results": str(res), "eval_set": eval_set, "out": str(work / f"dk_{case_id}"),
                     "split_file": str(split_file) if split_file else None, "config": None})
        ids.append(case_id)
    theirs = run_devkit(python, dataroot, version, jobs, work)
    runs = {}
    for (case_id, eval_set, split_file, _), job, dk in zip(specs, jobs, theirs):
        ours = evaluate_results(job["results"], dataroot=dataroot, version=version, split=eval_set,
                                split_file=split_file)
        runs[case_id] = (ours.summary, dk)
    return runs


def _split_file(work: Path, name: str, scenes: list[str]) -> Path:
    p = work / f"split_{name}.json"
    p.write_text(json.dumps({name: scenes}))
    return p


# -- real mini_val GT ---------------------------------------------------------------------------------------
REALGT_CASES = ["mini_val-copied", "mini_val-noisy", "mini_val-tied", "mini_val-tied_reordered",
                "real_minival-tied_reordered"]


@pytest.fixture(scope="module")
def realgt_runs(realgt_minival, devkit_python, tmp_path_factory):
    work = tmp_path_factory.mktemp("realgt")
    version = "v1.0-mini"
    from polarbevdet.data.nuscenes.tables import NuScenesTables
    from polarbevdet.eval.split import select_split

    tables = NuScenesTables(realgt_minival, version)
    mv = list(select_split(tables, "mini_val").sample_tokens)
    gt, ego = gt_boxes(realgt_minival, version, mv)
    noisy = make_results("noisy", gt, ego, seed=1, fp_per_sample=10)
    tied = make_results("tied", gt, ego, seed=2, fp_per_sample=5)
    specs = [
        ("mini_val-copied", "mini_val", None, make_results("copied", gt, ego, seed=0)),
        ("mini_val-noisy", "mini_val", None, noisy),
        ("mini_val-tied", "mini_val", None, tied),
        ("mini_val-tied_reordered", "mini_val", None, reorder(tied)),
        ("real_minival-tied_reordered", "real_minival", None, reorder(tied)),
    ]
    return build_runs(devkit_python, realgt_minival, version, specs, work)


@pytest.mark.parametrize("case_id", REALGT_CASES)
def test_realgt_minival_matches_devkit(realgt_runs, case_id):
    ours, theirs = realgt_runs[case_id]
    assert compare_summaries(ours, theirs) == []
    assert theirs["mean_ap"] > 0.05  # the case scores something (a test that cannot fail is a defect)


def test_realgt_tie_cases_are_order_sensitive(realgt_runs):
    """The tie cases only test something if the devkit's numbers depend on the order (both paths)."""
    tied = realgt_runs["mini_val-tied"][1]
    reord_predefined = realgt_runs["mini_val-tied_reordered"][1]
    reord_custom = realgt_runs["real_minival-tied_reordered"][1]
    assert compare_summaries(tied, reord_predefined)  # key + list order matter on the predefined path
    assert compare_summaries(reord_predefined, reord_custom)  # the custom path ignores the key order


def test_realgt_copied_gt_is_not_perfect(realgt_runs):
    """Copies of zero-point GT become false positives (spec §10.2); TP errors of copies are 0."""
    ours, _ = realgt_runs["mini_val-copied"]
    assert 0.3 < ours["mean_ap"] < 0.7  # 3 of the 10 classes have no GT in mini_val
    assert ours["label_aps"]["car"]["0.5"] < 1.0
    assert ours["label_tp_errors"]["car"]["trans_err"] == 0.0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [11, 12, 13])
def test_realgt_dense_and_noisy_sweep(realgt_minival, devkit_python, tmp_path, seed):
    """500 boxes on every mini_val sample, and more noisy seeds, on both split paths."""
    version = "v1.0-mini"
    from polarbevdet.data.nuscenes.tables import NuScenesTables
    from polarbevdet.eval.split import select_split

    mv = list(select_split(NuScenesTables(realgt_minival, version), "mini_val").sample_tokens)
    gt, ego = gt_boxes(realgt_minival, version, mv)
    specs = [(f"dense{seed}", "mini_val", None, make_results("dense", gt, ego, seed=seed)),
             (f"noisy{seed}", "real_minival", None, make_results("noisy", gt, ego, seed=seed, fp_per_sample=40))]
    for case_id, (ours, theirs) in build_runs(devkit_python, realgt_minival, version, specs, tmp_path).items():
        assert compare_summaries(ours, theirs) == [], case_id


# -- real-a (v1.0-mini, scene-0061) and real-b (v1.0-trainval, scene-0003) ----------------------------------
def test_real_a_matches_devkit(real_a, devkit_python, tmp_path):
    version = "v1.0-mini"
    tokens = split_samples(real_a, version)
    gt, ego = gt_boxes(real_a, version, tokens)
    sf = _split_file(tmp_path, "one", ["scene-0061"])
    specs = [("dense", "mini_train", None, make_results("dense", gt, ego, seed=4)),
             ("copied", "one", sf, make_results("copied", gt, ego, seed=5, score=0.9))]
    runs = build_runs(devkit_python, real_a, version, specs, tmp_path)
    for case_id, (ours, theirs) in runs.items():
        assert compare_summaries(ours, theirs) == [], case_id
    assert sum(len(v) for v in specs[0][3]["results"].values()) == 500
    # README: copied GT (score 0.9, attribute = GT attribute) gives mAP 0.4943 with the 0-point copies
    assert abs(runs["copied"][0]["mean_ap"] - 0.4943) < 1e-4


def test_real_b_matches_devkit_and_cli_writes_the_devkit_file(real_b, devkit_python, tmp_path):
    version = "v1.0-trainval"
    tokens = split_samples(real_b, version)
    gt, ego = gt_boxes(real_b, version, tokens)
    specs = [("noisy", "val", None, make_results("noisy", gt, ego, seed=6, fp_per_sample=60)),
             ("tied", "val", None, make_results("tied", gt, ego, seed=7, fp_per_sample=60))]
    for case_id, (ours, theirs) in build_runs(devkit_python, real_b, version, specs, tmp_path).items():
        assert compare_summaries(ours, theirs) == [], case_id
        assert theirs["mean_ap"] > 0.05
    # the CLI end to end: the file it writes is the devkit's file
    out = tmp_path / "cli"
    env = dict(os.environ, POLARBEV_PROGRESS="0")
    proc = subprocess.run([sys.executable, "-m", "polarbevdet_cli.main", "eval", "--results", str(tmp_path / "noisy.json"),
                           "--dataroot", str(real_b), "--version", version, "--split", "val", "--out", str(out)],
                          capture_output=True, text=True, env=env, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    text = (out / "metrics_summary.json").read_text()
    dk_text = (tmp_path / "dk_noisy" / "metrics_summary.json").read_text()
    assert compare_summaries(json.loads(text), json.loads(dk_text)) == []
    strip = lambda t: [ln for ln in t.splitlines() if '"eval_time"' not in ln]  # noqa: E731
    assert len(strip(text)) == len(strip(dk_text))  # same layout: json.dump(indent=2), NaN literals
    assert "NaN" in text and "NaN" in dk_text


# -- hand-made edge cases (tests/metric_tables.py dataroot) -----------------------------------------------------
def test_micro_edge_cases_match_devkit(devkit_python, tmp_path):
    """Racks (rotated, on the face), class-range and threshold boundaries, zero points, pi flips, NaN
    velocities, ties, wrong-class attributes — the devkit and we agree on all of them."""
    import math

    from metric_tables import Ann, Frame, Scene, write_dataroot, yaw_quat

    V = "v1.0-micro"
    ego = (100.0, 200.0, 0.5)
    rack_rot = yaw_quat(math.pi / 4)

    def frame(k):
        dx = 0.5 * k
        return Frame(ego=(ego[0] + dx, ego[1], ego[2]), boxes=[
            Ann("static_object.bicycle_rack", (110.0, 200.0, 1.0), size=(2.0, 6.0, 2.0), rotation=rack_rot),
            Ann("vehicle.bicycle", (111.5, 201.5, 1.0), size=(0.6, 1.8, 1.2), attribute="cycle.without_rider"),
            Ann("vehicle.bicycle", (112.5, 200.0, 1.0), size=(0.6, 1.8, 1.2), attribute="cycle.with_rider"),
            Ann("static_object.bicycle_rack", (130.0, 200.0, 1.0), size=(2.0, 4.0, 2.0)),
            Ann("vehicle.motorcycle", (132.0, 200.0, 1.0), size=(0.8, 2.0, 1.4), attribute="cycle.with_rider"),
            Ann("vehicle.car", (ego[0] + dx + 30.0, ego[1] + 40.0, 1.0), instance="edge"),  # exactly 50 m
            Ann("vehicle.car", (120.0 + dx, 190.0, 1.0), rotation=yaw_quat(0.3 + 0.1 * k), instance="mv",
                attribute="vehicle.moving"),
            Ann("vehicle.car", (90.0, 215.0, 1.0), num_lidar_pts=0, num_radar_pts=0),
            Ann("movable_object.barrier", (95.0, 190.0, 1.0), size=(2.5, 0.5, 1.0), rotation=yaw_quat(1.0)),
            Ann("human.pedestrian.adult", (100.0 + dx, 230.0, 1.0), size=(0.6, 0.6, 1.7), instance="p",
                attribute="pedestrian.moving"),
            Ann("movable_object.trafficcone", (104.0, 204.0, 0.5), size=(0.4, 0.4, 1.0)),
        ])

    frames = [frame(k) for k in range(4)]
    info = write_dataroot(tmp_path / "root", V, [Scene("scene-m", frames)], splits={"m": ["scene-m"]})

    def p(tok, xyz, name, score, size=(2.0, 4.0, 1.5), rot=(1.0, 0.0, 0.0, 0.0), vel=(0.0, 0.0), attr=""):
        return {"sample_token": tok, "translation": list(xyz), "size": list(size), "rotation": list(rot),
                "velocity": list(vel), "detection_name": name, "attribute_name": attr, "detection_score": score}

    res = {}
    for k, tok in enumerate(info["samples"]):
        dx = 0.5 * k
        res[tok] = [
            p(tok, (111.5, 201.5, 1.0), "bicycle", 0.9, (0.6, 1.8, 1.2)),
            p(tok, (112.5 + 0.1 * k, 200.0, 1.0), "bicycle", 0.5, (0.6, 1.8, 1.2), attr="vehicle.parked"),
            p(tok, (132.0, 200.0, 1.0), "motorcycle", 0.7, (0.8, 2.0, 1.4)),
            p(tok, (ego[0] + dx + 30.0, ego[1] + 40.0, 1.0), "car", 0.6),
            p(tok, (120.0 + dx + [0.5, 1.0, 2.0, 4.0][k], 190.0, 1.0), "car", 0.5,
              rot=yaw_quat(0.3 + 0.1 * k + math.pi), vel=(1.0, float("nan")), attr="vehicle.moving"),
            p(tok, (90.0, 215.0, 1.0), "car", 0.8),
            p(tok, (95.3, 190.0, 1.0), "barrier", 0.5, (2.5, 0.5, 1.0), rot=yaw_quat(1.0 + math.pi)),
            p(tok, (100.0 + dx, 230.4, 1.0), "pedestrian", 0.5, (0.6, 0.6, 1.7), vel=(1.0, 0.0)),
            p(tok, (100.0 + dx, 229.9, 1.0), "pedestrian", 0.5, (0.6, 0.6, 1.7), attr="pedestrian.standing"),
            p(tok, (104.2, 204.0, 0.5), "traffic_cone", 0.3, (0.4, 0.4, 1.0)),
        ]
    sub = {"meta": {"use_camera": True}, "results": res}
    specs = [("micro", "m", None, sub), ("micro_reordered", "m", None, reorder(sub))]
    for case_id, (ours, theirs) in build_runs(devkit_python, tmp_path / "root", V, specs, tmp_path).items():
        assert compare_summaries(ours, theirs) == [], case_id
        assert theirs["mean_ap"] > 0.05


# -- synthetic dataroots (polarbevdet.synthetic, tables only) -----------------------------------------------
SYNTH_CASES = ["synth_val-noisy", "synth_val-tied", "synth_val-tied_reordered", "synth_val-sparse", "all-copied",
               "all-dense"]


@pytest.fixture(scope="module")
def synth_runs(devkit_python, tmp_path_factory):
    from polarbevdet.synthetic import SyntheticConfig, make_synthetic

    work = tmp_path_factory.mktemp("synth")
    root = work / "root"
    version = "v1.0-synth"
    make_synthetic(root, SyntheticConfig(seed=3, scenes=4, samples_per_scene=8, objects_per_scene=50,
                                         tables_only=True, version=version))
    from polarbevdet.data.nuscenes.tables import NuScenesTables
    from polarbevdet.eval.split import select_split

    tables = NuScenesTables(root, version)
    scenes = [s["name"] for s in tables.table("scene")]
    sf = _split_file(work, "all", scenes)
    val_tokens = list(select_split(tables, "synth_val").sample_tokens)
    all_tokens = list(select_split(tables, "all", split_file=sf).sample_tokens)
    gv, ev = gt_boxes(root, version, val_tokens)
    ga, ea = gt_boxes(root, version, all_tokens)
    tied = make_results("tied", gv, ev, seed=32, fp_per_sample=20)
    specs = [
        ("synth_val-noisy", "synth_val", None, make_results("noisy", gv, ev, seed=31, fp_per_sample=20)),
        ("synth_val-tied", "synth_val", None, tied),
        ("synth_val-tied_reordered", "synth_val", None, reorder(tied)),
        # results for every sample, evaluated on synth_val: the custom path ignores the others
        ("synth_val-sparse", "synth_val", None, make_results("sparse", ga, ea, seed=33, fp_per_sample=20)),
        ("all-copied", "all", sf, make_results("copied", ga, ea, seed=34)),
        ("all-dense", "all", sf, make_results("dense", ga, ea, seed=35)),
    ]
    runs = build_runs(devkit_python, root, version, specs, work)
    runs["_n"] = (len(val_tokens), len(all_tokens), sum(len(v) for v in ga.values()))
    return runs


@pytest.mark.parametrize("case_id", SYNTH_CASES)
def test_synthetic_matches_devkit(synth_runs, case_id):
    ours, theirs = synth_runs[case_id]
    assert compare_summaries(ours, theirs) == []
    assert theirs["mean_ap"] > 0.01  # the case scores something (sparse: few classes and samples left)


def test_synthetic_cases_are_meaningful(synth_runs):
    n_val, n_all, n_gt = synth_runs["_n"]
    assert 0 < n_val < n_all and n_gt > 10 * n_all  # several classes and boxes per sample
    assert compare_summaries(synth_runs["synth_val-tied"][1], synth_runs["synth_val-tied_reordered"][1])
    assert synth_runs["all-copied"][1]["mean_ap"] > synth_runs["synth_val-sparse"][1]["mean_ap"]

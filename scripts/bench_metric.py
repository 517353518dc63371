"""Benchmark: `polarbev eval --results` vs the official nuscenes-devkit 1.2.0 `DetectionEval`, whole process each.

    .venv/bin/python scripts/bench_metric.py [--work DIR] [--scenes 150] [--min-preds 300] [--max-preds 500]
                                             [--skip-val] [--skip-realgt] [--devkit-python PY]

Cases (each evaluated by both, in a fresh process per run, loading included; peak memory = ru_maxrss of
that process):
1. **realgt** — the 81-sample real mini_val GT fixture (`../shared/fixtures/nuscenes-realgt-minival`,
   predefined split `mini_val`) with exactly 500 predictions per sample (noisy GT + false positives).
   Start-up and JSON parsing dominate here (target >= 15x).
2. **val** — a val-sized tables-only dataroot written by this script: the 150 scene names of the official
   `val` split, 40 key frames each (6019 samples, as nuScenes val), version `v1.0-trainval`, so the
   predefined split `val` runs exactly as for a real submission. GT: ~35-40 boxes per sample of the 10
   classes in nuScenes-like proportions plus non-detection categories and bicycle racks, on instance
   tracks (prev/next, moving and parked objects, so GT velocities are defined), lidar/radar point counts
   falling with distance (some 0). Predictions: 300-500 per sample (noisy GT with misses, π flips, wrong
   attributes, near-duplicates, low-score false positives). Target >= 20x.

Our command runs with a bytecode cache (PYTHONPYCACHEPREFIX under --work, filled by one untimed run), as an
installed package has one; the devkit's environment has its compiled .pyc files.

Prints per case both times, the ratio, both peak memories and the largest difference of any number in
metrics_summary.json (eval_time excluded); the LAST line is `speedup_vs_devkit=X.X max_abs_diff=Y` of the
val-sized case (or of realgt with --skip-val).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
REALGT = Path(os.environ.get("POLARBEV_SHARED", REPO.parent / "shared")) / "fixtures" / "nuscenes-realgt-minival"
DEVKIT_SCRIPT = REPO / "tests" / "devkit" / "devkit_eval.py"
CLASS_MIX = [  # category, share of GT, size (w, l, h), speed when moving (m/s), attributes (moving, static)
    ("vehicle.car", 0.43, (1.95, 4.6, 1.7), 6.0, ("vehicle.moving", "vehicle.parked")),
    ("vehicle.truck", 0.08, (2.5, 7.0, 2.9), 5.0, ("vehicle.moving", "vehicle.stopped")),
    ("vehicle.bus.rigid", 0.015, (2.9, 11.0, 3.5), 5.0, ("vehicle.moving", "vehicle.stopped")),
    ("vehicle.trailer", 0.02, (2.9, 12.0, 3.9), 3.0, ("vehicle.moving", "vehicle.parked")),
    ("vehicle.construction", 0.014, (2.8, 6.4, 3.2), 1.0, ("vehicle.moving", "vehicle.parked")),
    ("human.pedestrian.adult", 0.17, (0.67, 0.73, 1.77), 1.3, ("pedestrian.moving", "pedestrian.standing")),
    ("human.pedestrian.child", 0.01, (0.5, 0.5, 1.3), 1.0, ("pedestrian.moving", "pedestrian.standing")),
    ("vehicle.motorcycle", 0.011, (0.8, 2.1, 1.5), 5.0, ("cycle.with_rider", "cycle.without_rider")),
    ("vehicle.bicycle", 0.01, (0.6, 1.7, 1.3), 3.0, ("cycle.with_rider", "cycle.without_rider")),
    ("movable_object.trafficcone", 0.09, (0.4, 0.4, 1.0), 0.0, ("", "")),
    ("movable_object.barrier", 0.13, (2.5, 0.5, 1.0), 0.0, ("", "")),
    ("movable_object.pushable_pullable", 0.01, (0.6, 0.8, 1.0), 0.0, ("", "")),
    ("movable_object.debris", 0.005, (0.5, 0.5, 0.3), 0.0, ("", "")),
    ("static_object.bicycle_rack", 0.005, (2.0, 6.0, 1.2), 0.0, ("", "")),
]
DET_NAME = {"vehicle.car": "car", "vehicle.truck": "truck", "vehicle.bus.rigid": "bus", "vehicle.trailer": "trailer",
            "vehicle.construction": "construction_vehicle", "human.pedestrian.adult": "pedestrian",
            "human.pedestrian.child": "pedestrian", "vehicle.motorcycle": "motorcycle", "vehicle.bicycle": "bicycle",
            "movable_object.trafficcone": "traffic_cone", "movable_object.barrier": "barrier"}
CLASSES = ["car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle", "bicycle",
           "traffic_cone", "barrier"]
ATTRS = ["pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing", "cycle.with_rider",
         "cycle.without_rider", "vehicle.moving", "vehicle.parked", "vehicle.stopped"]
CHANNELS = ["LIDAR_TOP", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
            "CAM_BACK_RIGHT"]


def _dumps(obj) -> bytes:
    try:
        import orjson

        return orjson.dumps(obj)
    except ImportError:
        return json.dumps(obj).encode()


def _tok(kind: str, *ids: int) -> str:
    """A unique 32-character token: a 4-letter kind and the ids."""
    return (kind[:4] + "".join(f"{i:07d}" for i in ids)).ljust(32, "0")


# -- the val-sized dataroot ------------------------------------------------------------------------------------
def write_val_dataroot(root: Path, scenes: list[str], samples_per_scene: list[int], seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    vdir = root / "v1.0-trainval"
    vdir.mkdir(parents=True, exist_ok=True)
    (root / "maps").mkdir(exist_ok=True)
    (root / "maps" / "map.png").write_bytes(b"")
    T: dict[str, list] = {}
    cats = [c for c, *_ in CLASS_MIX]
    T["category"] = [{"token": _tok("cate", i), "name": c, "description": "", "index": i} for i, c in enumerate(cats)]
    T["attribute"] = [{"token": _tok("attr", i), "name": a, "description": ""} for i, a in enumerate(ATTRS)]
    attr_tok = {a: _tok("attr", i) for i, a in enumerate(ATTRS)}
    T["visibility"] = [{"token": str(i), "level": f"v{i}", "description": ""} for i in range(1, 5)]
    T["sensor"] = [{"token": _tok("sens", i), "channel": c, "modality": "lidar" if i == 0 else "camera"}
                   for i, c in enumerate(CHANNELS)]
    T["calibrated_sensor"] = [{"token": _tok("cals", i), "sensor_token": _tok("sens", i), "translation": [0.0, 0.0, 1.8],
                               "rotation": [1.0, 0.0, 0.0, 0.0], "camera_intrinsic": []} for i in range(len(CHANNELS))]
    T["log"] = [{"token": _tok("logr", 0), "logfile": "bench", "vehicle": "v", "date_captured": "2018-08-01",
                 "location": "boston-seaport"}]
    T["map"] = [{"token": _tok("mapr", 0), "log_tokens": [_tok("logr", 0)], "category": "semantic_prior",
                 "filename": "maps/map.png"}]
    for k in ("scene", "sample", "sample_data", "ego_pose", "instance", "sample_annotation"):
        T[k] = []
    shares = np.array([s for _, s, *_ in CLASS_MIX])
    shares = shares / shares.sum()
    ts0 = 1_533_000_000_000_000
    n_ann = 0
    for si, name in enumerate(scenes):
        n = samples_per_scene[si]
        heading = rng.uniform(-math.pi, math.pi)
        speed = rng.choice([0.0, 3.0, 6.0, 9.0])
        origin = rng.uniform(0, 2000, 2)
        t = np.arange(n) * 0.5
        ego = origin[None] + speed * t[:, None] * np.array([math.cos(heading), math.sin(heading)])  # n, 2
        stoks = [_tok("samp", si, i) for i in range(n)]
        times = ts0 + si * 100_000_000 + np.arange(n) * 500_000 + rng.integers(-3000, 3000, n)
        for i in range(n):
            T["sample"].append({"token": stoks[i], "timestamp": int(times[i]), "scene_token": _tok("scen", si),
                                "prev": stoks[i - 1] if i else "", "next": stoks[i + 1] if i + 1 < n else ""})
            for c in range(len(CHANNELS)):
                sd = _tok("sdat", si, i, c)
                T["ego_pose"].append({"token": sd, "timestamp": int(times[i]), "rotation": [1.0, 0.0, 0.0, 0.0],
                                      "translation": [float(ego[i, 0]), float(ego[i, 1]), 0.0]})
                T["sample_data"].append({"token": sd, "sample_token": stoks[i], "ego_pose_token": sd,
                                         "calibrated_sensor_token": _tok("cals", c), "timestamp": int(times[i]),
                                         "fileformat": "pcd" if c == 0 else "jpg", "is_key_frame": True,
                                         "height": 0, "width": 0, "filename": f"samples/{CHANNELS[c]}/{sd}",
                                         "prev": "", "next": ""})
        T["scene"].append({"token": _tok("scen", si), "name": name, "description": "", "log_token": _tok("logr", 0),
                           "nbr_samples": n, "first_sample_token": stoks[0], "last_sample_token": stoks[-1]})
        # instances spread along the ego path, near the road: ~40 boxes of the 10 classes within 55 m per sample, ~30 in range
        span = speed * t[-1]
        n_inst = int(rng.integers(75, 105) * (1 + span / 400))
        kinds = rng.choice(len(CLASS_MIX), size=n_inst, p=shares)
        along = rng.uniform(-70, span + 70, n_inst)
        across = np.clip(rng.normal(0, 22, n_inst), -60, 60)
        base = origin + along[:, None] * [math.cos(heading), math.sin(heading)] + \
            across[:, None] * [-math.sin(heading), math.cos(heading)]
        yaw = heading + rng.choice([0.0, math.pi, math.pi / 2], size=n_inst) + rng.normal(0, 0.1, n_inst)
        moving = (rng.random(n_inst) < 0.35) & np.array([CLASS_MIX[k][3] > 0 for k in kinds])
        for j in range(n_inst):
            cat, _, size, vmax, (a_mov, a_stat) = CLASS_MIX[kinds[j]]
            v = (vmax * rng.uniform(0.3, 1.0) if moving[j] else 0.0) * np.array([math.cos(yaw[j]), math.sin(yaw[j])])
            pos = base[j][None] + v[None] * t[:, None]  # n, 2
            d = np.hypot(*(pos - ego).T)
            seen = np.flatnonzero(d < 55)
            if seen.size == 0:
                continue
            itok = _tok("inst", si, j)
            sz = (np.array(size) * np.exp(rng.normal(0, 0.08, 3))).round(3).tolist()
            q = [math.cos(yaw[j] / 2), 0.0, 0.0, math.sin(yaw[j] / 2)]
            attr = a_mov if moving[j] else a_stat
            anns, frames = [], seen.tolist()
            for i in frames:
                pts = int(max(0.0, rng.normal(3000 / (1 + d[i]) ** 1.4, 3))) if rng.random() > 0.05 else 0
                anns.append({"token": _tok("anno", si, j, i), "sample_token": stoks[i], "instance_token": itok,
                             "visibility_token": str(int(rng.integers(1, 5))),
                             "attribute_tokens": [attr_tok[attr]] if attr else [],
                             "translation": [round(float(pos[i, 0]), 3), round(float(pos[i, 1]), 3),
                                             round(float(size[2] / 2 + rng.normal(0, 0.05)), 3)],
                             "size": sz, "rotation": q, "prev": "", "next": "", "num_lidar_pts": pts,
                             "num_radar_pts": int(rng.integers(0, 4)) if "vehicle" in cat else 0})
            for k in range(len(anns) - 1):
                if frames[k + 1] == frames[k] + 1:  # consecutive key frames only (an instance may leave and return)
                    anns[k]["next"], anns[k + 1]["prev"] = anns[k + 1]["token"], anns[k]["token"]
            T["instance"].append({"token": itok, "category_token": _tok("cate", kinds[j]), "nbr_annotations": len(anns),
                                  "first_annotation_token": anns[0]["token"], "last_annotation_token": anns[-1]["token"]})
            T["sample_annotation"].extend(anns)
            n_ann += len(anns)
    # sample_annotation in sample order (as nuScenes tables are grouped), instance order within a sample
    order = {s["token"]: i for i, s in enumerate(T["sample"])}
    T["sample_annotation"].sort(key=lambda a: order[a["sample_token"]])
    for name, recs in T.items():
        (vdir / f"{name}.json").write_bytes(_dumps(recs))
    return {"samples": len(T["sample"]), "annotations": n_ann}


# -- predictions ---------------------------------------------------------------------------------------------
def make_predictions(dataroot: Path, version: str, split: str, min_preds: int, max_preds: int, seed: int) -> dict:
    sys.path.insert(0, str(REPO / "src"))
    from polarbevdet.data.nuscenes.annotations import load_annotations
    from polarbevdet.data.nuscenes.tables import NuScenesTables
    from polarbevdet.eval.gt import lidar_ego_translations
    from polarbevdet.eval.split import select_split

    rng = np.random.default_rng(seed)
    tables = NuScenesTables(dataroot, version)
    tokens = list(select_split(tables, split).sample_tokens)
    ann = load_annotations(tables, tokens)
    ego = lidar_ego_translations(tables, tokens)
    results = {}
    for s, tok in enumerate(tokens):
        a = ann[tok]
        n_target = int(rng.integers(min_preds, max_preds + 1))
        keep = np.flatnonzero(rng.random(len(a)) > 0.15)
        dup = keep[rng.random(keep.size) < 0.3]
        src = np.concatenate([keep, dup])
        m = src.size
        t = a.translation[src] + rng.normal(0, 1, (m, 3)) * rng.choice([0.1, 0.3, 0.8, 1.6], size=(m, 1))
        size = a.size_wlh[src] * np.exp(rng.normal(0, 0.12, (m, 3)))
        gyaw = 2 * np.arctan2(a.rotation[src, 3], a.rotation[src, 0])
        yaw = gyaw + rng.normal(0, 0.2, m) + np.where(rng.random(m) < 0.08, math.pi, 0.0)
        v = np.nan_to_num(a.velocity[src]) + rng.normal(0, 0.5, (m, 2))
        names = [a.detection_names[i] for i in src]
        attrs = [a.attribute_names[i] if rng.random() > 0.15 else ATTRS[rng.integers(8)] for i in src]
        score = np.where(np.arange(m) < keep.size, rng.uniform(0.3, 1.0, m), rng.uniform(0.1, 0.5, m))
        n_fp = max(n_target - m, 0)
        r, ang = rng.uniform(0, 60, n_fp), rng.uniform(-math.pi, math.pi, n_fp)
        fp_t = np.stack([ego[s, 0] + r * np.cos(ang), ego[s, 1] + r * np.sin(ang), rng.normal(1, 0.5, n_fp)], 1)
        fp_size = np.exp(rng.normal(0, 0.4, (n_fp, 3))) * [1.9, 4.5, 1.6]
        fp_yaw = rng.uniform(-math.pi, math.pi, n_fp)
        fp_names = [CLASSES[i] for i in rng.choice(10, n_fp, p=[.4, .1, .03, .03, .03, .2, .03, .03, .08, .07])]
        fp_attrs = [ATTRS[i] for i in rng.integers(0, 8, n_fp)]
        T = np.concatenate([t, fp_t]).round(4)
        S = np.concatenate([size, fp_size]).round(4)
        Y = np.concatenate([yaw, fp_yaw])
        Q = np.stack([np.cos(Y / 2), np.zeros_like(Y), np.zeros_like(Y), np.sin(Y / 2)], 1).round(6)
        Vv = np.concatenate([v, rng.normal(0, 2, (n_fp, 2))]).round(4)
        P = np.concatenate([score, rng.uniform(0, 0.4, n_fp)]).round(5)
        N = names + fp_names
        A = attrs + fp_attrs
        boxes = [{"sample_token": tok, "translation": T[i].tolist(), "size": S[i].tolist(), "rotation": Q[i].tolist(),
                  "velocity": Vv[i].tolist(), "detection_name": N[i], "attribute_name": A[i],
                  "detection_score": float(P[i])} for i in range(len(N))]
        order = rng.permutation(len(boxes))[:max_preds]
        results[tok] = [boxes[i] for i in order]
    meta = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}
    return {"meta": meta, "results": results}


# -- timing --------------------------------------------------------------------------------------------------
def run_pair(label: str, dataroot: Path, version: str, split: str, results: Path, work: Path, devkit_python: str,
             skip_devkit: bool = False) -> tuple[float, float]:
    ours_out, dk_out = work / f"ours_{label}", work / f"devkit_{label}"
    env = dict(os.environ, POLARBEV_PROGRESS="0")
    # Bytecode as an installed package has it: the devkit's site-packages hold compiled .pyc files, while this
    # source checkout (editable install) may run with PYTHONDONTWRITEBYTECODE and would recompile every module of
    # ours on every run. Our modules get a bytecode cache outside the checkout, filled by one untimed run.
    ours_env = {k: v for k, v in env.items() if k != "PYTHONDONTWRITEBYTECODE"}
    ours_env["PYTHONPYCACHEPREFIX"] = str(work / "pycache")
    ours_cmd = [str(Path(sys.executable).parent / "polarbev"), "eval", "--results", str(results), "--dataroot",
                str(dataroot), "--version", version, "--split", split, "--out", str(ours_out)]
    timed_child(ours_cmd, ours_env)  # warm-up: writes the bytecode cache
    t_ours, c_ours, m_ours, _ = timed_child(ours_cmd, ours_env)
    print(f"[{label}] ours   (polarbev eval):      {t_ours:8.2f} s wall  {c_ours:8.2f} s cpu   peak {m_ours:8.0f} MiB",
          flush=True)
    if skip_devkit:
        return math.nan, math.nan
    dk_cmd = [devkit_python, str(DEVKIT_SCRIPT), "--dataroot", str(dataroot), "--version", version,
              "--results", str(results), "--eval-set", split, "--out", str(dk_out)]
    t_dk, c_dk, m_dk, out = timed_child(dk_cmd, env)
    status = json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])
    if not status["ok"]:
        raise SystemExit(f"devkit refused the case: {status['error']}")
    print(f"[{label}] devkit (DetectionEval):      {t_dk:8.2f} s wall  {c_dk:8.2f} s cpu   peak {m_dk:8.0f} MiB   "
          f"(of which NuScenes() {status['load_seconds']:.1f} s)", flush=True)
    ours = json.loads((ours_out / "metrics_summary.json").read_text())
    theirs = json.loads((dk_out / "metrics_summary.json").read_text())
    diff = max_abs_diff(ours, theirs)
    ratio = t_dk / t_ours
    print(f"[{label}] speedup {ratio:.1f}x wall, {c_dk / c_ours:.1f}x cpu   max |diff| of metrics_summary.json numbers: {diff:.3g}   "
          f"NDS {ours['nd_score']:.4f} / {theirs['nd_score']:.4f}   mAP {ours['mean_ap']:.4f} / {theirs['mean_ap']:.4f}",
          flush=True)
    return ratio, diff


def timed_child(cmd: list[str], env: dict) -> tuple[float, float, float, str]:
    """Wall time, CPU time (user + sys) and peak RSS (MiB) of exactly this child (os.wait4), and its stdout."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile() as so, tempfile.TemporaryFile() as se:
        p = subprocess.Popen(cmd, stdout=so, stderr=se, env=env, cwd=REPO)
        _, status, ru = os.wait4(p.pid, 0)
        p.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        so.seek(0)
        se.seek(0)
        out, err = so.read().decode(), se.read().decode()
    if p.returncode != 0:
        raise SystemExit(f"command failed ({p.returncode}): {' '.join(cmd)}\n{err[-3000:]}")
    return wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024, out


def max_abs_diff(ours: dict, theirs: dict) -> float:
    worst = 0.0

    def walk(a, b, top):
        nonlocal worst
        if isinstance(a, dict):
            if not isinstance(b, dict) or list(a) != list(b):
                worst = math.inf
                return
            for k in a:
                if not (top and k == "eval_time"):
                    walk(a[k], b[k], False)
        elif isinstance(a, list):
            if not isinstance(b, list) or len(a) != len(b):
                worst = math.inf
                return
            for x, y in zip(a, b):
                walk(x, y, False)
        elif isinstance(a, (int, float)) and not isinstance(a, bool):
            if not isinstance(b, (int, float)) or math.isnan(a) != math.isnan(b):
                worst = math.inf
            elif not math.isnan(a):
                worst = max(worst, abs(a - b))
        elif a != b:
            worst = math.inf

    walk(ours, theirs, True)
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=None, help="working folder (default: a temporary one)")
    ap.add_argument("--scenes", type=int, default=150)
    ap.add_argument("--samples-per-scene", type=int, default=None, help="default: 6019 samples over the scenes")
    ap.add_argument("--min-preds", type=int, default=300)
    ap.add_argument("--max-preds", type=int, default=500)
    ap.add_argument("--skip-val", action="store_true")
    ap.add_argument("--skip-realgt", action="store_true")
    ap.add_argument("--skip-devkit", action="store_true", help="time ours only")
    ap.add_argument("--devkit-python", default=os.environ.get("POLARBEV_DEVKIT_PYTHON", "/tmp/devkit-venv/bin/python"))
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_metric_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"work folder: {work}", flush=True)
    last = None
    if not args.skip_realgt:
        res = work / "realgt_500.json"
        if not res.exists():
            sub = make_predictions(REALGT, "v1.0-mini", "mini_val", 500, 500, seed=1)
            res.write_bytes(_dumps(sub))
        n = sum(len(v) for v in json.loads(res.read_bytes())["results"].values())
        print(f"[realgt] 81 samples of real mini_val GT, {n} predictions ({n / 81:.0f}/sample), "
              f"{res.stat().st_size / 1e6:.0f} MB", flush=True)
        last = run_pair("realgt", REALGT, "v1.0-mini", "mini_val", res, work, args.devkit_python, args.skip_devkit)
    if not args.skip_val:
        sys.path.insert(0, str(REPO / "src"))
        from polarbevdet.resources import load_resource_json

        scenes = load_resource_json("splits.json")["val"][: args.scenes]
        root = work / "val_root"
        if args.samples_per_scene is None:  # 6019 samples like nuScenes val: 19 scenes of 41 key frames, 131 of 40
            per_scene = [41 if i < 19 else 40 for i in range(len(scenes))]
        else:
            per_scene = [args.samples_per_scene] * len(scenes)
        if not (root / "v1.0-trainval" / "sample.json").exists():
            t0 = time.perf_counter()
            info = write_val_dataroot(root, scenes, per_scene, seed=0)
            print(f"[val] wrote dataroot: {info['samples']} samples, {info['annotations']} annotations "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
        res = work / "val_preds.json"
        if not res.exists():
            t0 = time.perf_counter()
            sub = make_predictions(root, "v1.0-trainval", "val", args.min_preds, args.max_preds, seed=2)
            res.write_bytes(_dumps(sub))
            del sub
            print(f"[val] wrote predictions ({time.perf_counter() - t0:.0f} s)", flush=True)
        print(f"[val] results file {res.stat().st_size / 1e6:.0f} MB", flush=True)
        last = run_pair("val", root, "v1.0-trainval", "val", res, work, args.devkit_python, args.skip_devkit)
    if last is not None:
        print(f"speedup_vs_devkit={last[0]:.1f} max_abs_diff={last[1]:.3g}")


if __name__ == "__main__":
    main()

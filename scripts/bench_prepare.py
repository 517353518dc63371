"""Benchmark: our tables -> samples -> info files vs. nuscenes-devkit's table loading, at trainval scale.

    .venv/bin/python scripts/bench_prepare.py [--root DIR] [--scenes 850] [--samples-per-scene 40]
                                              [--generator auto|synthetic|builtin] [--devkit-python PY]
                                              [--repeats 3] [--sweeps 0]

1. Makes (or reuses) a tables-only dataroot of trainval size: 850 scenes x 40 key frames, ~40 annotations
   per sample with prev/next chains, 7 key-frame sample_data (LIDAR_TOP + 6 cameras) per sample, one
   ego pose per sample_data, real category/attribute/visibility/sensor vocabularies. With
   `--generator synthetic` (default `auto`: when `polarbevdet.synthetic` exists) the project's
   generator writes it; otherwise the small writer below (`builtin`) does, naming the scenes after the
   official train/val lists so that the version `v1.0-trainval` resolves the official splits.
   `--sweeps N` adds N non-key sample_data records (each with its own ego pose) after every key-frame record, in
   a sibling dataroot `<root>-sweeps<N>` (the other tables hard-linked): trainval's 2.6 M sample_data are about
   `--sweeps 10`.
2. Times, each in a fresh process (peak memory = that process's ru_maxrss):
   - ours: `prepare_data(..., splits="train,val", tables_only=True)` = parse the 13 tables + the info columns
     of every scene (`samples.sample_arrays`, `samples.gt_arrays`) + `save_infos` per split (the whole of `polarbev prepare-data`);
   - ours: `load_infos` of the largest split + rebuilding 2,000 `SampleRecord`s from it;
   - the baseline: `NuScenes(version, dataroot)` of nuscenes-devkit (POLARBEV_DEVKIT_PYTHON or
     /tmp/devkit-venv), i.e. the devkit's table loading alone, before any conversion.
3. Prints a table and the ratio devkit-load / our-full-conversion (target >= 3x).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CATEGORIES = [
    "animal", "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility", "human.pedestrian.police_officer", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "movable_object.barrier", "movable_object.debris",
    "movable_object.pushable_pullable", "movable_object.trafficcone", "static_object.bicycle_rack",
    "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.car", "vehicle.construction",
    "vehicle.emergency.ambulance", "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer",
    "vehicle.truck",
]
CAT_WEIGHTS = [1, 30, 1, 2, 1, 1, 1, 1, 15, 1, 2, 8, 1, 2, 1, 2, 40, 1, 1, 1, 2, 2, 8]
ATTRIBUTES = ["vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving"]
CHANNELS = ["LIDAR_TOP", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
            "CAM_BACK_RIGHT", "RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT",
            "RADAR_BACK_RIGHT"]


def _dump(path: Path, obj) -> None:
    try:
        import orjson

        path.write_bytes(orjson.dumps(obj, option=orjson.OPT_INDENT_2))  # nuScenes tables are indented
    except ImportError:
        path.write_text(json.dumps(obj, indent=0))


def write_builtin(root: Path, version: str, n_scenes: int, n_samples: int, seed: int = 0) -> None:
    """A realistic, self-consistent set of the 13 tables (no sensor files), loadable by the devkit."""
    rnd = random.Random(seed)
    tok = lambda: "%032x" % rnd.getrandbits(128)  # noqa: E731
    vd = root / version
    vd.mkdir(parents=True, exist_ok=True)
    (root / "maps").mkdir(exist_ok=True)
    splits = json.loads((REPO / "src/polarbevdet/resources/splits.json").read_text())
    names = (splits["train"] + splits["val"])[:n_scenes]
    names += [f"scene-{9000 + i}" for i in range(n_scenes - len(names))]
    category = [{"token": tok(), "name": n, "description": n, "index": i} for i, n in enumerate(CATEGORIES)]
    attribute = [{"token": tok(), "name": n, "description": n} for n in ATTRIBUTES]
    visibility = [{"token": str(i + 1), "level": lv, "description": lv}
                  for i, lv in enumerate(["v0-40", "v40-60", "v60-80", "v80-100"])]
    sensor = [{"token": tok(), "channel": c, "modality": "lidar" if c.startswith("LIDAR") else
               "camera" if c.startswith("CAM") else "radar"} for c in CHANNELS]
    logs = [{"token": tok(), "logfile": f"log-{i}", "vehicle": "n015", "date_captured": "2018-07-24",
             "location": "singapore-onenorth"} for i in range(max(1, n_scenes // 12))]
    maps = [{"token": tok(), "log_tokens": [l["token"] for l in logs], "category": "semantic_prior",
             "filename": "maps/placeholder.png"}]
    (root / "maps" / "placeholder.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    scene, sample, sample_data, ego_pose, calibrated, instance, annotation = [], [], [], [], [], [], []
    k = [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]]
    t0 = 1532402927000000
    for si, name in enumerate(names):
        cs = [{"token": tok(), "sensor_token": sensor[c]["token"], "translation": [rnd.uniform(-1, 2), rnd.uniform(-1, 1), 1.6],
               "rotation": [0.5, -0.5, 0.5, -0.5] if c else [0.707, 0.0, 0.0, -0.707],
               "camera_intrinsic": k if c else []} for c in range(7)]
        calibrated += cs
        s_tokens = [tok() for _ in range(n_samples)]
        scene.append({"token": tok(), "log_token": logs[si % len(logs)]["token"], "nbr_samples": n_samples, "name": name,
                      "description": "bench", "first_sample_token": s_tokens[0], "last_sample_token": s_tokens[-1]})
        ex, ey, yaw = rnd.uniform(0, 2000), rnd.uniform(0, 2000), rnd.uniform(-3.1, 3.1)
        t = t0 + si * 10**8
        for j, st in enumerate(s_tokens):
            sample.append({"token": st, "timestamp": t, "prev": s_tokens[j - 1] if j else "",
                           "next": s_tokens[j + 1] if j + 1 < n_samples else "", "scene_token": scene[-1]["token"]})
            for c in range(7):
                ts = t - (0 if c == 0 else 40000 - 6000 * c)
                ep = {"token": tok(), "timestamp": ts, "translation": [ex, ey, 0.0],
                      "rotation": [0.99995, 0.001, -0.002, 0.0099]}
                ego_pose.append(ep)
                ch = CHANNELS[c]
                sample_data.append({"token": ep["token"], "sample_token": st, "ego_pose_token": ep["token"],
                                    "calibrated_sensor_token": cs[c]["token"], "timestamp": ts,
                                    "fileformat": "pcd" if c == 0 else "jpg", "is_key_frame": True,
                                    "height": 0 if c == 0 else 900, "width": 0 if c == 0 else 1600,
                                    "filename": f"samples/{ch}/n015__{ch}__{ts}." + ("pcd.bin" if c == 0 else "jpg"),
                                    "prev": "", "next": ""})
            ex, ey, t = ex + 4.0, ey + 0.5, t + 500000
        # instances: ~40 visible per sample, each over a contiguous run of key frames
        n_inst = 64  # lifetimes of n/4..n key frames: ~40 annotations per sample
        for _ in range(n_inst):
            length = rnd.randint(n_samples // 4, n_samples)
            start = rnd.randint(0, n_samples - length)
            cat = rnd.choices(range(len(CATEGORIES)), CAT_WEIGHTS)[0]
            inst_tok = tok()
            a_tokens = [tok() for _ in range(length)]
            x, y, vx, vy = rnd.uniform(0, 2000), rnd.uniform(0, 2000), rnd.uniform(-5, 5), rnd.uniform(-5, 5)
            size = [rnd.uniform(0.5, 3.0), rnd.uniform(0.5, 10.0), rnd.uniform(1.0, 4.0)]
            attr = [attribute[rnd.randrange(8)]["token"]] if CATEGORIES[cat].startswith(("vehicle", "human")) else []
            for m, at in enumerate(a_tokens):
                annotation.append({
                    "token": at, "sample_token": s_tokens[start + m], "instance_token": inst_tok,
                    "visibility_token": str(rnd.randint(1, 4)), "attribute_tokens": attr,
                    "translation": [x + 0.5 * vx * m, y + 0.5 * vy * m, 1.0], "size": size,
                    "rotation": [0.9, 0.0, 0.0, 0.43588989435406733], "prev": a_tokens[m - 1] if m else "",
                    "next": a_tokens[m + 1] if m + 1 < length else "", "num_lidar_pts": rnd.randint(0, 300),
                    "num_radar_pts": rnd.randint(0, 5)})
            instance.append({"token": inst_tok, "category_token": category[cat]["token"], "nbr_annotations": length,
                             "first_annotation_token": a_tokens[0], "last_annotation_token": a_tokens[-1]})
    tables = {"category": category, "attribute": attribute, "visibility": visibility, "sensor": sensor, "log": logs,
              "map": maps, "scene": scene, "sample": sample, "sample_data": sample_data, "ego_pose": ego_pose,
              "calibrated_sensor": calibrated, "instance": instance, "sample_annotation": annotation}
    for name, recs in tables.items():
        _dump(vd / f"{name}.json", recs)


def add_sweeps(base: Path, version: str, per_key: int, seed: int = 0) -> Path:
    """`<base>-sweeps<per_key>`: the dataroot `base` with `per_key` sweeps after every key-frame sample_data record
    (own token, ego pose and timestamp, file under sweeps/; as trainval's non-key records), reused when complete."""
    import shutil

    root = base.parent / f"{base.name}-sweeps{per_key}"
    marker = root.parent / f".{root.name}.complete"
    if marker.exists():
        return root
    shutil.rmtree(root, ignore_errors=True)
    shutil.copytree(base, root, copy_function=os.link)  # hard links: the unchanged tables cost no disk
    rnd = random.Random(seed)
    vd = root / version
    sample_data = json.loads((vd / "sample_data.json").read_bytes())
    poses = {p["token"]: p for p in json.loads((vd / "ego_pose.json").read_bytes())}
    out_sd, out_ep = [], list(poses.values())
    for sd in sample_data:
        out_sd.append(sd)
        if not sd["is_key_frame"]:
            continue
        channel = sd["filename"].split("/")[1]
        for k in range(1, per_key + 1):
            token, ts = "%032x" % rnd.getrandbits(128), sd["timestamp"] + k * 50000
            out_ep.append(dict(poses[sd["ego_pose_token"]], token=token, timestamp=ts))
            out_sd.append(dict(sd, token=token, ego_pose_token=token, timestamp=ts, is_key_frame=False, prev="",
                               next="", filename=f"sweeps/{channel}/{channel}__{ts}.{sd['fileformat']}"))
    for name, recs in (("sample_data", out_sd), ("ego_pose", out_ep)):
        (vd / f"{name}.json").unlink()  # a hard link: replace it, never write through it
        _dump(vd / f"{name}.json", recs)
    marker.write_text(f"{len(out_sd)} sample_data\n")
    return root


def make_dataroot(root: Path, generator: str, n_scenes: int, n_samples: int) -> tuple[str, str]:
    """(version, which generator) of a ready dataroot under `root` (reused when complete)."""
    if generator == "auto":
        try:
            from polarbevdet.synthetic import make_synthetic  # noqa: F401

            generator = "synthetic"
        except ImportError:
            generator = "builtin"
    version = "v1.0-synth" if generator == "synthetic" else "v1.0-trainval"
    marker = root.parent / f".{root.name}.complete-{generator}-{n_scenes}x{n_samples}"
    if marker.exists() and (root / version / "sample_annotation.json").is_file():
        return version, generator
    t = time.perf_counter()
    if generator == "synthetic":
        from polarbevdet.synthetic import SyntheticConfig, make_synthetic

        make_synthetic(root, SyntheticConfig(seed=0, scenes=n_scenes, samples_per_scene=n_samples,
                                             objects_per_scene=120, tables_only=True, version=version))  # ~40 boxes per sample
    else:
        write_builtin(root, version, n_scenes, n_samples)
    marker.write_text(f"{time.perf_counter() - t:.1f} s\n")
    return version, generator


OURS = r"""
import json, resource, sys, time
w0, c0 = time.perf_counter(), time.process_time()
import polarbevdet.data.infofiles.prepare as P
import polarbevdet.data.nuscenes.fast.annotation_columns as AC
w1, c1 = time.perf_counter(), time.process_time()
phases = {}
def timed(owner, name, label):
    real = getattr(owner, name)
    def wrapper(*a, **k):
        w, c = time.perf_counter(), time.process_time()
        out = real(*a, **k)
        old = phases.get(label, [0.0, 0.0])
        phases[label] = [old[0] + time.perf_counter() - w, old[1] + time.process_time() - c]
        return out
    setattr(owner, name, wrapper)
timed(P.KeyFrameTables, "read", "parent: sample_data as columns (text level; ego_pose from the child)")
timed(P, "load_tables_with_progress", "parent: the other 10 tables as dicts (msgspec under the schema)")
timed(AC.AnnotationColumnsLoader, "result", "parent: its chunks of sample_annotation + joins (waits for the child)")
timed(P, "sample_arrays", "parent: per-sample columns (cameras, poses)")
timed(P, "gt_arrays", "parent: GT columns of each split (boxes in ego)")
timed(P.InfoWriter, "finish", "parent: finishing the info files (waits for their writer threads)")
summary = P.prepare_data(sys.argv[1], sys.argv[2], sys.argv[3], splits="train,val", tables_only=True)
w2, c2 = time.perf_counter(), time.process_time()
kids = resource.getrusage(resource.RUSAGE_CHILDREN)  # the forked GT-columns child: its CPU counts too
print(json.dumps({"import_s": w1 - w0, "seconds": w2 - w1, "cpu_s": c2 - c1 + kids.ru_utime + kids.ru_stime,
                  "child_cpu_s": kids.ru_utime + kids.ru_stime, "child_rss_mib": kids.ru_maxrss / 1024,
                  "phases": phases, "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "samples": {k: v["samples"] for k, v in summary["splits"].items()},
                  "boxes": sum(sum(v["boxes"].values()) for v in summary["splits"].values())}))
"""
PARSE = r"""
import json, sys, time
from polarbevdet.data.nuscenes.tables import NuScenesTables
w, c = time.perf_counter(), time.process_time()
NuScenesTables(sys.argv[1], sys.argv[2]).load()
print(json.dumps({"seconds": time.perf_counter() - w, "cpu_s": time.process_time() - c}))
"""
LOAD = r"""
import json, resource, sys, time
from polarbevdet.data.infofiles.infos import load_infos
t0 = time.perf_counter()
infos = load_infos(sys.argv[1])
t1 = time.perf_counter()
n = min(2000, len(infos))
recs = [infos[i] for i in range(0, len(infos), max(1, len(infos) // n))][:n]
t2 = time.perf_counter()
print(json.dumps({"open_s": t1 - t0, "records": len(recs), "records_s": t2 - t1, "samples": len(infos),
                  "boxes": infos.num_boxes, "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""
DEVKIT = r"""
import json, resource, sys, time
from nuscenes import NuScenes
w, c = time.perf_counter(), time.process_time()
nusc = NuScenes(version=sys.argv[2], dataroot=sys.argv[1], verbose=False)
print(json.dumps({"seconds": time.perf_counter() - w, "cpu_s": time.process_time() - c,
                  "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "samples": len(nusc.sample), "annotations": len(nusc.sample_annotation)}))
"""


def run_json(python: str, code: str, *args: str) -> dict:
    proc = subprocess.run([python, "-c", code, *args], capture_output=True, text=True,
                          env=dict(os.environ, POLARBEV_PROGRESS="0"))
    if proc.returncode != 0:
        raise SystemExit(f"benchmark step failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, default=None,
                    help="dataroot to make or reuse (default: <tmp>/polarbev-bench-<generator>-<scenes>x<samples>)")
    ap.add_argument("--scenes", type=int, default=850)
    ap.add_argument("--samples-per-scene", type=int, default=40)
    ap.add_argument("--generator", choices=["auto", "synthetic", "builtin"], default="auto")
    ap.add_argument("--devkit-python", default=os.environ.get("POLARBEV_DEVKIT_PYTHON", "/tmp/devkit-venv/bin/python"))
    ap.add_argument("--sweeps", type=int, default=0,
                    help="non-key sample_data per key-frame record, in a sibling dataroot (trainval: about 10)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="runs of ours and of the devkit, alternating; the table shows the median run of each (on the "
                         "2-core VM the memory state of the machine moves single runs by about 20 %%)")
    args = ap.parse_args()
    if args.repeats < 1:
        print(f"bench_prepare: error: --repeats {args.repeats}: expected a count >= 1", file=sys.stderr)
        raise SystemExit(2)
    if args.sweeps < 0:
        print(f"bench_prepare: error: --sweeps {args.sweeps}: expected a count >= 0", file=sys.stderr)
        raise SystemExit(2)

    from rich.console import Console
    from rich.table import Table

    console = Console(width=150)
    gen = args.generator
    if gen == "auto":
        try:
            import polarbevdet.synthetic  # noqa: F401

            gen = "synthetic"
        except ImportError:
            gen = "builtin"
    if args.root is None:
        args.root = Path(tempfile.gettempdir()) / f"polarbev-bench-{gen}-{args.scenes}x{args.samples_per_scene}"
    if gen == "builtin":
        args.root.mkdir(parents=True, exist_ok=True)
    version, gen = make_dataroot(args.root, gen, args.scenes, args.samples_per_scene)
    if args.sweeps:
        args.root = add_sweeps(args.root, version, args.sweeps)
    size = sum(p.stat().st_size for p in (args.root / version).glob("*.json")) / 2**20
    console.print(f"dataroot {args.root} ({version}, generator {gen}): {size:,.0f} MiB of tables")

    out = args.root.parent / (args.root.name + "-out")
    has_devkit = Path(args.devkit_python).exists()
    ours_runs, devkit_runs = [], []
    for _ in range(args.repeats):  # alternating, so that both see the same states of the machine
        ours_runs.append(run_json(sys.executable, OURS, str(args.root), version, str(out)))
        if has_devkit:
            devkit_runs.append(run_json(args.devkit_python, DEVKIT, str(args.root), version))
    ours = _median_run(ours_runs)
    devkit = _median_run(devkit_runs) if devkit_runs else None
    parse = run_json(sys.executable, PARSE, str(args.root), version)
    biggest = max(ours["samples"], key=ours["samples"].get)
    load = run_json(sys.executable, LOAD, str(out / f"infos_{biggest}.npz"))

    sweeps = f", {args.sweeps} sweeps per key-frame record" if args.sweeps else ""
    table = Table(title=f"prepare-data benchmark ({args.scenes} scenes x {args.samples_per_scene} samples{sweeps}, "
                        f"{ours['boxes']:,} GT boxes with points; wall and CPU seconds, imports excluded)")
    for col in ("step", "wall s", "CPU s", "peak RSS MiB", "note"):
        table.add_column(col, justify="left" if col in ("step", "note") else "right")
    table.add_row(f"ours: prepare_data, all of it (median of {len(ours_runs)})", f"{ours['seconds']:.1f}",
                  f"{ours['cpu_s']:.1f}", f"{ours['rss_mib']:,.0f}",
                  ", ".join(f"{k} {v:,}" for k, v in ours["samples"].items()) + "; runs " + _walls(ours_runs))
    if ours.get("child_cpu_s"):
        table.add_row("  of which: forked child (ego_pose, then chunks of sample_annotation)", "", f"{ours['child_cpu_s']:.1f}",
                      f"{ours['child_rss_mib']:,.0f}", "in parallel with the parent; CPU included above")
    table.add_row("  parse + index the 13 tables (in-process, for reference)", f"{parse['seconds']:.1f}", f"{parse['cpu_s']:.1f}", "",
                  "separate run (orjson)" if _has_orjson() else "separate run (json; pip install orjson)")
    for name, (w, c) in ours["phases"].items():
        table.add_row(f"  of which: {name}", f"{w:.1f}", f"{c:.1f}", "", "")
    table.add_row(f"ours: load_infos({biggest})", f"{load['open_s']:.3f}", "", f"{load['rss_mib']:,.0f}",
                  f"{load['samples']:,} samples, {load['boxes']:,} boxes, memory-mapped")
    table.add_row(f"ours: rebuild {load['records']:,} SampleRecords", f"{load['records_s']:.2f}", "", "",
                  f"{load['records'] / max(load['records_s'], 1e-9):,.0f} records/s")
    if devkit:
        table.add_row(f"nuscenes-devkit: NuScenes() load alone (median of {len(devkit_runs)})", f"{devkit['seconds']:.1f}",
                      f"{devkit['cpu_s']:.1f}", f"{devkit['rss_mib']:,.0f}",
                      f"{devkit['samples']:,} samples, {devkit['annotations']:,} annotations; runs {_walls(devkit_runs)}")
    console.print(table)
    if devkit:
        for what, key in (("wall", "seconds"), ("CPU", "cpu_s")):
            ratio = devkit[key] / ours[key]
            verdict = "meets" if ratio >= 3 else "MISSES"
            console.print(f"ratio devkit load / our full conversion ({what} time): [bold]{ratio:.2f}x[/] "
                          f"({verdict} the >= 3x target)")
    else:
        console.print(f"nuscenes-devkit not found at {args.devkit_python}: no baseline (set POLARBEV_DEVKIT_PYTHON)")


def _median_run(runs: list[dict]) -> dict:
    """The run with the median wall time (the lower middle one of an even count)."""
    return sorted(runs, key=lambda r: r["seconds"])[(len(runs) - 1) // 2]


def _walls(runs: list[dict]) -> str:
    return " / ".join(f"{r['seconds']:.1f}" for r in runs) + " s"


def _has_orjson() -> bool:
    try:
        import orjson  # noqa: F401

        return True
    except ImportError:
        return False


if __name__ == "__main__":
    main()

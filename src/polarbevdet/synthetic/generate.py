"""Generate a synthetic nuScenes-format dataroot: worlds -> rendered sensors -> the 13 tables.

`make_synthetic(out_dir, config)` builds everything in a staging folder beside `out_dir` and puts it in
place when complete (`polarbevdet.utils.outdir.OutputFolder`, whose marker for a dataroot is `synthetic.json`),
so a failure or Ctrl-C never leaves a half-written dataroot. Samples are rendered in
worker processes (`config.workers`); results are consumed in scene / sample order, so the output is
byte-identical whatever the number of workers.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import signal
import threading
import time
from collections import Counter
from dataclasses import asdict, fields
from pathlib import Path
from typing import Iterator

import numpy as np

from polarbevdet.data.classes import CATEGORY_TO_DETECTION, DETECTION_CLASSES, LIDAR_CHANNEL
from polarbevdet.synthetic.camera_rig import DEFAULT_RIG, load_rig, rig_json
from polarbevdet.synthetic.config import SyntheticConfig
from polarbevdet.synthetic.estimate import estimate_counts
from polarbevdet.synthetic.frames import (FrameAnnotations, FrameTiming, annotations_at, global_T_ego,
                                               global_T_sensor, keep_seen_tracks, scene_time, scene_timing)
from polarbevdet.synthetic.world import SceneWorld, build_scene
from polarbevdet.synthetic.writer import TableStream, TableWriter, sensor_filename
from polarbevdet.utils.outdir import SYNTHETIC_MARKER, OutputFolder

MARKER = SYNTHETIC_MARKER  # provenance file at the dataroot root; also marks a folder we may replace
FORMAT_VERSION = 1


# -- one key frame with files ------------------------------------------------------------------------
class Renderers:
    """One `Renderer` per image size of a scene (its pixel grids), made when first needed."""

    def __init__(self, world: SceneWorld, first=None) -> None:
        self.world = world
        self._by_size = {} if first is None else {(first.width, first.height): first}

    def get(self, width: int, height: int):
        from polarbevdet.synthetic.render import Renderer

        if (width, height) not in self._by_size:
            self._by_size[(width, height)] = Renderer(self.world, width, height)
        return self._by_size[(width, height)]


def render_sample(world: SceneWorld, renderer, timing: FrameTiming, config: SyntheticConfig,
                  root: Path | None) -> tuple[FrameAnnotations, dict]:
    """Ray-cast the LiDAR, render the rig's cameras, write their files under `root` (if given), annotate.

    `renderer`: a `Renderers`, or one `Renderer` (used for the images of its size). Returns the annotations and
    the sensor outputs {'sweep', 'renders', 'global_T_lidar'} (for tests).
    """
    from polarbevdet.synthetic.lidar import cast_sweep
    from polarbevdet.synthetic.render import CameraView

    renderers = renderer if isinstance(renderer, Renderers) else Renderers(world, renderer)
    calib = world.sensors
    sizes = calib.image_sizes(config.resolution)
    t_lidar = scene_time(world, timing.lidar_us)
    global_T_lidar = global_T_sensor(world, timing.lidar_us, LIDAR_CHANNEL)
    sweep = cast_sweep(world, world.cuboids_at(t_lidar), global_T_lidar, config.lidar_azimuth_steps,
                       config.lidar_max_range)
    points_global = sweep.points[:, :3].astype(np.float64) @ global_T_lidar[:3, :3].T + global_T_lidar[:3, 3]
    visible: Counter = Counter()
    covered: Counter = Counter()
    renders = {}
    for channel in calib.channels:
        us = timing.camera_us[channel]
        width, height = sizes[channel]
        view = CameraView(calib[channel].scaled_intrinsic(width, height),
                          np.linalg.inv(global_T_sensor(world, us, channel)), width, height)
        out = renderers.get(width, height).render(view, world.cuboids_at(scene_time(world, us)), scene_time(world, us))
        ids = out.ids[out.ids >= 0]
        if ids.size:
            counts = np.bincount(ids)
            for i in np.nonzero(counts)[0]:
                visible[int(i)] += int(counts[i])
        covered.update(out.silhouette)
        if root is not None:
            path = root / sensor_filename(world, channel, us, config.seed)
            out.pil_image().save(path, format="JPEG", quality=config.jpeg_quality)
        renders[channel] = out
    if root is not None:
        sweep.points.tofile(root / sensor_filename(world, LIDAR_CHANNEL, timing.lidar_us, config.seed))
    fractions = {i: min(visible[i] / c, 1.0) for i, c in covered.items() if c > 0}
    anns = annotations_at(world, timing, config, points_global=points_global, visible=fractions)
    return anns, {"sweep": sweep, "renders": renders, "global_T_lidar": global_T_lidar}


def tables_only_annotations(world: SceneWorld, timings: list[FrameTiming], config: SyntheticConfig) -> list:
    """Annotations of every key frame with analytic point counts and visibility (no rendering)."""
    lidar_z = world.sensors.lidar.translation[2]
    wlh = np.array([a.size_wlh for a in world.actors]).reshape(-1, 3)
    out = []
    for tim in timings:
        t = scene_time(world, tim.lidar_us)
        x, y, _, yaw = world.actor_poses(t)
        ego = global_T_ego(world, tim.lidar_us)[:3, 3]
        est = estimate_counts(x, y, yaw, wlh, np.array([ego[0], ego[1], lidar_z]), config.lidar_azimuth_steps,
                              config.lidar_max_range)
        out.append(annotations_at(world, tim, config, points_global=None, visible=None, estimates=est))
    return out


# -- worker processes --------------------------------------------------------------------------------
_CACHE: dict = {}


def _render_task(task: tuple) -> tuple[int, list[tuple[int, FrameAnnotations]]]:
    """Render some key frames of one scene (files are written by the worker)."""
    config, scene_index, samples, root = task
    if _CACHE.get("key") != (config, scene_index):
        world = build_scene(config, scene_index, geometry=True)
        _CACHE.update(key=(config, scene_index), world=world, renderer=Renderers(world),
                      timings=scene_timing(world, config.samples_per_scene, config.seed))
    world, renderer, timings = _CACHE["world"], _CACHE["renderer"], _CACHE["timings"]
    return scene_index, [(k, render_sample(world, renderer, timings[k], config, Path(root))[0]) for k in samples]


def scene_tables(config: SyntheticConfig, scene_index: int, frames: list[FrameAnnotations] | None) -> tuple:
    """The encoded per-scene table chunks, global records, scene name and class counts of one scene.

    `frames` are the rendered annotations; None computes analytic ones (tables only).
    """
    world = build_scene(config, scene_index, geometry=False)
    timings = scene_timing(world, config.samples_per_scene, config.seed)
    if frames is None:
        frames = tables_only_annotations(world, timings, config)
    frames = keep_seen_tracks(frames)
    writer = TableWriter(config)
    writer.add_scene(world, timings, frames, _describe(world))
    chunks, globs = writer.take_scene_chunks()
    stats: Counter = Counter()
    for fa in frames:
        for actor in fa.actor.tolist():
            stats[CATEGORY_TO_DETECTION.get(world.actors[actor].category, "other")] += 1
    return scene_index, chunks, globs, world.name, stats


def _tables_task(task: tuple) -> list[tuple]:
    config, scenes = task
    return [scene_tables(config, i, None) for i in scenes]


def _ignore_sigint() -> None:
    """Worker initializer: Ctrl-C is the parent's to handle (it terminates the pool and removes the staging
    folder); workers that also caught it would each print a traceback."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _pool(workers: int):
    """Worker processes (forked where possible: cheap; created before any progress-bar thread starts)."""
    if workers <= 1:
        return None
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    if threading.current_thread() is not threading.main_thread():
        return ctx.Pool(workers, initializer=_ignore_sigint)
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # forked workers start with it ignored
    try:
        return ctx.Pool(workers, initializer=_ignore_sigint)
    finally:
        signal.signal(signal.SIGINT, previous)


def _rendered_scenes(config: SyntheticConfig, root: Path, pool, workers: int) -> Iterator[tuple]:
    """Per scene in order: (scene index, chunks, globals, name, stats), rendering in `pool` (or in-process)."""
    n = config.samples_per_scene
    # whole scenes per task when there are enough of them (each worker builds a world once), else split
    splits = 1 if config.scenes >= 2 * workers else math.ceil(2 * workers / config.scenes)
    chunk = max(1, math.ceil(n / splits))
    tasks = [(config, s, list(range(i, min(i + chunk, n))), str(root)) for s in range(config.scenes)
             for i in range(0, n, chunk)]
    results = pool.imap(_render_task, tasks) if pool is not None else map(_render_task, tasks)
    pending: dict[int, dict[int, FrameAnnotations]] = {}
    for scene_index, items in results:
        got = pending.setdefault(scene_index, {})
        got.update(items)
        if len(got) == n:
            yield scene_tables(config, scene_index, [got[k] for k in range(n)])
            del pending[scene_index]


def _table_scenes(config: SyntheticConfig, pool) -> Iterator[tuple]:
    groups = [list(range(i, min(i + 4, config.scenes))) for i in range(0, config.scenes, 4)]
    tasks = [(config, g) for g in groups]
    results = pool.imap(_tables_task, tasks) if pool is not None else map(_tables_task, tasks)
    for group in results:
        yield from group


# -- orchestration -----------------------------------------------------------------------------------
def _describe(world: SceneWorld) -> str:
    lanes = sum(1 for b in world.bands if b.name.startswith("lane_"))
    prof = world.ego.profile
    if prof.is_static:
        drive = "ego waiting"
    elif prof.v1 == prof.v0:
        drive = f"ego cruising at {prof.v0:.0f} m/s"
    else:
        drive = f"ego {'slowing' if prof.v1 < prof.v0 else 'speeding up'} from {prof.v0:.0f} to {prof.v1:.0f} m/s"
    road = "straight road" if world.road.kappa == 0 else f"curve of radius {abs(1 / world.road.kappa):.0f} m"
    side = "left-hand traffic" if world.rig["left_hand"] else "right-hand traffic"
    return f"Synthetic {world.location}, {road}, {lanes} lanes, {side}, {drive}, {len(world.actors)} objects"


def splits_for(config: SyntheticConfig, names: list[str]) -> dict[str, list[str]]:
    """Last scenes to `val`; `synth_train` / `synth_val` are the same lists under names that the devkit
    treats as custom splits (it maps `train` / `val` to the official scene lists)."""
    n_val = 0 if len(names) < 2 else max(1, int(round(config.val_fraction * len(names))))
    train, val = names[: len(names) - n_val], names[len(names) - n_val:]
    return {"train": train, "val": val, "synth_train": train, "synth_val": val}


def make_synthetic(out_dir: str | os.PathLike, config: SyntheticConfig = SyntheticConfig(), *,
                   progress: bool = False) -> dict:
    """Write a synthetic nuScenes dataroot to `out_dir` (atomically; an earlier synthetic one is replaced).

    Returns a summary: counts, seconds and the rate in samples/s.
    """
    config = config.validated()  # the rig is read (and checked) here, before the workers fork
    folder = OutputFolder(out_dir, command="make-synthetic", marker=False)  # synthetic.json is its marker
    n_total = config.scenes * config.samples_per_scene
    workers = config.workers if config.workers >= 0 else min(os.cpu_count() or 1, 8)
    if config.workers < 0 and (n_total < 16 if not config.tables_only else config.scenes < 8):
        workers = 0  # small jobs: a pool costs more than it saves
    t0 = time.perf_counter()
    stats: Counter = Counter()
    with folder as tmp:
        pool = _pool(workers)
        finished = False
        try:
            with _Progress(progress, n_total) as bar:
                streams = _generate(config, tmp, pool, max(workers, 1) if pool is not None else 1, bar, stats)
            finished = True
        finally:  # workers stop before the staging folder is installed or removed (Ctrl-C, errors)
            if pool is not None:
                # done: every task consumed, the workers leave on close()'s sentinels. terminate() (SIGTERM to each
                # worker) only on an error or Ctrl-C: on the normal path it once left a worker alive, blocked on the
                # task queue's lock that terminate() holds, and join() waited for it forever (the demo hung).
                if finished:
                    pool.close()
                else:
                    pool.terminate()
                pool.join()
    names, splits, counts = streams
    seconds = time.perf_counter() - t0
    return {
        "out_dir": str(folder.path), "version": config.version, "scenes": config.scenes, "samples": n_total,
        "annotations": counts["sample_annotation"], "instances": counts["instance"],
        "images": 0 if config.tables_only else n_total * len(load_rig(config.rig).channels),
        "tables_only": config.tables_only, "rig": config.rig,
        "workers": workers if pool is not None else 0,
        "splits": {k: len(v) for k, v in splits.items() if k in ("train", "val")},
        "boxes_per_class": {c: stats.get(c, 0) for c in DETECTION_CLASSES},
        "seconds": round(seconds, 3), "samples_per_second": round(n_total / max(seconds, 1e-9), 2),
    }


def _generate(config: SyntheticConfig, tmp: Path, pool, workers: int, bar, stats: Counter) -> tuple:
    """Everything inside the temporary folder; returns (scene names, splits, table record counts)."""
    rig = load_rig(config.rig)
    if not config.tables_only:
        for ch in (*rig.channels, LIDAR_CHANNEL):
            (tmp / "samples" / ch).mkdir(parents=True, exist_ok=True)
    writer = TableWriter(config)
    stream = TableStream(tmp / config.version)
    names = []
    try:
        source = _table_scenes(config, pool) if config.tables_only else _rendered_scenes(config, tmp, pool, workers)
        for _, chunks, globs, name, scene_stats in source:
            stream.append(chunks)
            writer.merge_globals(globs)
            names.append(name)
            stats.update(scene_stats)
            bar.advance(config.samples_per_scene)
    finally:
        stream.close()
    splits = splits_for(config, names)
    writer.write_globals(tmp, splits)
    provenance = {"generator": "polarbevdet make-synthetic", "format_version": FORMAT_VERSION,
                  "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()
                             if k != "workers"}}
    if rig.path is not None:  # a rig file: its content, so that the dataroot can be made again without it
        provenance["rig_definition"] = rig.definition()
        (tmp / "rig.json").write_text(rig_json(rig), encoding="utf-8")
    (tmp / MARKER).write_text(json.dumps(provenance, indent=1) + "\n", encoding="utf-8")
    (tmp / "README.md").write_text(_readme(config, names, splits, stream.counts, stats), encoding="utf-8")
    return names, splits, stream.counts


def regenerate_command(config: SyntheticConfig, out: str = "DIR") -> str:
    """The `polarbev make-synthetic` command line that produces this configuration (a rig file is named by the
    copy a dataroot holds, `rig.json`)."""
    default = SyntheticConfig()
    flags = [("seed", "--seed"), ("scenes", "--scenes"), ("samples_per_scene", "--samples-per-scene"),
             ("objects_per_scene", "--objects-per-scene"), ("version", "--version"),
             ("lidar_azimuth_steps", "--lidar-azimuth-steps"), ("jpeg_quality", "--jpeg-quality")]
    parts = ["polarbev make-synthetic", "--out", out]
    if config.rig != default.rig:
        parts += ["--rig", config.rig if load_rig(config.rig).path is None else "rig.json"]
    for field, flag in flags:
        if getattr(config, field) != getattr(default, field):
            parts += [flag, str(getattr(config, field))]
    resolution = config.validated().resolution
    if resolution != load_rig(config.rig).resolution:
        parts += ["--resolution", f"{resolution[0]}x{resolution[1]}"]
    if config.tables_only:
        parts.append("--tables-only")
    other = [f.name for f in fields(config) if f.name not in {x for x, _ in flags} | {
        "resolution", "tables_only", "workers", "rig"} and getattr(config, f.name) != getattr(default, f.name)]
    if other:  # only settable from Python
        return f"make_synthetic(out, SyntheticConfig(...)) with {', '.join(other)} changed"
    return " ".join(parts)


def _readme(config: SyntheticConfig, names: list[str], splits: dict, counts: dict, stats: Counter) -> str:
    """README of a generated dataroot (deterministic: no timings)."""
    rig = load_rig(config.rig)
    per_class = ", ".join(f"{c} {stats.get(c, 0)}" for c in DETECTION_CLASSES)
    sizes = sorted(set(rig.image_sizes(config.resolution).values()), reverse=True)
    files = "no sensor files (tables only)" if config.tables_only else (
        f"{len(names) * config.samples_per_scene * len(rig.channels)} JPEG images "
        f"({', '.join(f'{w}x{h}' for w, h in sizes)}) and {len(names) * config.samples_per_scene} LIDAR_TOP sweeps")
    cameras = "" if rig.name == DEFAULT_RIG else (
        f"\n- Cameras (rig `{rig.name}`{', from rig.json' if rig.path else ''}): {', '.join(rig.channels)}; "
        f"{rig.description}.")
    return f"""# Synthetic nuScenes-format dataroot

Generated by `polarbevdet` (`polarbev make-synthetic`); the official nuscenes-devkit loads it:
`NuScenes(version="{config.version}", dataroot=<this folder>)`.

- {len(names)} scenes x {config.samples_per_scene} key frames (2 Hz), {counts["sample_annotation"]} annotations of
  {counts["instance"]} objects; {files}.{cameras}
- Annotations per detection class: {per_class}.
- Splits (`{config.version}/splits.json`): train = {", ".join(splits["train"]) or "-"}; val =
  {", ".join(splits["val"]) or "-"}. The same lists are also named `synth_train` / `synth_val`, which the devkit
  treats as custom splits (it maps `train` / `val` to the official nuScenes scene lists).
- `synthetic.json` holds the full configuration.

Regenerate (byte-identical on the same software stack):

    {regenerate_command(config)}

## Licence
{_licence(rig)}
"""


def _licence(rig) -> str:
    if rig.name == DEFAULT_RIG:
        return """Everything here is synthetic: the images, point clouds, poses, scenes and annotations are rendered
procedurally from a random seed and contain no nuScenes sensor data. The camera and LiDAR calibration values
(`calibrated_sensor`) are those of the public nuScenes rig (nuScenes, Motional; CC BY-NC-SA 4.0), used as
facts about the sensor geometry. Scene names (`synth-NNNN`), tokens and log names are synthetic. The data are
distributed with polarbevdet under its licence (Apache-2.0)."""
    return f"""Everything here is synthetic: the images, point clouds, poses, scenes and annotations are rendered
procedurally from a random seed and contain no recorded sensor data. The calibration values
(`calibrated_sensor`) are those of the camera rig `{rig.name}`; where its numbers come from: {rig.source or "not stated"}
Scene names (`synth-NNNN`), tokens and log names are synthetic."""


class _Progress:
    """A rich progress bar with rate and ETA (or nothing)."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.enabled, self.total = enabled, total
        self._p = None

    def __enter__(self) -> "_Progress":
        if self.enabled:
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)

            self._p = Progress(TextColumn("[bold]make-synthetic"), BarColumn(), MofNCompleteColumn(),
                               TextColumn("{task.fields[rate]}"),
                               TimeElapsedColumn(), TimeRemainingColumn(), transient=False)
            self._p.start()
            self._task = self._p.add_task("samples", total=self.total, rate="")
            self._t0 = time.perf_counter()
        return self

    def advance(self, n: int) -> None:
        if self._p is not None:
            self._p.advance(self._task, n)
            done = self._p.tasks[0].completed
            rate = done / max(time.perf_counter() - self._t0, 1e-9)
            self._p.update(self._task, rate=f"{rate:.1f} samples/s")

    def __exit__(self, *exc) -> None:
        if self._p is not None:
            self._p.stop()

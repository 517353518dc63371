"""`prepare-data`: a nuScenes dataroot -> one info file per split + `summary.json`, written atomically.

Output folder:
    <out>/infos_<split>.npz   one per split (schema: docs/info_format.md)
    <out>/summary.json        {"splits": {name: {"samples": n, "boxes": {class: n}}}}
where `boxes` counts the GT boxes of each detection class with >= 1 lidar + radar point (the boxes the
nuScenes detection metric keeps after its point filter, before the range filter).

`<out>` is checked before any table is read and written through `polarbevdet.utils.outdir.OutputFolder`:
everything is validated (tables, references, splits, sensor files) and written into a staging folder beside
`<out>`, which then replaces an earlier output as a whole (no info file of an earlier run survives); a
failure leaves `<out>` exactly as it was (absent if it did not exist). A folder polarbev did not write is
refused. Empty splits are written (and reported by the CLI); when every split is empty nothing is.
"""

from __future__ import annotations

import os
from functools import partial
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from polarbevdet.data.nuscenes.fast.annotation_columns import AnnotationColumnsLoader
from polarbevdet.data.classes import DETECTION_CLASSES, TABLE_NAMES
from polarbevdet.data.infofiles.info_columns import InfoColumns
from polarbevdet.data.infofiles.infos import InfoWriter, info_path
from polarbevdet.data.nuscenes.fast.key_frames import KeyFrameTables, ego_pose_columns
from polarbevdet.data.infofiles.records import SampleRecord
from polarbevdet.data.nuscenes.samples import gt_arrays, sample_arrays
from polarbevdet.data.nuscenes.splits import resolve_split_scenes
from polarbevdet.data.nuscenes.tables import NuScenesTables, gc_paused
from polarbevdet.errors import UserError
from polarbevdet.utils.atomic import write_json_atomic
from polarbevdet.utils.outdir import OutputFolder
from polarbevdet.utils.progress import ProgressSteps


def count_boxes(samples: Sequence[SampleRecord] | InfoColumns) -> dict[str, int]:
    """GT boxes per detection class with >= 1 lidar + radar point (of records or of their info columns)."""
    if isinstance(samples, InfoColumns):
        a = samples.arrays
        keep = (a["box_num_lidar_pts"].astype(np.int64) + a["box_num_radar_pts"]) >= 1
        counts = np.bincount(a["box_label"][keep], minlength=len(DETECTION_CLASSES))
    else:
        counts = np.zeros(len(DETECTION_CLASSES), dtype=np.int64)
        for r in samples:
            keep = r.gt.num_points >= 1
            counts += np.bincount(r.gt.labels[keep], minlength=len(DETECTION_CLASSES))
    return {c: int(n) for c, n in zip(DETECTION_CLASSES, counts)}


def load_tables_with_progress(tables: NuScenesTables, skip: Sequence[str] = ()) -> NuScenesTables:
    """Parse and index the 13 tables but `skip`, with a bar weighted by file size (JSON parsing dominates)."""
    names = [n for n in TABLE_NAMES if n not in skip]
    mib = {n: (tables.table_dir / f"{n}.json").stat().st_size / 2**20 for n in names}
    with ProgressSteps(total=max(1, round(sum(mib.values()))), description="reading tables (MiB)") as bar:
        for n in sorted(names, key=mib.get):
            tables.index(n)
            bar.advance(mib[n])
    return tables


def prepare_data(
    dataroot: str | os.PathLike,
    version: str,
    out: str | os.PathLike,
    *,
    splits: Sequence[str] | str | None = None,
    split_file: str | os.PathLike | None = None,
    tables_only: bool = False,
    reference: bool = False,
    cameras: Sequence[str] | str | None = None,
) -> dict[str, Any]:
    """Write the info file of each split and `summary.json` to `out`; return the summary.

    `splits`: names (list or comma-separated); `split_file`: a JSON `{"name": [scene names]}`; neither ->
    the splits of `<version>/splits.json`, else the official ones of the version. `cameras`: the rig, the camera
    channels of the info files in slot order (list or comma-separated; default every camera channel of table
    sensor, the nuScenes six in `CAMERA_CHANNELS` order: `selection.camera_rig`). `tables_only` skips the
    sensor-file check (GT, poses and calibration only; cameras may then be absent from the tables). `reference`:
    read every table through the reference path (`data.nuscenes`: the dict tables, one process) instead of the
    fast text-level readers (`data.nuscenes.fast`); the files are byte-identical either way (tested).
    """
    folder = OutputFolder(out, command="prepare-data", inputs=[p for p in (dataroot, split_file) if p is not None])
    if isinstance(cameras, str):
        cameras = [c.strip() for c in cameras.split(",")]
    if cameras is not None and any(not c for c in cameras):
        raise UserError(f"--cameras {','.join(cameras)!r}: expected comma-separated camera channel names")
    tables = NuScenesTables(dataroot, version)
    # The GT columns of the largest table come from a forked child (or in-process) while the parent reads
    # the other tables; None -> the general path reads sample_annotation itself (and names any problem). The
    # child reads table ego_pose first, while the parent reads sample_data.
    loader = _ReferencePath() if reference else \
        AnnotationColumnsLoader(dataroot, version, first=partial(ego_pose_columns, tables.table_dir))
    try:
        # None: the dict tables (and their one-line errors) decide
        fast = None if reference else KeyFrameTables.read(tables.table_dir, ego_pose=loader.first)
        load_tables_with_progress(tables, skip=("sample_annotation",) + (("sample_data", "ego_pose") if fast else ()))
        split_scenes = resolve_split_scenes(splits, split_file=split_file, version=version, tables=tables)
    except BaseException:
        loader.cancel()
        raise

    union: list[str] = []
    seen: set[str] = set()
    for scenes in split_scenes.values():
        union.extend(s for s in scenes if not (s in seen or seen.add(s)))
    summary: dict[str, Any] = {"splits": {}}
    dataroot_abs = str(Path(tables.dataroot).resolve())
    try:
        with gc_paused(), ProgressSteps(total=4 + len(split_scenes), description="building samples (stages)") as bar:
            base = sample_arrays(tables, union, check_files=not tables_only, bar=bar,
                                 fast=fast.key_frames if fast else None, cameras=cameras)
            rig = base.camera_channels
            tables.release("sample_data", "ego_pose")  # the largest tables: their memory serves what follows
            fast = None
            parts = {}
            for name, scenes in split_scenes.items():
                wanted = set(scenes)
                parts[name] = base.subset([i for i, sc in enumerate(base.scene_names) if sc in wanted])
            del base  # its memory serves the GT
            if not any(part.tokens for part in parts.values()):
                raise UserError(f"every requested split is empty ({', '.join(parts)}): no key frame of their scenes "
                                f"in {dataroot_abs} ({version}); nothing written")
            with folder as tmp:
                # each info file is written by a thread, its per-sample columns while the GT is still being built
                writers = {name: InfoWriter(info_path(tmp, name)) for name in parts}
                try:
                    for name, part in parts.items():
                        writers[name].add(part.arrays)  # freed once written: the writer holds the only reference
                    keys = {name: (part.tokens, part.key_pose) for name, part in parts.items()}
                    del parts
                    columns = loader.result(tables)  # the GT last: the child may still be decoding sample_annotation
                    splits_ = {}
                    for name, (tokens, key_pose) in keys.items():  # columns written while the next are computed
                        box_arrays, vocab = gt_arrays(tables, tokens, key_pose, columns, sink=writers[name].add)
                        splits_[name] = InfoColumns(box_arrays, vocab, rig)  # the summary's columns (gt_arrays)
                    del columns
                    for name, split in splits_.items():
                        meta = {"split": name, "version": version, "dataroot": dataroot_abs,
                                "scenes": list(split_scenes[name]), "tables_only": bool(tables_only)}
                        writers.pop(name).finish(split, meta=meta)
                        summary["splits"][name] = {"samples": split.num_samples, "boxes": count_boxes(split)}
                        bar.advance()
                finally:
                    for writer in writers.values():
                        writer.abort()
                write_json_atomic(tmp / "summary.json", summary)
    finally:
        loader.cancel()
    return summary


class _ReferencePath:
    """`prepare_data(reference=True)`'s stand-in for the fast GT loader: no columns, so the reference path reads
    sample_annotation itself (`data.nuscenes.samples.gt_arrays` with `columns=None`)."""

    def result(self, tables=None) -> None:
        return None

    def cancel(self) -> None:
        pass


def summary_table(summary: dict[str, Any], title: str = "prepare-data summary"):
    """A rich Table with one column per split: samples, then per class the GT boxes with >= 1 point."""
    from rich.table import Table

    names = list(summary["splits"])
    table = Table(title=title, caption="boxes: GT with >= 1 lidar+radar point")
    table.add_column("", style="bold")
    for name in names:
        table.add_column(name, justify="right")
    table.add_row("samples", *(f"{summary['splits'][n]['samples']:,}" for n in names), end_section=True)
    for c in DETECTION_CLASSES:
        table.add_row(c, *(f"{summary['splits'][n]['boxes'][c]:,}" for n in names))
    totals = [sum(summary["splits"][n]["boxes"].values()) for n in names]
    table.add_row("all boxes", *(f"{t:,}" for t in totals), style="bold")
    return table

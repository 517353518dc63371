"""Which samples an evaluation scores (spec `nuscenes_detection_eval.md` §1), as nuscenes-devkit 1.2.0.

Two paths, as in the devkit's `DetectionEval`:
- a **predefined** split name (`train`, `val`, `test`, `mini_train`, `mini_val`, `train_detect`,
  `train_track`) without a split file: the devkit's version check (`train`/`val`/`train_detect`/
  `train_track` need a `*trainval` version, the mini splits `*mini`, `test` `*test` and annotations), then
  the official scene list; scenes of the list the dataroot lacks are skipped. Tied scores follow the
  results file's key order.
- a **custom** split: `--split-file F --split NAME` (the list `F[NAME]`), or a non-predefined name found in
  `<dataroot>/<version>/splits.json` (the devkit's custom-split file). Tied scores follow the sample
  table's order. Unlike the devkit, a custom list naming a scene that is not in the scene table is an error
  (a typo would otherwise silently shrink the evaluation).

Samples are returned in sample-table order, whatever the order of the scene list.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from polarbevdet.data.nuscenes.splits import OFFICIAL_SPLIT_VERSION_SUFFIX, official_splits, parse_split_mapping
from polarbevdet.data.nuscenes.tables import NuScenesTables, read_json_file
from polarbevdet.errors import UserError


@dataclass(frozen=True)
class EvalSplit:
    name: str
    predefined: bool  # the devkit's predefined-split path (ties follow the results file's key order)
    sample_tokens: tuple[str, ...]  # sample-table order
    source: str  # where the scene list came from (for messages)


def _version_check(name: str, tables: NuScenesTables) -> None:
    suffix = OFFICIAL_SPLIT_VERSION_SUFFIX[name]
    version = tables.version
    if not version.endswith(suffix):
        hint = ""
        if (tables.table_dir / "splits.json").is_file():
            hint = f"; to evaluate a split of {version}/splits.json use --split-file {tables.table_dir / 'splits.json'}"
        raise UserError(f"split {name!r} is a predefined nuScenes split of *{suffix} versions and cannot be "
                        f"evaluated on version {version!r} (the devkit's version check){hint}")
    if name == "test" and not tables.table("sample_annotation"):
        raise UserError(f"split 'test': version {version!r} has no annotations (sample_annotation is empty)")


def _samples_of_scenes(tables: NuScenesTables, scenes: list[str], strict: bool, where: str) -> tuple[str, ...]:
    scene_name = {tables.field("scene", s, "token"): tables.field("scene", s, "name") for s in tables.table("scene")}
    wanted = set(scenes)
    if strict:
        missing = sorted(wanted - set(scene_name.values()))
        if missing:
            more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
            raise UserError(f"{where}: scene(s) {', '.join(missing[:3])}{more} not in the scene table of "
                            f"{tables.table_dir}")
    out = []
    for rec in tables.table("sample"):
        stok = tables.field("sample", rec, "scene_token")
        name = scene_name.get(stok) if isinstance(stok, str) else None
        if name is None:
            tables.follow("sample", rec, "scene_token", "scene")  # dangling -> one-line error
        if name in wanted:
            out.append(rec["token"])
    return tuple(out)


def select_split(tables: NuScenesTables, split: str, *, split_file: str | os.PathLike | None = None) -> EvalSplit:
    """The samples of `split` (see the module docstring); an error if it selects none."""
    if not isinstance(split, str) or not split:
        raise UserError("--split: expected a split name such as val or mini_val")
    if not tables.table("sample"):
        raise UserError(f"{tables.table_dir}: the sample table is empty")
    if split_file is not None:
        path = Path(split_file)
        mapping = parse_split_mapping(read_json_file(path, "split file"), str(path))
        if split not in mapping:
            raise UserError(f"{path}: defines no split {split!r} (it has: {', '.join(mapping)})")
        es = EvalSplit(split, False, _samples_of_scenes(tables, mapping[split], True, f"{path} split {split!r}"),
                       str(path))
    elif split in OFFICIAL_SPLIT_VERSION_SUFFIX:
        _version_check(split, tables)
        es = EvalSplit(split, True, _samples_of_scenes(tables, official_splits()[split], False, split),
                       "official nuScenes split")
    else:
        path = tables.table_dir / "splits.json"
        if not path.is_file():
            raise UserError(f"split {split!r} is not a predefined nuScenes split and {path} does not exist "
                            "(custom split names are looked up there); or pass --split-file")
        mapping = parse_split_mapping(read_json_file(path, "splits file"), str(path))
        if split not in mapping:
            raise UserError(f"split {split!r} is neither a predefined nuScenes split nor defined in {path} "
                            f"(it has: {', '.join(mapping)})")
        es = EvalSplit(split, False, _samples_of_scenes(tables, mapping[split], True, f"{path} split {split!r}"),
                       str(path))
    if not es.sample_tokens:
        raise UserError(f"split {split!r} ({es.source}) selects no sample of {tables.table_dir}")
    return es

"""Scene splits: the official nuScenes lists, the version folder's `splits.json`, or a user split file.

Which list a split name means (consistent with nuscenes-devkit 1.2.0 wherever the devkit accepts the name,
spec `nuscenes_detection_eval.md` §1):

1. an official name (`train`, `val`, `test`, `mini_train`, `mini_val`, `train_detect`, `train_track`)
   whose version suffix matches (`*trainval` for train/val/train_detect/train_track, `*mini` for the mini
   splits, `*test` for test) -> the official scene list shipped as package data (`resources/splits.json`);
2. otherwise a name defined in `<dataroot>/<version>/splits.json` (the devkit's custom splits; synthetic
   dataroots define `train` and `val` there) -> that list;
3. otherwise an official name with the wrong version suffix, or an unknown name -> a one-line error.

A user split file (`--split-file`) is a JSON object `{"name": ["scene-0001", ...], ...}`; it replaces
the above. Official lists name scenes that a partial dataroot may lack; those are skipped (as the devkit
does). Scenes of a user split file or of `splits.json` must all exist in the tables.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Sequence

from polarbevdet.data.nuscenes.tables import NuScenesTables, read_json_file
from polarbevdet.errors import UserError
from polarbevdet.resources import load_resource_json

# Official split name -> the suffix its version must end with (devkit's version assertion).
OFFICIAL_SPLIT_VERSION_SUFFIX: dict[str, str] = {
    "train": "trainval",
    "val": "trainval",
    "train_detect": "trainval",
    "train_track": "trainval",
    "test": "test",
    "mini_train": "mini",
    "mini_val": "mini",
}
# The splits `prepare-data` writes when none are named, by version suffix.
DEFAULT_SPLITS_BY_SUFFIX: dict[str, tuple[str, ...]] = {
    "trainval": ("train", "val"),
    "mini": ("mini_train", "mini_val"),
    "test": ("test",),
}
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")  # split names become file names


def official_splits() -> dict[str, list[str]]:
    """The official scene lists of nuScenes (package data), by split name."""
    return {k: list(v) for k, v in load_resource_json("splits.json").items()}


def check_split_name(name: Any, where: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name) or len(name) > 100:
        raise UserError(f"{where}: split name {name!r} must be letters, digits, '_', '-' or '.' "
                        "(it becomes a file name)")
    return name


def parse_split_mapping(obj: Any, where: str) -> dict[str, list[str]]:
    """Validate `{"name": [scene names]}`; `where` names the file (for one-line errors)."""
    if not isinstance(obj, dict):
        raise UserError(f"{where}: expected a JSON object {{\"split name\": [scene names]}}, "
                        f"got {type(obj).__name__}")
    if not obj:
        raise UserError(f"{where}: defines no split")
    out: dict[str, list[str]] = {}
    for name, scenes in obj.items():
        check_split_name(name, where)
        if not isinstance(scenes, list):
            raise UserError(f"{where}: split {name!r} must be a list of scene names, got {type(scenes).__name__}")
        seen: set[str] = set()
        for s in scenes:
            if not isinstance(s, str) or not s:
                raise UserError(f"{where}: split {name!r} holds {s!r}; expected scene names such as 'scene-0001'")
            if s in seen:
                raise UserError(f"{where}: split {name!r} lists scene {s!r} twice")
            seen.add(s)
        out[name] = list(scenes)
    return out


def read_split_file(path: str | os.PathLike) -> dict[str, list[str]]:
    """A user split file `{"name": [scene names]}`, validated."""
    path = Path(path)
    return parse_split_mapping(read_json_file(path, "split file"), str(path))


def version_splits_file(dataroot: str | os.PathLike, version: str) -> Path:
    return Path(dataroot) / version / "splits.json"


def _version_matches(name: str, version: str | None) -> bool:
    suffix = OFFICIAL_SPLIT_VERSION_SUFFIX.get(name)
    return suffix is not None and version is not None and version.endswith(suffix)


def default_split_names(version: str, *, dataroot: str | os.PathLike | None = None) -> list[str]:
    """Splits to prepare when none are named: those of `<version>/splits.json`, else the official ones.

    A name whose scene list repeats an earlier name's exactly (the synthetic sets also carry `train`/`val`
    as `synth_train`/`synth_val` for the devkit's custom-split path) is skipped: it would be the same file.
    """
    if dataroot is not None:
        f = version_splits_file(dataroot, version)
        if f.is_file():
            mapping = parse_split_mapping(read_json_file(f, "splits file"), str(f))
            names: list[str] = []
            for name, scenes in mapping.items():
                if all(list(mapping[kept]) != list(scenes) for kept in names):
                    names.append(name)
            return names
    for suffix, names in DEFAULT_SPLITS_BY_SUFFIX.items():
        if version.endswith(suffix):
            return list(names)
    raise UserError(f"version {version!r}: no official splits match it and {version}/splits.json does not exist; "
                    "name the splits (--splits) or give a split file (--split-file)")


def _scene_names(tables: NuScenesTables) -> list[str]:
    return [tables.field("scene", s, "name") for s in tables.table("scene")]


def resolve_split_scenes(
    split_names: Sequence[str] | str | None = None,
    *,
    split_file: str | os.PathLike | None = None,
    version: str | None = None,
    tables: NuScenesTables | None = None,
) -> dict[str, list[str]]:
    """Split name -> scene names (in list order), following the rules of the module docstring.

    `split_names` may be a comma-separated string. With `split_file`, the file defines the splits
    (`split_names`, when given, selects among them). With `tables`, scenes are checked against the scene
    table: official lists drop the scenes the dataroot lacks, other lists must not name unknown scenes.
    `version` defaults to `tables.version`. With neither names nor file, the default splits are used.
    """
    if isinstance(split_names, str):
        split_names = [s.strip() for s in split_names.split(",") if s.strip()]
        if not split_names:
            raise UserError("--splits: expected comma-separated split names such as train,val")
    if tables is not None and version is None:
        version = tables.version
    known = set(_scene_names(tables)) if tables is not None else None

    if split_file is not None:
        user = read_split_file(split_file)
        names = list(split_names) if split_names else list(user)
        for n in names:
            if n not in user:
                raise UserError(f"{split_file}: defines no split {n!r} (it has: {', '.join(user)})")
        out = {n: user[n] for n in names}
        _check_known(out, known, str(split_file))
        return out

    version_file: dict[str, list[str]] | None = None
    vf_path = version_splits_file(tables.dataroot, version) if tables is not None and version else None
    if vf_path is not None and vf_path.is_file():
        version_file = parse_split_mapping(read_json_file(vf_path, "splits file"), str(vf_path))
    if not split_names:
        if version is None:
            raise UserError("no split named and no version given to pick the official splits")
        split_names = default_split_names(version, dataroot=tables.dataroot if tables is not None else None)

    official = official_splits()
    out = {}
    for name in split_names:
        check_split_name(name, "--splits")
        if name in out:
            raise UserError(f"--splits: split {name!r} is named twice")
        if name in official and (version is None or _version_matches(name, version)):
            scenes = official[name]
            out[name] = [s for s in scenes if s in known] if known is not None else list(scenes)
        elif version_file is not None and name in version_file:
            out[name] = version_file[name]
            _check_known({name: out[name]}, known, str(vf_path))
        elif name in official:
            raise UserError(f"split {name!r} is an official split of *{OFFICIAL_SPLIT_VERSION_SUFFIX[name]} "
                            f"versions, not of {version!r}; use a split file (--split-file) or a split "
                            f"defined in {version}/splits.json")
        else:
            avail = sorted(set(official) | set(version_file or {}))
            raise UserError(f"split {name!r} is not an official nuScenes split nor defined in "
                            f"{version}/splits.json (known: {', '.join(avail)})")
    return out


def _check_known(splits: dict[str, list[str]], known: set[str] | None, where: str) -> None:
    if known is None:
        return
    for name, scenes in splits.items():
        missing = [s for s in scenes if s not in known]
        if missing:
            more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
            raise UserError(f"{where}: split {name!r} names scene(s) {', '.join(missing[:3])}{more} "
                            "that are not in the scene table")

"""The one rule that turns `--infos DIR|FILE [--split S]` into an info file, for every command that reads one.

- `--infos DIR --split S`: DIR/infos_S.npz, or the file of another split with the same scene list (prepare-data
  writes one file per distinct list: `synth_val` of the synthetic sets is `infos_val.npz`); the scene lists come
  from `--split-file`, else `<version>/splits.json`.
- `--infos FILE`: the file; with `--split S` it must hold S (its meta's split, else its name infos_<name>.npz), or a
  split with the same scene list — `--split` is never ignored.
- Anything else is a one-line error naming the folder, what is there, and the prepare-data command to run.
"""

from __future__ import annotations

import os
from pathlib import Path

from polarbevdet.errors import UserError


def info_file_split(path: str | os.PathLike) -> str | None:
    """The split an info file holds: prepare-data's meta, else its name (infos_<split>.npz)."""
    from polarbevdet.data.infofiles.infos import load_infos

    split = load_infos(path).meta.get("split")
    if split:
        return str(split)
    name = Path(path).name
    return name[len("infos_"):-len(".npz")] if name.startswith("infos_") and name.endswith(".npz") else None


def _scene_lists(dataroot, version: str | None, split_file) -> dict[str, list[str]]:
    from polarbevdet.data.nuscenes.splits import parse_split_mapping, read_split_file, version_splits_file
    from polarbevdet.data.nuscenes.tables import read_json_file

    if split_file is not None:
        return read_split_file(split_file)
    if dataroot is None or version is None:
        return {}
    f = version_splits_file(dataroot, version)
    return parse_split_mapping(read_json_file(f, "splits file"), str(f)) if f.is_file() else {}


def locate_info_file(infos: str | os.PathLike, split: str | None, *, dataroot=None, version: str | None = None,
                     split_file: str | os.PathLike | None = None, default_split: str | None = None,
                     option: str = "--infos") -> Path:
    """The info file of `split` (see the module docstring). `default_split`: the split of a folder when `split` is
    None (training: train); without either, a folder is an error."""
    from polarbevdet.data.infofiles.infos import info_path

    infos = Path(infos)
    mapping = None
    if infos.is_file():
        if split is None:
            return infos
        held = info_file_split(infos)
        if held is None or held == split:
            return infos
        mapping = _scene_lists(dataroot, version, split_file)
        if split in mapping and held in mapping and list(mapping[split]) == list(mapping[held]):
            return infos
        raise UserError(f"{option} {infos}: holds split '{held}', not --split {split}; pass the folder with "
                        f"--split {split}, or drop --split")
    if not infos.is_dir():
        raise UserError(f"{option} {infos}: not found (run `polarbev prepare-data --out {infos}` first)")
    split = split or default_split
    if split is None:
        raise UserError(f"{option} {infos}: a folder needs --split NAME (the info file infos_<NAME>.npz there)")
    direct = info_path(infos, split)
    if direct.is_file():
        return direct
    mapping = _scene_lists(dataroot, version, split_file) if mapping is None else mapping
    scenes = mapping.get(split)
    if scenes is not None:
        for name, other in mapping.items():
            if name != split and list(other) == list(scenes) and info_path(infos, name).is_file():
                return info_path(infos, name)
    have = ", ".join(sorted(p.name for p in infos.glob("infos_*.npz"))) or "none"
    raise UserError(f"{option} {infos}: no info file for split {split!r} (there: {have}); run prepare-data "
                    f"with --splits {split}")

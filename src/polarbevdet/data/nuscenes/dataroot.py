"""Where a command's data lives by default: the embedded `data_samples/` and its version folder.

Imports only the standard library (used by `polarbev eval`, which must start fast).
"""

from __future__ import annotations

import os
from pathlib import Path

from polarbevdet.errors import UserError

DEFAULT_VERSION = "v1.0-synth"  # the version folder of the embedded data_samples/


def version_folders(root: str | os.PathLike) -> list[str]:
    """Names of the sub-folders of `root` that hold a nuScenes `sample.json`, sorted."""
    return sorted(p.name for p in Path(root).iterdir() if p.is_dir() and (p / "sample.json").is_file())


def default_dataroot() -> Path:
    """$POLARBEV_DATAROOT, else the source checkout's embedded `data_samples/`, else ./data_samples."""
    env = os.environ.get("POLARBEV_DATAROOT", "").strip()
    if env:
        return Path(env)
    import polarbevdet

    candidates = [Path(polarbevdet.__file__).resolve().parents[2] / "data_samples", Path.cwd() / "data_samples"]
    for c in candidates:
        if c.is_dir() and version_folders(c):
            return c
    raise UserError(f"no --dataroot given and no data_samples/ with a version folder found (looked in "
                    f"{candidates[0]} and {candidates[1]}); it ships with the source checkout, or pass --dataroot")


def check_dataroot(dataroot: str | os.PathLike) -> Path:
    """`dataroot` if it is a folder that can be a nuScenes dataroot, else a one-line UserError with a hint."""
    root = Path(dataroot)
    if not root.is_dir():
        if root.exists():
            raise UserError(f"dataroot {root}: is a file, expected the dataroot folder (it holds <version>/ "
                            "with the tables, and samples/)")
        raise UserError(f"dataroot {root}: folder not found")
    if (root / "sample.json").is_file():
        parent = root.resolve().parent
        raise UserError(f"dataroot {root}: is a version folder itself (it holds sample.json); pass its parent: "
                        f"--dataroot {parent} --version {root.resolve().name}")
    return root


def resolve_dataroot(dataroot: str | os.PathLike | None, version: str | None) -> tuple[Path, str]:
    """(dataroot, version) of a command: the default dataroot and its only version folder when not given. An empty
    or blank `--dataroot` is an error (it would otherwise mean the current folder)."""
    if dataroot is not None and not str(dataroot).strip():
        raise UserError("--dataroot: expected a folder path, got an empty string")
    root = check_dataroot(dataroot if dataroot is not None else default_dataroot())
    return root, (version if version is not None else detect_version(root))


def detect_version(dataroot: str | os.PathLike) -> str:
    """The only version folder (one holding sample.json) of `dataroot`, else v1.0-synth if present."""
    root = check_dataroot(dataroot)
    found = version_folders(root)
    if len(found) == 1:
        return found[0]
    if DEFAULT_VERSION in found:
        return DEFAULT_VERSION
    what = f"several version folders ({', '.join(found)})" if found else "no version folder with sample.json"
    raise UserError(f"dataroot {root}: {what}; pass --version")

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


def detect_version(dataroot: str | os.PathLike) -> str:
    """The only version folder (one holding sample.json) of `dataroot`, else v1.0-synth if present."""
    root = Path(dataroot)
    if not root.is_dir():
        raise UserError(f"dataroot {root}: folder not found")
    found = version_folders(root)
    if len(found) == 1:
        return found[0]
    if DEFAULT_VERSION in found:
        return DEFAULT_VERSION
    what = f"several version folders ({', '.join(found)})" if found else "no version folder with sample.json"
    raise UserError(f"dataroot {root}: {what}; pass --version")

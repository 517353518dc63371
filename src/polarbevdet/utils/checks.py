"""The option rules every command shares, each written once: one-line `UserError`s naming the option."""

from __future__ import annotations

import math
import os
from pathlib import Path

from polarbevdet.errors import UserError


def positive_int(option: str, value: int | None) -> int | None:
    """`value` when it is None or >= 1, else '--batch-size 0: expected a positive integer'."""
    if value is not None and (isinstance(value, bool) or int(value) != value or value < 1):
        raise UserError(f"{option} {value}: expected a positive integer")
    return value


def finite_number(option: str, value: float | None) -> float | None:
    if value is not None and not math.isfinite(value):
        raise UserError(f"{option} {value}: expected a finite number")
    return value


def non_empty_path(option: str, value: str | None) -> str | None:
    """`value` when it is None or names something; an empty or blank path is an error."""
    if value is not None and not str(value).strip():
        raise UserError(f"{option}: expected a folder path, got an empty string")
    return value


def existing_file(path: str | os.PathLike | None, *, option: str, what: str = "file") -> Path:
    """`path` if it is an existing, readable file; else a one-line UserError naming `option`."""
    if path is None or not str(path).strip():
        raise UserError(f"{option}: expected a {what} path, got an empty string")
    p = Path(os.path.expanduser(str(path)))
    if p.is_dir():
        raise UserError(f"{option} {path}: is a folder, expected a {what}")
    if not p.exists():
        raise UserError(f"{option} {path}: {what} not found")
    if not os.access(p, os.R_OK):
        raise UserError(f"{option} {path}: cannot read the {what} (permission denied)")
    return p

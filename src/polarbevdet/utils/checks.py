"""The option rules every command shares, each written once: one-line `UserError`s naming the option."""

from __future__ import annotations

import math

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

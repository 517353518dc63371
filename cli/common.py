"""Conventions every `polarbev` subcommand shares: how its help reads and how its input paths are checked.

Help: `-h` and `--help` everywhere; boolean flags are shown as flags (no `<bool>` value); options that
take a value use one metavar vocabulary: DIR (a folder), FILE (a file), NAME (a version / split name),
LIST (comma-separated values), N (an integer), X (a number), WxH, TEXT. A command names its metavars
explicitly (`typer.Option(..., metavar="LIST")`); an option without one gets the vocabulary's default for
its type (a path: DIR when the option names a folder, `--out`, `--dataroot`, `--*-dir`, else FILE; int: N;
float: X; str: TEXT) instead of typer's `<path>` / `<str>`. `use_command_class(app)` applies this to every
registered subcommand, so commands added later are covered without doing anything.

Option values: `batch_size_option` (the one `--batch-size` rule); the rules themselves, and the input-file rule
(`existing_file`: "a folder where a file is expected", "not found", "empty string"), live in
`polarbevdet.utils.checks`, where the library's typed requests use them too.
"""

from __future__ import annotations

import typer
from typer.core import TyperCommand, TyperGroup

HELP_OPTION_NAMES = ["-h", "--help"]


_FOLDER_OPTIONS = {"out", "dataroot", "infos", "root"}


def _default_metavar(param) -> str:
    name = (param.name or "").lower()
    desc = getattr(param, "type_descriptor", None)  # typer >= 0.2x; older ones expose click's `param.type`
    if desc is not None:
        is_path = desc.is_path
        annotation = desc.annotation
        element = (getattr(annotation, "__args__", None) or (annotation,))[0] if desc.is_list else annotation
        kind = {int: "integer", float: "float"}.get(element, "text")
    else:
        kind = getattr(getattr(param, "type", None), "name", "text")
        is_path = kind == "path"
    if is_path:
        return "DIR" if name in _FOLDER_OPTIONS or name.endswith("dir") else "FILE"
    return {"integer": "N", "int": "N", "float": "X"}.get(kind, "TEXT")


def _vocabulary_metavars(params: list) -> list:
    for p in params:
        if p.metavar is not None or getattr(p, "param_type_name", "") != "option":
            continue
        if getattr(p, "is_flag", False):
            p.metavar = ""  # a flag takes no value: show nothing where other options show DIR, FILE, N
        elif getattr(p, "count", False):
            continue
        else:
            p.metavar = _default_metavar(p)
    return params


class Command(TyperCommand):
    """A subcommand whose help shows flags without a `<bool>` value and the shared metavar vocabulary."""

    def get_params(self, ctx):
        return _vocabulary_metavars(super().get_params(ctx))


class Group(TyperGroup):
    """The root command, with the same option rendering as `Command`."""

    def get_params(self, ctx):
        return _vocabulary_metavars(super().get_params(ctx))


def use_command_class(app: typer.Typer) -> None:
    """Give every registered subcommand that did not choose its own class the shared `Command` class."""
    for info in app.registered_commands:
        if info.cls is None or info.cls is TyperCommand:  # typer fills in TyperCommand itself
            info.cls = Command


def _check(rule, option: str):
    """A typer callback that applies one of `polarbevdet.utils.checks` to an option's value at parse time."""
    def callback(value):
        from polarbevdet.utils import checks

        return getattr(checks, rule)(option, value)
    return callback


def batch_size_option(default: int | None = 4, help: str = "inference batch size.") -> typer.models.OptionInfo:
    """`--batch-size N`: a positive integer (the one rule, `utils.checks.positive_int`)."""
    return typer.Option(default, "--batch-size", metavar="N", help=help, callback=_check("positive_int", "--batch-size"))

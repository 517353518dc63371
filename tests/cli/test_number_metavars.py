"""Options that take a number never show the metavar TEXT in `-h` (e.g. `visualize --batch-size N`), and the
analysis commands name every option's metavar themselves (DIR, FILE, NAME, TOKEN, LIST, N, X, ...)."""

from __future__ import annotations

import pytest
import typer

from polarbevdet_cli.main import app

ANALYSIS = ("visualize", "distance-breakdown", "grid-density", "revolve-test")


def options(name: str) -> list:
    cmd = typer.main.get_command(app).commands[name]
    return [p for p in cmd.get_params(typer.Context(cmd)) if p.param_type_name == "option"
            and not getattr(p, "is_flag", False) and "--help" not in p.opts]


@pytest.mark.parametrize("name", sorted(typer.main.get_command(app).commands))
def test_numbers_are_not_text(name):
    for p in options(name):
        if getattr(p.type, "name", "") in ("int", "integer", "float"):
            assert p.metavar not in (None, "TEXT"), (name, p.opts, p.metavar)


@pytest.mark.parametrize("name", ANALYSIS)
def test_analysis_commands_name_their_metavars(name):
    cmd = typer.main.get_command(app).commands[name]
    named = {p.opts[0]: p.metavar for p in cmd.params if p.param_type_name == "option"
             and not getattr(p, "is_flag", False) and "--help" not in p.opts}  # as written, before defaults
    assert all(m and m != "TEXT" for m in named.values()), named
    if "--batch-size" in named:
        assert named["--batch-size"] == "N"


def test_visualize_metavars():
    shown = {p.opts[0]: p.metavar for p in options("visualize")}
    assert shown == {"--dataroot": "DIR", "--version": "NAME", "--sample": "TOKEN", "--scene": "NAME",
                     "--results": "FILE", "--checkpoint": "FILE", "--batch-size": "N", "--device": "DEVICE",
                     "--score-thr": "X", "--out": "DIR"}

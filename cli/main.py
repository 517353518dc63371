"""`polarbev`: the command-line entry point.

Each subcommand lives in its own module of this package and registers itself with `register(app)`.
Command modules import the library lazily inside the command function, so that e.g. `polarbev eval`
never imports torch. A `UserError` from the library becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import sys

import typer

from polarbevdet.errors import UserError
from polarbevdet_cli.common import HELP_OPTION_NAMES, Group, use_command_class

app = typer.Typer(
    name="polarbev",
    help="PolarBEVDet experiments and nuScenes tooling (pure PyTorch).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=Group,
    context_settings={"help_option_names": HELP_OPTION_NAMES},  # inherited by every subcommand
)


def _register_commands() -> None:
    from polarbevdet_cli import (convert_official, demo, distance_breakdown, evaluate, export, grid_density,
                                 make_synthetic, prepare_data, revolve_test, train, visualize)

    for module in (prepare_data, evaluate, make_synthetic, grid_density, distance_breakdown, train, visualize,
                   demo, revolve_test, export, convert_official):
        module.register(app)


_register_commands()
use_command_class(app)  # shared help rendering for every registered subcommand


def _print_version(value: bool) -> None:
    if value:
        import polarbevdet

        print(f"polarbev (polarbevdet) {polarbevdet.__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                 help="Print the polarbevdet version and exit."),
) -> None:
    """PolarBEVDet experiments and nuScenes tooling (pure PyTorch)."""


def _interrupt_of(exc: BaseException | None) -> KeyboardInterrupt | None:
    """The Ctrl-C / SIGTERM behind an exception (click turns KeyboardInterrupt into Abort and exit status 1); a
    command that already reported its interrupt raises its exit `from None`, which ends the search."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ if (exc.__cause__ is not None or exc.__suppress_context__) else exc.__context__
    return None


def _report_interrupt(exc: KeyboardInterrupt) -> int:
    code = getattr(exc, "exit_code", 130)  # SIGTERM (utils.signals.Terminated): 143
    print("terminated" if code == 143 else "interrupted", file=sys.stderr)
    return code


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; bad input exits with status 2 and a one-line message, without a traceback."""
    from polarbevdet.utils.signals import terminate_as_interrupt

    with terminate_as_interrupt():  # SIGTERM unwinds like Ctrl-C: staging folders are removed, exit status 143
        return _main(argv)


def _main(argv: list[str] | None) -> int:
    try:
        app(args=argv, prog_name="polarbev")  # standalone: usage errors exit 2 by themselves
    except SystemExit as exc:  # typer/click end every run with SystemExit; return its status instead
        code = exc.code
        interrupt = _interrupt_of(exc)
        if interrupt is not None:
            return _report_interrupt(interrupt)
        return code if isinstance(code, int) else (0 if code is None else 1)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:
        return _report_interrupt(exc)
    return 0


if __name__ == "__main__":
    sys.exit(main())

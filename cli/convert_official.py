"""`polarbev convert-official`: the authors' released checkpoint as a polarbev checkpoint, or ours in their layout.

Thin layer over `polarbevdet.official_conversion` (docs/model.md "Converting the authors' checkpoints"): the options
and `--out` are checked before the file is read; the file is written atomically (nothing half-written on an error).
"""

from __future__ import annotations

from typing import List, Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("convert-official")
    def convert_official(
        checkpoint: str = typer.Option(
            ..., "--checkpoint", metavar="FILE",
            help="the authors' checkpoint (.pth, mmcv {meta, state_dict}); with --to-official a polarbev checkpoint "
                 "file or run directory."),
        out: str = typer.Option(..., "--out", metavar="FILE",
                                help="the file to write (a polarbev checkpoint; with --to-official their layout)."),
        preset: Optional[str] = typer.Option(
            None, "--preset", metavar="NAME",
            help="the model the weights belong to (default paper-r50-polar-official: their r50_704x256 configs)."),
        set_: Optional[List[str]] = typer.Option(None, "--set", metavar="KEY=VALUE",
                                                 help="override a model field of the preset (repeatable)."),
        ema_buffers: bool = typer.Option(
            False, "--ema-buffers", help="take the weights from the file's ema_* buffers (a training checkpoint of "
                                         "theirs before tools/swap_ema_and_non_ema.py; their released files need "
                                         "not)."),
        to_official: bool = typer.Option(False, "--to-official",
                                         help="the reverse: our checkpoint's weights in the authors' layout."),
        no_ema: bool = typer.Option(False, "--no-ema", help="with --to-official: the raw weights instead of the EMA."),
    ) -> None:
        """Convert the authors' checkpoint into a polarbev checkpoint (or, --to-official, ours into theirs)."""
        from rich.console import Console
        from rich.table import Table

        from polarbevdet.errors import UserError
        from polarbevdet.official_conversion import DEFAULT_PRESET, convert_official as convert, write_official
        from polarbevdet.utils.checks import existing_file

        if to_official:
            if preset is not None or set_ or ema_buffers:
                raise UserError("--to-official takes the model from the polarbev checkpoint: drop --preset, --set "
                                "and --ema-buffers")
            report = write_official(checkpoint, out=out, use_ema=not no_ema)
        else:
            if no_ema:
                raise UserError("--no-ema goes with --to-official (the authors' released weights are the EMA ones)")
            src = existing_file(checkpoint, option="--checkpoint", what="checkpoint file")
            report = convert(src, out=out, preset=preset or DEFAULT_PRESET, overrides=list(set_ or []),
                             ema_buffers=ema_buffers)
        table = Table(title=f"polarbev convert-official{' --to-official' if to_official else ''}: {report.preset}")
        table.add_column("item")
        table.add_column("value")
        table.add_row("keys written", str(report.keys))
        table.add_row("step", str(report.step))
        if not to_official:
            table.add_row("biases folded into BN running means", ", ".join(report.folded) or "none")
            table.add_row("fixed tensors checked equal to ours", ", ".join(report.checked) or "none")
        for note in report.notes:
            table.add_row("note", note)
        Console().print(table)
        what = "the authors' layout ({meta, state_dict})" if to_official else "a polarbev checkpoint"
        print(f"wrote {report.out}: {what}, preset {report.preset}, {report.keys} tensors")

"""`polarbev demo`: prepare -> train a tiny preset for a few minutes -> eval from the checkpoint (polarbevdet.demo)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("demo")
    def demo(
        out: Path = typer.Option(Path("out/demo"), "--out", metavar="DIR",
                                 help="folder for everything the demo writes (default out/demo); new, empty, or an "
                                      "earlier polarbev output, which is replaced as a whole."),
        preset: str = typer.Option("tiny-polar", "--preset", metavar="NAME", help="model preset to train."),
        minutes: float = typer.Option(6.0, "--minutes", metavar="M", help="training time budget in minutes."),
        device: Optional[str] = typer.Option(None, "--device", metavar="DEVICE", help="cpu, cuda or cuda:N."),
        keep_world: bool = typer.Option(False, "--keep-world",
                                        help="keep the generated training world in OUT/world (about 100 MB)."),
    ) -> None:
        """The main job: generate a training world, train a tiny preset for --minutes, score it on the held-out
        data_samples/ frames, draw one (under 10 min on 2 CPUs)."""
        from polarbevdet.demo import print_demo, run_demo
        from polarbevdet.utils.outdir import check_out_dir

        check_out_dir(out)
        print_demo(run_demo(out=out, preset=preset, minutes=minutes, device=device, keep_world=keep_world))

"""`polarbev revolve-test`: each checkpoint evaluated in the original and the revolved view, with the drops.

Thin layer: every option and input is checked first (NAME=C specs, names, checkpoints load, split infos,
--out), then `polarbevdet.analysis.revolve_test.revolve_test` runs inside the output folder's staging copy ->
revolve_test.csv, the runs' sub-folders, a rich table. Definitions: docs/analysis.md.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer

from polarbevdet_cli.common import batch_size_option


def register(app: typer.Typer) -> None:
    @app.command("revolve-test")
    def revolve_test(
        checkpoint: Optional[List[str]] = typer.Option(
            None, "--checkpoint", metavar="NAME=C",
            help="NAME=C: a polarbev train checkpoint file or run directory and its label (repeatable)."),
        infos: str = typer.Option(..., "--infos", metavar="DIR", help="prepare-data's folder (infos_<split>.npz)."),
        dataroot: Optional[str] = typer.Option(
            None, "--dataroot", metavar="DIR", help="nuScenes dataroot (holds <version>/). Default: the embedded "
                                                    "data_samples/."),
        version: Optional[str] = typer.Option(
            None, "--version", metavar="NAME", help="version folder, e.g. v1.0-trainval. Default: the dataroot's "
                                                    "only one."),
        split: str = typer.Option(..., "--split", metavar="NAME", help="split to run and score, as for polarbev "
                                                                      "eval (e.g. val, synth_val)."),
        split_file: Optional[str] = typer.Option(
            None, "--split-file", metavar="FILE", help='JSON {"name": \\[scene names]}: its split --split.'),
        revolve_step: int = typer.Option(1, "--revolve-step", metavar="K",
                                         help="camera slots to turn the rig by (K x 360/N degrees clockwise: K x 60 "
                                              "for nuScenes; another rig must be regular, docs/analysis.md)."),
        revolve_mode: str = typer.Option(
            "rig", "--revolve-mode", metavar="NAME",
            help="rig: each camera keeps its lens, its pose turned by K slots (default); slots: each image "
                 "gets the calibration of the slot it is fed at (docs/analysis.md)."),
        batch_size: int = batch_size_option(4),
        device: Optional[str] = typer.Option(None, "--device", metavar="DEVICE", help="cpu, cuda or cuda:N."),
        out: str = typer.Option(..., "--out", metavar="DIR",
                                help="folder for revolve_test.csv and one sub-folder per checkpoint and view."),
    ) -> None:
        """The revolving test: NDS, mAP and TP errors in the original and the revolved view, and the drops."""
        from polarbevdet.analysis.revolve_test import CSV_NAME, check_names, print_revolve_test
        from polarbevdet.analysis.revolve_test import revolve_test as run_test
        from polarbevdet.analysis.report import write_csv
        from polarbevdet.analysis.sources import SplitRun, plan_sources
        from polarbevdet.data.infofiles.infos import load_infos
        from polarbevdet.data.nuscenes.dataroot import resolve_dataroot
        from polarbevdet.errors import UserError
        from polarbevdet.inference.revolve import infos_rig
        from polarbevdet.inference.revolve_options import check_revolve_options
        from polarbevdet.utils.outdir import OutputFolder
        from polarbevdet.utils.checks import existing_file

        if not checkpoint:
            raise UserError("--checkpoint: give at least one checkpoint as NAME=C (e.g. --checkpoint polar=runs/p)")
        check_revolve_options(revolve=True, step=revolve_step, mode=revolve_mode)  # the rule eval --revolve uses
        sf = existing_file(split_file, option="--split-file", what="split file") if split_file is not None else None
        root, ver = resolve_dataroot(dataroot, version)
        run = SplitRun(infos=Path(infos), dataroot=root, version=ver, split=split, split_file=sf, batch_size=batch_size,
                       device=device)
        plan = plan_sources(checkpoints=checkpoint, load=False)  # NAME=C syntax, unique names, paths present
        check_names(plan.checkpoints)
        folder = OutputFolder(out, command="revolve-test",  # validates --out before anything is read
                              inputs=[root, Path(infos), *plan.input_paths, *([sf] if sf is not None else [])])
        info_file = run.check()  # the split's info file and the device
        rig = infos_rig(load_infos(info_file))  # a rig the test cannot turn by one slot: one line, before inference
        plan.load_checkpoints()  # every checkpoint and its model config, before any inference
        with folder as tmp:
            res = run_test(inputs=plan.checkpoints, run=run, out_dir=tmp, revolve_step=revolve_step,
                           revolve_mode=revolve_mode)
            write_csv(res.table, tmp / CSV_NAME)
        for w in res.warnings:
            print(f"warning: {w}", file=sys.stderr)
        print_revolve_test(res.table, num_cameras=len(rig.ring) if rig is not None else 6)
        print(f"evaluated {len(plan.checkpoints)} checkpoint(s) x 2 views on {res.n_samples} samples of split "
              f"{split!r} ({ver}); wrote {CSV_NAME} and {', '.join(c.name + '/' for c in plan.checkpoints)} "
              f"(original/ and revolved/ each) to {folder.path}")

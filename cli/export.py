"""`polarbev export`: a checkpoint as DIR/model.onnx + DIR/export.json (docs/deploy.md).

Thin layer over `polarbevdet.deploy.export`: the options and the output folder are checked before the model is
built; the files are written into a staging folder that replaces `--out` only when the export and its ONNX Runtime
verification succeeded (`OutputFolder`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("export")
    def export(
        checkpoint: str = typer.Option(..., "--checkpoint", metavar="FILE",
                                       help="a polarbev train checkpoint, or a run directory (its newest checkpoint)."),
        out: str = typer.Option(..., "--out", metavar="DIR",
                                help="folder for model.onnx and export.json; new, empty, or an earlier polarbev "
                                     "output, which is replaced as a whole."),
        opset: int = typer.Option(17, "--opset", metavar="N", help="ONNX opset (16 or more: GridSample, ScatterND "
                                                                   "with reduction 'add')."),
        batch: int = typer.Option(1, "--batch", metavar="N", help="the graph's (fixed) batch size."),
        fixed_geometry: bool = typer.Option(
            False, "--fixed-geometry", help="bake the BEV cells of one calibration (that of --sample of --infos "
                                            "--split) into the graph: faster, wrong for other calibrations."),
        with_depth: bool = typer.Option(False, "--with-depth", help="also output the depth distribution."),
        no_ema: bool = typer.Option(False, "--no-ema", help="the raw weights instead of the EMA."),
        infos: Optional[str] = typer.Option(
            None, "--infos", metavar="DIR", help="prepare-data's folder: a sample of --split gives the example frames "
                                                 "of the verification (and the calibration of --fixed-geometry)."),
        split: Optional[str] = typer.Option(None, "--split", metavar="NAME", help="with --infos: the split."),
        sample: Optional[str] = typer.Option(None, "--sample", metavar="TOKEN",
                                             help="with --infos: the sample token (default: the split's first)."),
        dataroot: Optional[str] = typer.Option(None, "--dataroot", metavar="DIR",
                                               help="with --infos: the nuScenes dataroot. Default: data_samples/."),
        version: Optional[str] = typer.Option(None, "--version", metavar="NAME", help="with --infos: the version "
                                                                                      "folder."),
    ) -> None:
        """Export a checkpoint to ONNX (model.onnx + export.json), verified in ONNX Runtime against the model."""
        from rich.console import Console
        from rich.table import Table

        from polarbevdet.data.nuscenes.dataroot import resolve_dataroot
        from polarbevdet.deploy.export import check_export_options, export_checkpoint
        from polarbevdet.deploy.extra import require
        from polarbevdet.checkpoint import resolve_checkpoint
        from polarbevdet.errors import UserError
        from polarbevdet.utils.outdir import OutputFolder

        require("onnx", command="polarbev export")
        require("onnxruntime", command="polarbev export")
        if (infos is None) != (split is None):
            raise UserError("--infos and --split go together: the split whose sample gives the example frames")
        if infos is None and (sample is not None or dataroot is not None or version is not None):
            raise UserError("--sample, --dataroot and --version need --infos and --split")
        check_export_options(opset=opset, batch=batch, fixed_geometry=fixed_geometry, infos=infos)
        ckpt_path = Path(checkpoint)
        folder = OutputFolder(out, command="export", inputs=[ckpt_path])
        records = root = info_file = None
        if infos is not None:
            from polarbevdet.data.infofiles.infos import load_infos
            from polarbevdet.data.infofiles.locate import locate_info_file
            root, ver = resolve_dataroot(dataroot, version)
            info_file = locate_info_file(infos, split, dataroot=root, version=ver)
            records = load_infos(info_file)
        ckpt = resolve_checkpoint(ckpt_path)
        with folder as tmp:
            res = export_checkpoint(checkpoint=ckpt, out_dir=tmp, opset=opset, batch=batch,
                                    fixed_geometry=fixed_geometry, with_depth=with_depth, use_ema=not no_ema,
                                    infos=records, dataroot=root, sample=sample,
                                    infos_source=None if info_file is None else str(info_file))
        table = Table(title=f"polarbev export: {ckpt.preset} step {ckpt.step} -> {folder.path}")
        for col in ("tensor", "dtype", "shape", "max |ONNX Runtime - PyTorch|"):
            table.add_column(col)
        for side in ("inputs", "outputs"):
            for t in res.doc[side]:
                diff = res.max_abs_diff.get(t["name"])
                table.add_row(f"{side[:-1]} {t['name']}", t["dtype"], " x ".join(str(d) for d in t["shape"]),
                              "" if diff is None else f"{diff:.2e}")
        Console().print(table)
        kind = "fixed geometry (baked cells)" if fixed_geometry else "geometry computed in the graph"
        print(f"exported {ckpt.preset} (opset {opset}, batch {batch}, {kind}) in {res.seconds:.1f} s: "
              f"model.onnx {res.megabytes:.1f} MiB, export.json; verified on {res.frames} frame(s) in ONNX Runtime; "
              f"wrote {folder.path}")

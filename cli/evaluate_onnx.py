"""`polarbev eval --onnx`: an exported graph in ONNX Runtime, then the same metric and report as `--results`.

Thin layer over `polarbevdet.deploy.predict_onnx`: every input is checked (the extra, export.json, the session,
the infos) before inference starts; the output folder follows the policy of every report command (`OutputFolder`).
"""

from __future__ import annotations

import sys
from pathlib import Path

from polarbevdet.errors import UserError


def run_onnx_eval(*, onnx: str, infos: str | None, dataroot: str | None, version: str | None, split: str,
                  split_file: str | None, out: str, distance_bins: str | None, config: str | None,
                  format_only: bool, eval_fov=None) -> None:
    from polarbevdet.data.nuscenes.dataroot import resolve_dataroot
    from polarbevdet.deploy.extra import require
    from polarbevdet.deploy.predict_onnx import evaluate_onnx
    from polarbevdet.deploy.spec import read_spec
    from polarbevdet.eval.config import DetectionConfig
    from polarbevdet.eval.distance import parse_distance_bins
    from polarbevdet.eval.report import print_report, write_report
    from polarbevdet.data.infofiles.locate import locate_info_file
    from polarbevdet.utils.outdir import OutputFolder
    from polarbevdet.utils.checks import existing_file

    require("onnxruntime", command="polarbev eval --onnx")
    if infos is None:
        raise UserError("--onnx needs --infos: the prepare-data folder of the split to run on")
    if not str(onnx).strip():
        raise UserError("--onnx: expected the model.onnx of `polarbev export` (or its folder), got an empty string")
    onnx_path = Path(onnx)
    if not onnx_path.exists():
        raise UserError(f"--onnx {onnx}: not found")
    spec = read_spec(onnx_path)  # a wrong file or folder: one line, before anything is written
    if eval_fov is not None:
        from polarbevdet.eval.fov import GRID, grid_fov

        if eval_fov == GRID:  # a Cartesian export: one line now, not after the inference
            grid_fov(spec.grid(), source=f"the grid of {spec.model_path}")
    sf = existing_file(split_file, option="--split-file", what="split file") if split_file is not None else None
    cfg_file = existing_file(config, option="--config", what="config file") if config is not None else None
    folder = OutputFolder(out, command="eval", inputs=[p for p in (sf, cfg_file, spec.model_path, spec.path)
                                                       if p is not None])
    cfg = DetectionConfig.load(cfg_file) if cfg_file is not None else DetectionConfig.default()
    bins = parse_distance_bins(distance_bins) if distance_bins is not None else None
    root, ver = resolve_dataroot(dataroot, version)
    locate_info_file(infos, split, dataroot=root, version=ver, split_file=sf)
    with folder as tmp:
        ev = evaluate_onnx(onnx=spec.model_path, infos=infos, dataroot=root, version=ver, split=split, split_file=sf,
                           out_dir=tmp, format_only=format_only, distance_bins=bins, detection_cfg=cfg,
                           eval_fov=eval_fov)
        names = ["results_nusc.json"]
        if ev.result is not None:
            names += [p.name for p in write_report(ev.result, tmp)]
    pred = ev.prediction
    threads = f"{pred.threads} intra-op threads" if pred.threads else "ONNX Runtime's default threads"
    kind = ", fixed geometry" if spec.fixed_geometry is not None else ""
    print(f"inference (ONNX Runtime, {threads}): {pred.samples} samples in {pred.seconds:.1f} s = "
          f"{pred.samples_per_s:.2f} samples/s, {pred.boxes} boxes ({spec.doc['preset']}, opset {spec.doc['opset']}, "
          f"batch {spec.batch}{kind})")
    if pred.recalibrated:
        print(f"warning: --onnx {onnx}: {len(pred.recalibrated)} of {pred.samples} samples (e.g. "
              f"{pred.recalibrated[0]}) have another calibration than the one baked with --fixed-geometry (sample "
              f"{spec.fixed_geometry['sample_token']}); their BEV cells are the baked ones", file=sys.stderr)
    if ev.result is not None:
        for w in ev.result.warnings:
            print(f"warning: {w}")
        print_report(ev.result)
    print(f"wrote {', '.join(names)} to {folder.path}")

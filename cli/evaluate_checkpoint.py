"""`polarbev eval --checkpoint`: inference from a checkpoint, then the same metric and report as `--results`.

Thin layer over `polarbevdet.inference.evaluate_checkpoint`: every input is checked before the model is built,
the output folder follows the policy of every report command (`OutputFolder`).
"""

from __future__ import annotations

from pathlib import Path

from polarbevdet.errors import UserError


def run_checkpoint_eval(*, checkpoint: str, infos: str | None, dataroot: str | None, version: str | None,
                        split: str, split_file: str | None, out: str, distance_bins: str | None,
                        config: str | None, batch_size: int, format_only: bool, use_ema: bool, revolve_step: int,
                        device: str | None, revolve_mode: str = "rig", eval_fov=None) -> None:
    """`eval_fov`: None, a `FieldOfView` or `eval.fov.GRID` (the checkpoint's grid, checked here before inference)."""
    from polarbevdet.data.nuscenes.dataroot import resolve_dataroot
    from polarbevdet.checkpoint import resolve_checkpoint
    from polarbevdet.utils.device import resolve_device
    from polarbevdet.eval.config import DetectionConfig
    from polarbevdet.eval.distance import parse_distance_bins
    from polarbevdet.eval.report import print_report, write_report
    from polarbevdet.inference.evaluate_checkpoint import RESULTS_NAME, evaluate_checkpoint
    from polarbevdet.data.infofiles.locate import locate_info_file
    from polarbevdet.utils.outdir import OutputFolder
    from polarbevdet_cli.common import input_file

    if infos is None:
        raise UserError("--checkpoint needs --infos: the prepare-data folder of the split to run on")
    sf = input_file(split_file, option="--split-file", what="split file") if split_file is not None else None
    cfg_file = input_file(config, option="--config", what="config file") if config is not None else None
    ckpt_path = Path(checkpoint)
    folder = OutputFolder(out, command="eval", inputs=[p for p in (sf, cfg_file, ckpt_path) if p is not None])
    cfg = DetectionConfig.load(cfg_file) if cfg_file is not None else DetectionConfig.default()
    bins = parse_distance_bins(distance_bins) if distance_bins is not None else None
    root, ver = resolve_dataroot(dataroot, version)
    resolve_device(device)
    info_file = locate_info_file(infos, split, dataroot=root, version=ver, split_file=sf)  # before the model builds
    if revolve_step:  # a rig the revolving test cannot turn by one slot: one line before any inference
        from polarbevdet.data.infofiles.infos import load_infos
        from polarbevdet.inference.revolve import infos_rig

        infos_rig(load_infos(info_file))
    ckpt = resolve_checkpoint(ckpt_path)  # a missing or corrupt checkpoint: one line, nothing written
    if ckpt.skipped_note():  # a torn newest checkpoint of a run directory: one clear line, then the older one
        import sys

        print(f"warning: --checkpoint {ckpt_path}: {ckpt.skipped_note()}", file=sys.stderr)
    if eval_fov is not None:
        from polarbevdet.eval.fov import GRID, grid_fov

        if eval_fov == GRID:  # a Cartesian checkpoint: one line now, not after the inference
            grid_fov(ckpt.model_config().grid.build(), source=f"the grid of checkpoint {ckpt_path}")
    with folder as tmp:
        ev = evaluate_checkpoint(checkpoint=ckpt, infos=infos, dataroot=root, version=ver, split=split,
                                 split_file=sf, out_dir=tmp, batch_size=batch_size, device=device, use_ema=use_ema,
                                 format_only=format_only, distance_bins=bins, detection_cfg=cfg,
                                 revolve_step=revolve_step, revolve_mode=revolve_mode, eval_fov=eval_fov)
        names = [RESULTS_NAME]
        if ev.result is not None:
            names += [p.name for p in write_report(ev.result, tmp)]
    pred = ev.prediction
    weights = "EMA" if use_ema and ckpt.has_ema() else "raw"
    view = f", revolved by {revolve_step} slot(s), mode {revolve_mode}" if revolve_step else ""
    print(f"inference: {pred.samples} samples in {pred.seconds:.1f} s = {pred.samples_per_s:.2f} samples/s, "
          f"{pred.boxes} boxes ({ckpt.preset} step {ev.step}, {weights} weights{view})")
    if ev.result is not None:
        for w in ev.result.warnings:
            print(f"warning: {w}")
        print_report(ev.result)
    print(f"wrote {', '.join(names)} to {folder.path}")

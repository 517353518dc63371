"""`polarbev eval --checkpoint`: inference from a checkpoint, then the same metric and report as `--results`.

Thin layer over `polarbevdet.inference.eval_request`: the options become a validated `CheckpointEvalRequest`
(every input checked before the model is built), run inside the output folder of the policy of every report
command (`OutputFolder`), then printed.
"""

from __future__ import annotations

import sys
from pathlib import Path


def run_checkpoint_eval(*, checkpoint: str, infos: str | None, dataroot: str | None, version: str | None,
                        split: str, split_file: str | None, out: str, distance_bins: str | None,
                        config: str | None, batch_size: int, format_only: bool, use_ema: bool, revolve_step: int,
                        device: str | None, revolve_mode: str = "rig", eval_fov=None) -> None:
    """`eval_fov`: None, a `FieldOfView` or `eval.fov.GRID` (the checkpoint's grid, checked before inference)."""
    from polarbevdet.eval.report import print_report, write_report
    from polarbevdet.inference.eval_request import build_checkpoint_eval_request, run_checkpoint_eval_request
    from polarbevdet.inference.evaluate_checkpoint import RESULTS_NAME
    from polarbevdet.utils.outdir import OutputFolder

    inputs = [Path(p) for p in (split_file, config, checkpoint) if p is not None and str(p).strip()]
    folder = OutputFolder(out, command="eval", inputs=inputs)  # validates --out before anything is read
    req = build_checkpoint_eval_request(
        checkpoint=checkpoint, infos=infos, dataroot=dataroot, version=version, split=split, split_file=split_file,
        distance_bins=distance_bins, config=config, batch_size=batch_size, format_only=format_only, use_ema=use_ema,
        revolve_step=revolve_step, device=device, revolve_mode=revolve_mode, eval_fov=eval_fov,
        warn=lambda line: print(f"warning: {line}", file=sys.stderr))
    with folder as tmp:
        ev = run_checkpoint_eval_request(req, tmp)
        names = [RESULTS_NAME]
        if ev.result is not None:
            names += [p.name for p in write_report(ev.result, tmp)]
    pred = ev.prediction
    view = f", revolved by {revolve_step} slot(s), mode {revolve_mode}" if revolve_step else ""
    print(f"inference: {pred.samples} samples in {pred.seconds:.1f} s = {pred.samples_per_s:.2f} samples/s, "
          f"{pred.boxes} boxes ({req.checkpoint.preset} step {ev.step}, {req.weights} weights{view})")
    if ev.result is not None:
        for w in ev.result.warnings:
            print(f"warning: {w}")
        print_report(ev.result)
    print(f"wrote {', '.join(names)} to {folder.path}")

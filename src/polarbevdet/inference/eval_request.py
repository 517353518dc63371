"""`polarbev eval --checkpoint` as a typed request: every option checked before the model is built.

    build_checkpoint_eval_request(options) -> CheckpointEvalRequest (files present, the detection config and the
        distance bins parsed, the dataroot and version resolved, the device usable, the split's info file found,
        a rig the revolving test can turn, the checkpoint readable, a field of view its grid can give)
    run_checkpoint_eval_request(request, out_dir) -> `inference.evaluate_checkpoint.CheckpointEval`

The CLI (`polarbevdet_cli.evaluate_checkpoint`) builds the request, runs it inside its `OutputFolder` and prints.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from polarbevdet.errors import UserError


@dataclass
class CheckpointEvalRequest:
    checkpoint: Any  # polarbevdet.checkpoint.Checkpoint (loaded)
    checkpoint_path: Path  # as given (a file or a run directory)
    infos: Path  # the --infos folder or file as given
    info_file: Path  # the split's info file
    dataroot: Path
    version: str
    split: str
    split_file: Path | None = None
    batch_size: int = 4
    device: str | None = None
    use_ema: bool = True
    format_only: bool = False
    distance_bins: Sequence[float] | None = None
    detection_cfg: Any = None  # eval.config.DetectionConfig
    revolve_step: int = 0
    revolve_mode: str = "rig"
    eval_fov: Any = None  # None, an eval.fov.FieldOfView or eval.fov.GRID

    @property
    def weights(self) -> str:
        return "EMA" if self.use_ema and self.checkpoint.has_ema() else "raw"


def build_checkpoint_eval_request(*, checkpoint: str | os.PathLike, infos: str | os.PathLike | None,
                                  dataroot: str | os.PathLike | None, version: str | None, split: str,
                                  split_file: str | os.PathLike | None = None, distance_bins: str | None = None,
                                  config: str | os.PathLike | None = None, batch_size: int = 4,
                                  format_only: bool = False, use_ema: bool = True, revolve_step: int = 0,
                                  device: str | None = None, revolve_mode: str = "rig", eval_fov=None,
                                  warn=None) -> CheckpointEvalRequest:
    """The options of `eval --checkpoint` -> a validated request; one-line `UserError`s naming the option.
    `warn(line)` receives the note of a torn newest checkpoint skipped in a run directory."""
    from polarbevdet.checkpoint import resolve_checkpoint
    from polarbevdet.data.infofiles.locate import locate_info_file
    from polarbevdet.data.nuscenes.dataroot import resolve_dataroot
    from polarbevdet.eval.config import DetectionConfig
    from polarbevdet.eval.distance import parse_distance_bins
    from polarbevdet.utils.checks import existing_file, positive_int
    from polarbevdet.utils.device import resolve_device

    if infos is None:
        raise UserError("--checkpoint needs --infos: the prepare-data folder of the split to run on")
    positive_int("--batch-size", batch_size)
    sf = existing_file(split_file, option="--split-file", what="split file") if split_file is not None else None
    cfg_file = existing_file(config, option="--config", what="config file") if config is not None else None
    detection_cfg = DetectionConfig.load(cfg_file) if cfg_file is not None else DetectionConfig.default()
    bins = parse_distance_bins(distance_bins) if distance_bins is not None else None
    root, ver = resolve_dataroot(dataroot, version)
    resolve_device(device)
    info_file = locate_info_file(infos, split, dataroot=root, version=ver, split_file=sf)
    if revolve_step:  # a rig the revolving test cannot turn by one slot: one line before any inference
        from polarbevdet.data.infofiles.infos import load_infos
        from polarbevdet.inference.revolve import infos_rig

        infos_rig(load_infos(info_file))
    ckpt_path = Path(checkpoint)
    ckpt = resolve_checkpoint(ckpt_path)  # a missing or corrupt checkpoint: one line, nothing written
    if ckpt.skipped_note() and warn is not None:  # a torn newest checkpoint of a run directory: then the older one
        warn(f"--checkpoint {ckpt_path}: {ckpt.skipped_note()}")
    if eval_fov is not None:
        from polarbevdet.eval.fov import GRID, grid_fov

        if eval_fov == GRID:  # a Cartesian checkpoint: one line now, not after the inference
            grid_fov(ckpt.model_config().grid.build(), source=f"the grid of checkpoint {ckpt_path}")
    return CheckpointEvalRequest(
        checkpoint=ckpt, checkpoint_path=ckpt_path, infos=Path(infos), info_file=info_file, dataroot=root,
        version=ver, split=split, split_file=sf, batch_size=batch_size, device=device, use_ema=use_ema,
        format_only=format_only, distance_bins=bins, detection_cfg=detection_cfg, revolve_step=revolve_step,
        revolve_mode=revolve_mode, eval_fov=eval_fov)


def run_checkpoint_eval_request(req: CheckpointEvalRequest, out_dir: str | os.PathLike):
    """Inference and the metric of the request into `out_dir` (`evaluate_checkpoint`)."""
    from polarbevdet.inference.evaluate_checkpoint import evaluate_checkpoint

    return evaluate_checkpoint(checkpoint=req.checkpoint, infos=req.infos, dataroot=req.dataroot,
                               version=req.version, split=req.split, split_file=req.split_file, out_dir=out_dir,
                               batch_size=req.batch_size, device=req.device, use_ema=req.use_ema,
                               format_only=req.format_only, distance_bins=req.distance_bins,
                               detection_cfg=req.detection_cfg, revolve_step=req.revolve_step,
                               revolve_mode=req.revolve_mode, eval_fov=req.eval_fov)


__all__ = ["CheckpointEvalRequest", "build_checkpoint_eval_request", "run_checkpoint_eval_request"]

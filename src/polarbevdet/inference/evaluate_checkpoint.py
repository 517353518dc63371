"""`polarbev eval --checkpoint`: inference from a trained checkpoint into `results_nusc.json`, then the metric.

    checkpoint ─► inference.predict (batched / sequential, optional revolve) ─► DIR/results_nusc.json
               ─► eval.evaluate.evaluate_results (the same code path as `eval --results`) ─► report

The caller gives the (staging) output folder; the report files are written by `eval.report.write_report`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import torch

from polarbevdet.data.infofiles.locate import locate_info_file
from polarbevdet.inference.predict import PredictSummary, load_model_for_inference, predict_to_results

RESULTS_NAME = "results_nusc.json"


@dataclass
class CheckpointEval:
    prediction: PredictSummary
    result: object | None  # polarbevdet.eval.evaluate.EvalResult, None with format_only
    checkpoint_path: Path
    preset: str
    step: int
    revolve_step: int
    revolve_mode: str = "rig"
    model_config: object | None = None  # the checkpoint's ModelConfig (grid.kind: polar or cartesian)


def split_file_of_infos(records, split: str, *, dataroot, version: str, given, folder: Path) -> tuple[object, str | None]:
    """(the split file to score `split` with, a note): `given`, or, when `split` is neither a predefined nuScenes split
    nor a name of <version>/splits.json, a file written to `folder` from the scenes the info file recorded for it
    (prepare-data --split-file F stores them in its meta), so `eval --checkpoint` needs no second --split-file."""
    import json

    from polarbevdet.data.nuscenes.splits import parse_split_mapping, version_splits_file
    from polarbevdet.data.nuscenes.tables import read_json_file
    from polarbevdet.data.nuscenes.splits import OFFICIAL_SPLIT_VERSION_SUFFIX

    if given is not None or split in OFFICIAL_SPLIT_VERSION_SUFFIX:
        return given, None
    f = version_splits_file(dataroot, version)
    if f.is_file() and split in parse_split_mapping(read_json_file(f, "splits file"), str(f)):
        return None, None
    meta = getattr(records, "meta", {}) or {}
    scenes = meta.get("scenes")
    if meta.get("split") != split or not scenes:
        return None, None  # the metric's own one-line error names the split and where it looked
    path = folder / "split_of_infos.json"
    path.write_text(json.dumps({split: list(scenes)}))
    return path, (f"split {split!r} is not defined for {version}: scored the {len(scenes)} scene(s) its info file "
                  f"recorded (prepare-data --split-file); pass --split-file to score another definition")


def evaluate_checkpoint(
    *,
    checkpoint,  # a path (file or run directory) or a loaded engine.checkpoint.Checkpoint
    infos: str | os.PathLike,
    dataroot: str | os.PathLike,
    version: str,
    split: str,
    out_dir: str | os.PathLike,
    split_file: str | os.PathLike | None = None,
    batch_size: int = 4,
    device: str | None = None,
    use_ema: bool = True,
    format_only: bool = False,
    distance_bins: Sequence[float] | None = None,
    detection_cfg=None,
    revolve_step: int = 0,
    workers: int = 1,
    results_name: str = RESULTS_NAME,
    revolve_mode: str = "rig",
    progress: bool = True,
    eval_fov=None,
) -> CheckpointEval:
    """Inference of `checkpoint` on `split` into out_dir/results_name, then the metric (not with format_only).
    revolve_step K > 0: the revolving test (`inference.revolve`; `revolve_mode` "rig" or "slots"). `eval_fov`: a
    `eval.fov.FieldOfView`, or `eval.fov.GRID` for the checkpoint's own grid (`eval.fov.resolve_eval_fov`)."""
    from polarbevdet.data.infofiles.infos import load_infos
    from polarbevdet.utils.device import resolve_device
    from polarbevdet.eval.evaluate import evaluate_results

    dev = resolve_device(device)
    info_file = locate_info_file(infos, split, dataroot=dataroot, version=version, split_file=split_file)
    model, cfg, ckpt = load_model_for_inference(checkpoint, device=dev, use_ema=use_ema)
    records = load_infos(info_file)
    out_path = Path(out_dir) / results_name
    threads = torch.get_num_threads()
    pred = predict_to_results(model=model, cfg=cfg, records=records, dataroot=dataroot, out_path=out_path,
                              batch_size=batch_size, workers=workers, device=dev, revolve_step=revolve_step,
                              revolve_mode=revolve_mode, progress=progress)
    torch.set_num_threads(threads)
    result = None
    if not format_only:
        import tempfile

        with tempfile.TemporaryDirectory(prefix="polarbev-split.") as tmp:
            # prepare-data --split-file F wrote this info file; without F here, its own scene list is the split
            own, note = split_file_of_infos(records, split, dataroot=dataroot, version=version, given=split_file,
                                            folder=Path(tmp))
            from polarbevdet.eval.fov import resolve_eval_fov

            fov = resolve_eval_fov(eval_fov, grid=cfg.grid.build(), camera_centre=cfg.data.align_camera_center,
                                   records=records, source=f"the grid of checkpoint {ckpt.path}")
            result = evaluate_results(out_path, dataroot=dataroot, version=version, split=split, split_file=own,
                                      cfg=detection_cfg, distance_bins=distance_bins, fov=fov)
        if note:
            result.warnings.insert(0, note)
        # which weights were scored: metrics_summary.json's meta and the printed table say it
        result.summary.setdefault("meta", {})["checkpoint"] = ckpt.source(ema=use_ema)
    return CheckpointEval(prediction=pred, result=result, checkpoint_path=ckpt.path, preset=ckpt.preset,
                          step=ckpt.step, revolve_step=revolve_step, revolve_mode=revolve_mode, model_config=cfg)

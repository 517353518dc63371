"""`polarbev eval --onnx`: an exported graph over a split in ONNX Runtime -> results_nusc.json -> the metric.

    export.json (its model_config) ─► DetectionDataset(train=False) ─► batches of the graph's size (padded)
    ─► OnnxDetector.run (temporal graphs: scene by scene, the memory carried through the graph's outputs)
    ─► decode_numpy ─► inference.results (BEV → key ego → global) ─► results_nusc.json ─► eval.evaluate

The data pipeline, the batching (`InferenceBatchSampler`; temporal: `SequenceBatchSampler`, one scene per slot) and
the results export are those of `eval --checkpoint` (`inference.predict`); only the network and the decoding
differ. A fixed-geometry graph is checked against each frame's calibration: frames whose pix_T_cam, post_T_img or
bev_T_cam differ from the baked ones by more than 1e-6 are counted and reported (their BEV cells are the baked
calibration's, which costs accuracy).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from polarbevdet.deploy.decode_numpy import decode_maps
from polarbevdet.deploy.frames import batch_to_frame, pad_frame
from polarbevdet.deploy.onnx_runtime import OnnxDetector

CALIBRATION_TOLERANCE = 1e-6


@dataclass
class OnnxPrediction:
    results_path: Path
    samples: int
    seconds: float
    boxes: int
    threads: int | None
    recalibrated: list[str] = field(default_factory=list)  # fixed geometry: samples of another calibration

    @property
    def samples_per_s(self) -> float:
        return self.samples / max(1e-9, self.seconds)


def _calibration_differs(frame: dict[str, np.ndarray], fixed: dict[str, Any], n: int) -> np.ndarray:
    """(n,) bool: the frame's samples whose geometry is not the baked calibration."""
    out = np.zeros(n, dtype=bool)
    for key in ("pix_T_cam", "post_T_img", "bev_T_cam"):
        baked = np.asarray(fixed[key], dtype=np.float64)  # B, N, ., .
        out |= (np.abs(frame[key][:n] - baked[:n]) > CALIBRATION_TOLERANCE).reshape(n, -1).any(axis=1)
    return out


def predict_onnx_to_results(*, detector: OnnxDetector, records: Sequence, dataroot: str | os.PathLike,
                            out_path: str | os.PathLike, workers: int = 1, progress: bool = True) -> OnnxPrediction:
    """Run `detector` over `records` and write the nuScenes results JSON to `out_path` (atomically)."""
    import torch

    from polarbevdet.data.loading.dataset import DetectionDataset, collate
    from polarbevdet.inference.predict import inference_batches
    from polarbevdet.inference.results import batch_to_nuscenes, write_results
    from polarbevdet.model.config import config_from_dict
    from polarbevdet.utils.progress import progress as progress_bar

    spec = detector.spec
    cfg = config_from_dict(spec.doc["model_config"])
    temporal = detector.is_temporal
    dataset = DetectionDataset(records, dataroot=dataroot, cfg=cfg, train=False, with_depth=False)
    sampler = inference_batches(dataset, batch_size=detector.batch, temporal=temporal)
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, collate_fn=collate, num_workers=workers)
    per_sample: dict[str, list[dict[str, Any]]] = {}
    recalibrated: list[str] = []
    memory = None
    n_boxes = 0
    t0 = time.perf_counter()
    iterator = progress_bar(loader, total=len(sampler), description="inference (ONNX Runtime)") if progress else loader
    for batch in iterator:
        frame, n = pad_frame(batch_to_frame(batch, temporal=temporal), detector.batch)
        if spec.fixed_geometry is not None:
            differs = _calibration_differs(frame, spec.fixed_geometry, n)
            recalibrated += [t for t, d in zip(batch.sample_tokens, differs) if d]
        maps, memory = detector.run(frame, memory)
        dets = decode_maps(maps, detector.grid, detector.decoding)[:n]
        out = batch_to_nuscenes(dets, sample_tokens=batch.sample_tokens, ego_T_bev=batch.ego_T_bev,
                                global_T_ego=batch.global_T_ego)
        for token, boxes in out.items():
            per_sample[token] = boxes
            n_boxes += len(boxes)
    seconds = time.perf_counter() - t0
    write_results(out_path, per_sample)
    threads = detector.session.get_session_options().intra_op_num_threads or None
    return OnnxPrediction(results_path=Path(out_path), samples=len(per_sample), seconds=seconds, boxes=n_boxes,
                          threads=threads, recalibrated=recalibrated)


@dataclass
class OnnxEval:
    prediction: OnnxPrediction
    result: object | None  # eval.evaluate.EvalResult; None with format_only
    spec: Any


def evaluate_onnx(*, onnx: str | os.PathLike, infos: str | os.PathLike, dataroot: str | os.PathLike, version: str,
                  split: str, out_dir: str | os.PathLike, split_file: str | os.PathLike | None = None,
                  format_only: bool = False, distance_bins: Sequence[float] | None = None, detection_cfg=None,
                  workers: int = 1, threads: int | None = None, results_name: str = "results_nusc.json",
                  progress: bool = True, eval_fov=None) -> OnnxEval:
    """Inference of the exported graph `onnx` on `split` into out_dir/results_name, then the metric (the report of
    `eval --checkpoint`; metrics_summary.json's meta names the graph). `eval_fov`: as `eval --checkpoint`
    (`eval.fov.resolve_eval_fov`; GRID = the export's grid about its BEV origin)."""
    from polarbevdet.data.infofiles.infos import load_infos
    from polarbevdet.eval.evaluate import evaluate_results
    from polarbevdet.data.infofiles.locate import locate_info_file

    info_file = locate_info_file(infos, split, dataroot=dataroot, version=version, split_file=split_file)
    detector = OnnxDetector(onnx, threads=threads)
    out_path = Path(out_dir) / results_name
    records = load_infos(info_file)
    pred = predict_onnx_to_results(detector=detector, records=records, dataroot=dataroot,
                                   out_path=out_path, workers=workers, progress=progress)
    result = None
    if not format_only:
        from polarbevdet.eval.fov import resolve_eval_fov
        from polarbevdet.model.config import config_from_dict

        camera_centre = config_from_dict(detector.spec.doc["model_config"]).data.align_camera_center
        fov = resolve_eval_fov(eval_fov, grid=detector.spec.grid(), camera_centre=camera_centre, records=records,
                               source=f"the grid of {detector.spec.model_path}")
        result = evaluate_results(out_path, dataroot=dataroot, version=version, split=split, split_file=split_file,
                                  cfg=detection_cfg, distance_bins=distance_bins, fov=fov)
        result.summary.setdefault("meta", {})["onnx"] = detector.spec.source()
    return OnnxEval(prediction=pred, result=result, spec=detector.spec)

"""What `visualize` draws for one key frame: its sample record, GT and predictions, all in the key ego frame.

- Samples: `--sample TOKEN` or `--scene NAME` -> `SampleRecord`s of the data layer (`load_samples`: cameras at
  their own ego poses, GT of the 10 classes already in the key frame's ego frame).
- Predictions: a nuScenes results file (`--results`, or written by `predict_records` from a checkpoint:
  inference of exactly the drawn key frames, the data layer's records as the model's input), validated by
  the metric's loader (`eval.results.load_results`: one
  line per violation, every drawn sample must have an entry, no token unknown to the dataroot), global-frame
  boxes mapped to ego with `inv(global_T_ego)` of the sample (`data.augment.transform_boxes`, as the results
  writer maps ego -> global), then kept when `detection_score >= score_thr`.
Boxes are (x, y, z, l, w, h, yaw) rows, centre = geometric centre (docs/conventions.md).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from polarbevdet.data.loading.augment import transform_boxes
from polarbevdet.data.infofiles.records import SampleRecord
from polarbevdet.data.nuscenes.tables import NuScenesTables
from polarbevdet.errors import UserError
from polarbevdet.geometry.transforms import invert_transform, quat_to_matrix


@dataclass
class SampleView:
    record: SampleRecord
    gt: np.ndarray  # M, 7  ego boxes
    gt_labels: np.ndarray  # M int64  index into DETECTION_CLASSES
    gt_scored: np.ndarray  # M bool  has LiDAR or radar points (the metric keeps it)
    pred: np.ndarray  # P, 7  ego boxes with score >= the threshold
    pred_labels: np.ndarray  # P int64
    pred_scores: np.ndarray  # P


def select_records(*, dataroot: str | os.PathLike, version: str, sample: str | None = None,
                   scene: str | None = None) -> tuple[NuScenesTables, list[SampleRecord]]:
    """The key frames to draw: one sample, or every key frame of a scene in time order."""
    from polarbevdet.data.nuscenes.samples import load_samples

    if (sample is None) == (scene is None):
        raise UserError("give exactly one of --sample TOKEN and --scene NAME")
    tables = NuScenesTables(dataroot, version)
    where = f"{dataroot}/{version}"
    if sample is not None:
        if sample not in tables.index("sample"):
            raise UserError(f"--sample {sample}: not in the sample table of {where}")
        rec = tables.get("sample", sample)
        scene_name = tables.follow("sample", rec, "scene_token", "scene")["name"]
    else:
        names = [s["name"] for s in tables.table("scene")]
        if scene not in names:
            shown = ", ".join(names[:5]) + (", ..." if len(names) > 5 else "")
            raise UserError(f"--scene {scene}: no such scene in {where} (scenes: {shown})")
        scene_name = scene
    records = load_samples(dataroot, version, scenes=[scene_name], tables=tables)
    if sample is not None:
        records = [r for r in records if r.token == sample]
    records.sort(key=lambda r: r.timestamp)
    return tables, records


def global_to_ego(*, translation: np.ndarray, size_wlh: np.ndarray, rotation: np.ndarray,
                  global_T_ego: np.ndarray) -> np.ndarray:
    """nuScenes global boxes (P, 3), (P, 3) w-l-h, (P, 4) w-x-y-z -> (P, 7) ego boxes x, y, z, l, w, h, yaw."""
    p = translation.shape[0]
    heading = quat_to_matrix(rotation)[:, :, 0] if p else np.zeros((0, 3))  # P, 3  box +x in global
    boxes = np.zeros((p, 9))  # P, 9  x, y, z, l, w, h, yaw, vx, vy (velocity unused here)
    boxes[:, :3] = translation
    boxes[:, 3:6] = size_wlh[:, [1, 0, 2]]
    boxes[:, 6] = np.arctan2(heading[:, 1], heading[:, 0])
    return transform_boxes(boxes, invert_transform(global_T_ego))[:, :7]


def load_views(*, records: Sequence[SampleRecord], tables: NuScenesTables, results: str | os.PathLike | None,
               score_thr: float, label: str = "") -> list[SampleView]:
    """GT (+ predictions of `results`, validated against the dataroot) of each record, in the ego frame.

    `label`: what the drawn key frames are called in messages, e.g. "scene scene-0061" -> "sample T of the
    drawn scene scene-0061 has no entry in 'results'"."""
    from polarbevdet.eval.results import load_results

    tokens = [r.token for r in records]
    preds = None
    if results is not None:
        if not Path(results).is_file():
            raise UserError(f"--results {results}: file not found")
        preds = load_results(results, split_tokens=tokens, known_tokens=tables.index("sample"), predefined=False,
                             scope=f"the drawn {label}" if label else "the drawn key frames")
        pos = {t: i for i, t in enumerate(preds.sample_tokens)}
    views = []
    for r in records:
        g = r.gt
        gt = np.concatenate([g.center_ego, g.size_lwh, g.yaw_ego[:, None]], axis=1)  # M, 7
        pred, plab, psc = np.zeros((0, 7)), np.zeros(0, np.int64), np.zeros(0)
        if preds is not None:
            b = preds.boxes.subset((preds.boxes.sample == pos[r.token]) & (preds.boxes.score >= score_thr))
            pred = global_to_ego(translation=b.translation, size_wlh=b.size, rotation=b.rotation,
                                 global_T_ego=r.global_T_ego)
            plab, psc = b.label, b.score
        views.append(SampleView(record=r, gt=gt, gt_labels=np.asarray(g.labels), gt_scored=g.num_points > 0,
                                pred=pred, pred_labels=plab, pred_scores=psc))
    return views


def predict_records(*, checkpoint, records: Sequence[SampleRecord], dataroot: str | os.PathLike,
                    out_path: str | os.PathLike, batch_size: int = 4, device: str | None = None) -> Path:
    """Inference of `checkpoint` (a path or a loaded `engine.checkpoint.Checkpoint`) on exactly these key
    frames (`inference.predict`; a temporal model runs each scene in time order, its memory starting at the
    first drawn frame) -> the nuScenes results JSON `out_path`."""
    import torch

    from polarbevdet.utils.device import resolve_device
    from polarbevdet.inference.predict import load_model_for_inference, predict_to_results

    dev = resolve_device(device)
    model, cfg, _ = load_model_for_inference(checkpoint, device=dev)
    threads = torch.get_num_threads()
    try:
        predict_to_results(model=model, cfg=cfg, records=list(records), dataroot=dataroot, out_path=out_path,
                           batch_size=batch_size, device=dev)
    finally:
        torch.set_num_threads(threads)
    return Path(out_path)

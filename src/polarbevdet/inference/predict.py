"""Checkpoint → batched inference over an info file → a nuScenes results JSON (the official submission format).

    checkpoint (file or run dir) ─► model config + weights (EMA by default) ─► BEVDetector.eval()
    infos_<split>.npz ─► DetectionDataset(train=False) ─► batches ─► predict ─► BEV boxes
    ─► inference.results (BEV → key ego → global) ─► results_nusc.json (atomic)

Single-frame models run batches of consecutive samples. Temporal models run every scene in time order
with the memory carried, one scene per batch slot (`polarbevdet.data.loading.sequence_sampler`, eval mode).
`revolve_step` / `revolve_mode` run the revolving test (`polarbevdet.inference.revolve`): every batch, every
frame of a temporal model included, is revolved before the model and its predictions are turned back before
export. The lower-level hooks: `camera_permutation` feeds camera image perm[j] at slot j (slot calibration);
`transform_predictions(det, i)` maps each sample's BEV boxes before export.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import torch



@dataclass
class PredictSummary:
    results_path: Path
    samples: int
    seconds: float
    boxes: int

    @property
    def samples_per_s(self) -> float:
        return self.samples / max(1e-9, self.seconds)


def load_model_for_inference(checkpoint: "str | os.PathLike | Checkpoint", *, device: torch.device, use_ema: bool = True):
    """(model in eval mode on `device`, its ModelConfig, the Checkpoint); `checkpoint` may be already loaded."""
    import dataclasses

    from polarbevdet.checkpoint import Checkpoint, resolve_checkpoint
    from polarbevdet.model.detector import build_model

    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else resolve_checkpoint(checkpoint, map_location="cpu")
    cfg = ckpt.model_config()
    build_cfg = dataclasses.replace(cfg, image_encoder=dataclasses.replace(cfg.image_encoder, pretrained=None))
    model = build_model(build_cfg)
    from polarbevdet.model.weights import load_weights

    load_weights(model, ckpt.weights(ema=use_ema), source=f"{ckpt.path} (preset {ckpt.preset})")
    return model.to(device).eval(), cfg, ckpt


def inference_batches(dataset, *, batch_size: int, temporal: bool) -> Any:
    """The batch sampler of inference: consecutive samples, or (temporal) one scene per slot in time order. Shared
    with the ONNX Runtime path (`deploy.predict_onnx`)."""
    from polarbevdet.data.loading.samplers import InferenceBatchSampler

    if temporal:
        from polarbevdet.data.loading.sequence_sampler import SequenceBatchSampler

        return SequenceBatchSampler(dataset.samples, batch_size=batch_size, train=False)
    return InferenceBatchSampler(order=range(len(dataset)), batch_size=batch_size)


def predict_to_results(
    *,
    model: torch.nn.Module,
    cfg,
    records: Sequence,
    dataroot: str | os.PathLike,
    out_path: str | os.PathLike,
    batch_size: int = 4,
    workers: int = 1,
    device: torch.device | None = None,
    camera_permutation: Sequence[int] | None = None,
    transform_predictions: Callable[[Any, int], Any] | None = None,
    progress: bool = True,
    revolve_step: int = 0,
    revolve_mode: str = "rig",
) -> PredictSummary:
    """Run `model` over `records` and write the nuScenes results JSON to `out_path` (atomically)."""
    from polarbevdet.data.loading.dataset import DetectionDataset, collate
    from polarbevdet.inference.results import batch_to_nuscenes, write_results
    from polarbevdet.utils.progress import progress as progress_bar

    from polarbevdet.utils.checks import positive_int

    positive_int("--batch-size", batch_size)
    device = device or next(model.parameters()).device
    dataset = DetectionDataset(records, dataroot=dataroot, cfg=cfg, train=False, with_depth=False)
    temporal = bool(getattr(model, "is_temporal", False))
    sampler = inference_batches(dataset, batch_size=batch_size, temporal=temporal)
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, collate_fn=collate, num_workers=workers,
                                         pin_memory=device.type == "cuda")
    per_sample: dict[str, list[dict[str, Any]]] = {}
    memory = None
    t0 = time.perf_counter()
    n_boxes = 0
    model.eval()
    with torch.no_grad():
        iterator = progress_bar(loader, total=len(sampler), description="inference") if progress else loader
        for batch in iterator:
            if camera_permutation is not None:
                from polarbevdet.inference.revolve import permute_cameras

                batch = permute_cameras(batch, camera_permutation)
            if revolve_step:
                from polarbevdet.inference.revolve import revolve_batch, unrevolve_detections

                batch, centers = revolve_batch(batch, k=revolve_step, mode=revolve_mode)  # ego_T_bev unchanged
            batch = batch.to(device)
            if temporal:
                if memory is not None and memory.batch_size > len(batch.sample_tokens):
                    memory = memory.select(slice(0, len(batch.sample_tokens)))  # the last sequences ended
                dets, memory = model.predict_step(batch, memory=memory)
            else:
                dets = model.predict(batch)
            if revolve_step:
                dets = unrevolve_detections([d.to("cpu") for d in dets], k=revolve_step, centers=centers,
                                            num_cameras=batch.geometry.num_cameras)  # one slot = 360° / N
            if transform_predictions is not None:
                dets = [transform_predictions(d, i) for i, d in enumerate(dets)]
            out = batch_to_nuscenes(dets, sample_tokens=batch.sample_tokens, ego_T_bev=batch.ego_T_bev,
                                    global_T_ego=batch.global_T_ego)
            for token, boxes in out.items():
                per_sample[token] = boxes
                n_boxes += len(boxes)
    seconds = time.perf_counter() - t0
    write_results(out_path, per_sample)
    return PredictSummary(results_path=Path(out_path), samples=len(per_sample), seconds=seconds, boxes=n_boxes)

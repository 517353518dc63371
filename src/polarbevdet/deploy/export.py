"""`polarbev export`: a checkpoint -> DIR/model.onnx + DIR/export.json, verified in ONNX Runtime.

    checkpoint ─► model (EMA weights by default, eval) ─► ExportGraph (deploy.graph) ─► torch.onnx.export
      (the TorchScript exporter, dynamo=False, static shapes) ─► onnx.checker (full check) ─► ONNX Runtime on
      the example frames against the model's own forward ─► export.json (deploy.spec)

Example frames: with `infos` the test-time frames of one sample of the split (its scene's next key frame as the
second frame of a temporal model), else the reference nuScenes rig (`frustum.reference_rig_geometry`) with
random images and a small ego motion. `fixed_geometry` bakes the view transformer's cells of the first example
frame's calibration (it needs `infos`: a calibration must be named). The verification runs every example frame
(a temporal model streams its memory through the graph's outputs) and fails, writing nothing, when a head map
differs from the model's by more than 1e-3 × max(1, |map|).

Why the TorchScript exporter: it exists in every torch this package supports (≥ 2.1, deprecated but present in
2.13), needs no onnxscript, lets `deploy.pooling` emit ScatterND(reduction="add") directly through an
`autograd.Function.symbolic`, and names every node after its module (`/model/image_encoder/...`), which
`scripts/bench_inference.py` uses to attribute ONNX Runtime's profile to the model's stages.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from polarbevdet.deploy.extra import require
from polarbevdet.deploy.export_errors import failing_module
from polarbevdet.deploy.frames import batch_to_frame
from polarbevdet.deploy.graph import HEAD_OUTPUTS, ExportGraph, graph_inputs, graph_outputs
from polarbevdet.deploy.spec import MODEL_NAME, SPEC_NAME, grid_dict, write_spec
from polarbevdet.errors import UserError

MIN_OPSET = 16  # GridSample, ScatterND(reduction="add")
DEFAULT_OPSET = 17
VERIFY_TOLERANCE = 1e-3  # × max(1, max |map|): an export that misses it is refused


def max_opset() -> int:
    """The highest opset the TorchScript exporter of this torch writes."""
    from torch.onnx import _constants

    return int(getattr(_constants, "ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET", getattr(_constants, "ONNX_MAX_OPSET", 17)))


def check_export_options(*, opset: int, batch: int, fixed_geometry: bool, infos: Any) -> None:
    """The export's options, before anything slow (one UserError line each)."""
    if not MIN_OPSET <= opset <= max_opset():
        raise UserError(f"--opset {opset}: expected {MIN_OPSET}..{max_opset()} (GridSample and ScatterND with "
                        f"reduction 'add' need opset {MIN_OPSET}; torch {torch.__version__} writes at most "
                        f"{max_opset()})")
    from polarbevdet.utils.checks import positive_int

    positive_int("--batch", batch)
    if fixed_geometry and infos is None:
        raise UserError("--fixed-geometry needs --infos and --split: the calibration to bake is that of a sample")


@dataclass
class ExportResult:
    model_path: Path
    spec_path: Path
    seconds: float
    megabytes: float
    max_abs_diff: dict[str, float]
    frames: int
    doc: dict[str, Any]


# ------------------------------------------------------------------------------------------------- frames
def rig_frames(cfg, batch: int, frames: int, seed: int = 0) -> list:
    """`frames` consecutive batches on the reference nuScenes rig at the config's image size: random images, the ego
    moving 1.5 m and 2° per frame, 0.5 s apart, the first starting a sequence."""
    from polarbevdet.data.loading.batch import Batch
    from polarbevdet.model.frustum import reference_rig_geometry

    gen = torch.Generator().manual_seed(seed)
    geometry = reference_rig_geometry(batch, image_size=tuple(cfg.data.image_size))
    out = []
    for i in range(frames):
        pose = torch.eye(4, dtype=torch.float64).repeat(batch, 1, 1)  # B, 4, 4  moving 1.5 m and 2° per frame
        angle = torch.tensor(0.035 * i, dtype=torch.float64)
        pose[:, 0, 0], pose[:, 0, 1], pose[:, 1, 0], pose[:, 1, 1] = angle.cos(), -angle.sin(), angle.sin(), angle.cos()
        pose[:, 0, 3] = 1.5 * i
        images = torch.randn((batch, geometry.num_cameras, 3, *cfg.data.image_size), generator=gen)
        out.append(Batch(images=images, geometry=geometry, global_T_bev=pose,
                         timestamps=torch.full((batch,), 1_000_000 + 500_000 * i, dtype=torch.int64),
                         sequence_start=torch.full((batch,), i == 0, dtype=torch.bool)))
    return out


def _info_frames(cfg, records, dataroot, sample: str | None, batch: int, frames: int) -> tuple[list, str]:
    from polarbevdet.data.loading.dataset import DetectionDataset, SampleKey, collate

    if len(records) == 0:
        raise UserError("--infos: the split has no samples")
    tokens = list(records.tokens) if hasattr(records, "tokens") else [r.token for r in records]
    if sample is None:
        index = 0
    elif sample in tokens:
        index = tokens.index(sample)
    else:
        raise UserError(f"--sample {sample}: not a sample of the split")
    chain = [records[index]]
    while len(chain) < frames and chain[-1].next in tokens:
        chain.append(records[tokens.index(chain[-1].next)])
    while len(chain) < frames:  # a one-frame scene: the frame again, half a second later
        chain.append(chain[-1])
    dataset = DetectionDataset(chain, dataroot=dataroot, cfg=cfg, train=False, with_depth=False)
    out = []
    for i in range(frames):
        batch_frames = collate([dataset[SampleKey(index=i, epoch=0, sequence_start=i == 0)]] * batch)
        if i and chain[i] is chain[i - 1]:
            batch_frames.timestamps = batch_frames.timestamps + 500_000 * i
        out.append(batch_frames)
    return out, chain[0].token


# --------------------------------------------------------------------------------------------------- export
def _graph_args(frame: dict, specs) -> tuple[torch.Tensor, ...]:
    """The trace's example inputs: the frame's tensors, zeros for the memory (the first frame starts a sequence)."""
    return tuple(torch.from_numpy(frame[s.name]) if s.name in frame
                 else torch.zeros(s.shape, dtype=getattr(torch, s.dtype)) for s in specs)


def _export(graph: ExportGraph, args: tuple, path: Path, *, opset: int, inputs, outputs) -> None:
    onnx = require("onnx", command="polarbev export")
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the exporter's deprecation and tracer warnings
            torch.onnx.export(graph, args, str(path), dynamo=False, opset_version=opset, do_constant_folding=True,
                              input_names=[s.name for s in inputs], output_names=[s.name for s in outputs])
    except UserError:
        raise
    except Exception as exc:  # noqa: BLE001 - name the module that does not export, in one line
        raise UserError(f"cannot export {failing_module(graph, args, opset, exc)}") from None
    _zeros_as_constant_of_shape(onnx, path)
    try:
        onnx.checker.check_model(str(path), full_check=True)
    except Exception as exc:  # noqa: BLE001
        raise UserError(f"the exported graph fails onnx.checker ({str(exc).strip().splitlines()[0][:200]})") from None


def _zeros_as_constant_of_shape(onnx, path: Path, min_bytes: int = 1 << 20) -> None:
    """Replace every all-zero float constant of at least `min_bytes` (the exporter folds `torch.zeros` of the splat's
    A matrix into one: 264 MiB for the paper grid) by a ConstantOfShape node: the file keeps weights only."""
    import numpy as np
    from onnx import helper, numpy_helper

    model = onnx.load(str(path))
    graph = model.graph
    changed = False

    def zeros(t) -> bool:
        size = int(np.prod(t.dims)) if t.dims else 1
        return size * 4 >= min_bytes and t.data_type == onnx.TensorProto.FLOAT and not np.any(numpy_helper.to_array(t))

    def replacement(name: str, dims) -> tuple:
        shape = helper.make_tensor(name + "_shape", onnx.TensorProto.INT64, [len(dims)], list(dims))
        zero = helper.make_tensor("value", onnx.TensorProto.FLOAT, [1], [0.0])
        return shape, helper.make_node("ConstantOfShape", [shape.name], [name], value=zero, name=name + "_zeros")

    for init in list(graph.initializer):
        if zeros(init):
            shape, node = replacement(init.name, init.dims)
            graph.initializer.remove(init)
            graph.initializer.append(shape)
            graph.node.insert(0, node)
            changed = True
    for node in list(graph.node):
        if node.op_type == "Constant" and len(node.attribute) == 1 and node.attribute[0].name == "value" \
                and zeros(node.attribute[0].t):
            shape, new = replacement(node.output[0], node.attribute[0].t.dims)
            graph.initializer.append(shape)
            position = list(graph.node).index(node)
            graph.node.remove(node)
            graph.node.insert(position, new)
            changed = True
    if changed:
        onnx.save(model, str(path))


def _verify(model, frames: list, onnx_path: Path, *, temporal: bool, with_depth: bool) -> dict[str, float]:
    """Max |ONNX Runtime − model| per head map (and depth) over the frames, the memory streamed; refuses misses."""
    from polarbevdet.deploy.onnx_runtime import OnnxDetector

    detector = OnnxDetector(onnx_path)
    worst = {name: 0.0 for name in HEAD_OUTPUTS + (("depth",) if with_depth else ())}
    memory_t = memory_o = None
    with torch.no_grad():
        for batch in frames:
            ref = model(batch, memory=memory_t) if temporal else model(batch)
            memory_t = ref.memory
            maps, memory_o = detector.run(batch_to_frame(batch, temporal=temporal), memory_o)
            want = {**ref.head_out, **({"depth": ref.depth_probs} if with_depth else {})}
            for name in worst:
                r = want[name].float().numpy()
                diff = float(abs(maps[name] - r).max())
                worst[name] = max(worst[name], diff)
                if not diff <= VERIFY_TOLERANCE * max(1.0, float(abs(r).max())):
                    raise UserError(f"the exported graph disagrees with the model on {name!r}: max |Δ| {diff:.3g} "
                                    f"(tolerance {VERIFY_TOLERANCE:g} × max(1, |map|)); nothing was written")
    return worst


def export_checkpoint(*, checkpoint, out_dir: str | os.PathLike, opset: int = DEFAULT_OPSET, batch: int = 1,
                      fixed_geometry: bool = False, with_depth: bool = False, use_ema: bool = True,
                      infos=None, dataroot: str | os.PathLike | None = None, sample: str | None = None,
                      infos_source: str | None = None) -> ExportResult:
    """Export `checkpoint` (a path or a loaded `engine.checkpoint.Checkpoint`) into `out_dir` (module docstring).
    `infos`: the records of a split (`data.infos.load_infos`) for the example frames / the fixed calibration."""
    check_export_options(opset=opset, batch=batch, fixed_geometry=fixed_geometry, infos=infos)
    require("onnx", command="polarbev export")
    require("onnxruntime", command="polarbev export")
    from polarbevdet.inference.predict import load_model_for_inference

    t0 = time.perf_counter()
    model, cfg, ckpt = load_model_for_inference(checkpoint, device=torch.device("cpu"), use_ema=use_ema)
    if model.head is None:
        raise UserError(f"{ckpt.path}: the model has no detection head (head.enabled=false): nothing to export")
    n_frames = 2 if model.is_temporal else 1
    if infos is not None:
        frames, token = _info_frames(cfg, infos, dataroot, sample, batch, n_frames)
        example = f"sample {token} of {infos_source or '--infos'}"
    else:
        frames, token, example = rig_frames(cfg, batch, n_frames), None, "reference nuScenes rig, random images"
    result = export_model(model, cfg, frames=frames, out_dir=out_dir, opset=opset, fixed_geometry=fixed_geometry,
                          with_depth=with_depth, fixed_token=token, example=example,
                          source={"preset": ckpt.preset, "checkpoint": ckpt.source(ema=use_ema)})
    result.seconds = time.perf_counter() - t0
    return result


def export_model(model, cfg, *, frames: list, out_dir: str | os.PathLike, opset: int = DEFAULT_OPSET,
                 fixed_geometry: bool = False, with_depth: bool = False, fixed_token: str | None = None,
                 example: str = "", source: dict[str, Any] | None = None) -> ExportResult:
    """Export a built model (eval mode, CPU) with its `ModelConfig`: `frames` are the example batches (the first one's
    batch size is the graph's; with `fixed_geometry` its calibration is baked), verified in ONNX Runtime."""
    check_export_options(opset=opset, batch=1, fixed_geometry=False, infos=None)
    onnx = require("onnx", command="polarbev export")
    ort = require("onnxruntime", command="polarbev export")
    t0 = time.perf_counter()
    model = model.eval()
    temporal = model.is_temporal
    batch, cameras = frames[0].geometry.batch_size, frames[0].geometry.num_cameras
    fixed_cells = model.view_transformer.cells(model.inputs.geometry(frames[0].geometry)) if fixed_geometry else None
    graph = ExportGraph(model, with_depth=with_depth, fixed_cells=fixed_cells)
    inputs = graph_inputs(model, cfg, batch, cameras)
    outputs = graph_outputs(model, cfg, batch, cameras, with_depth=with_depth)
    out_dir = Path(out_dir)
    model_path = out_dir / MODEL_NAME
    args = _graph_args(batch_to_frame(frames[0], temporal=temporal), inputs)
    _export(graph, args, model_path, opset=opset, inputs=inputs, outputs=outputs)
    source = source or {"preset": cfg.name, "checkpoint": None}
    doc = _document(model, cfg, source, opset=opset, batch=batch, cameras=cameras, inputs=inputs, outputs=outputs,
                    with_depth=with_depth, frames=frames, fixed_token=fixed_token, fixed=fixed_geometry)
    spec_path = out_dir / SPEC_NAME
    doc["verification"] = {"frames": len(frames), "example": example, "max_abs_diff": {}}
    write_spec(spec_path, doc)  # the runtime reads it back for the verification
    worst = _verify(model, frames, model_path, temporal=temporal, with_depth=with_depth)
    doc["verification"]["max_abs_diff"] = worst
    doc["versions"] = {"polarbevdet": _version(), "torch": torch.__version__, "onnx": onnx.__version__,
                       "onnxruntime": ort.__version__, "python": platform.python_version(),
                       "exporter": "torch.onnx.export(dynamo=False) (TorchScript)"}
    write_spec(spec_path, doc)
    return ExportResult(model_path=model_path, spec_path=spec_path, seconds=time.perf_counter() - t0,
                        megabytes=model_path.stat().st_size / 2**20, max_abs_diff=worst, frames=len(frames), doc=doc)


def _version() -> str:
    import polarbevdet

    return str(polarbevdet.__version__)


def _document(model, cfg, source: dict[str, Any], *, opset: int, batch: int, cameras: int, inputs, outputs,
              with_depth: bool, frames: list, fixed_token: str | None, fixed: bool) -> dict[str, Any]:
    from polarbevdet.data.classes import DETECTION_CLASSES
    from polarbevdet.model.config import config_to_dict

    head = model.head
    dec = head.decode_cfg
    temporal = None
    if model.is_temporal:
        pairs = [[s.name[len("next_"):], s.name] for s in outputs if s.name.startswith("next_")]
        temporal = {"history_frames": model.history_frames, "stereo": model.stereo is not None,
                    "align_mode": model.temporal.align_mode, "memory": pairs,
                    "protocol": "feed every next_<name> output of frame t as the <name> input of frame t + 1; "
                                "sequence_start = true at the first frame of a sequence (its memory inputs are "
                                "ignored, zeros are fine)"}
    fixed_geometry = None
    if fixed:
        g = frames[0].geometry
        fixed_geometry = {"sample_token": fixed_token, **{k: getattr(g, k).tolist()
                                                          for k in ("pix_T_cam", "post_T_img", "bev_T_cam")}}
    return {
        "model_file": MODEL_NAME,
        "preset": source["preset"],
        "checkpoint": source["checkpoint"],
        "opset": int(opset), "batch": int(batch), "cameras": int(cameras), "with_depth": bool(with_depth),
        "inputs": [s.as_dict() for s in inputs],
        "outputs": [s.as_dict() for s in outputs],
        "temporal": temporal,
        "fixed_geometry": fixed_geometry,
        "grid": grid_dict(model.view_transformer.grid),
        "classes": list(DETECTION_CLASSES),
        "image": {"size": list(cfg.data.image_size), "mean": list(cfg.data.mean), "std": list(cfg.data.std),
                  "test_resize": "resize by W / W_source, bottom crop to the size (data.augment, test mode)"},
        "decoding": {"box_coder": head.coder.kind, "score_threshold": dec.score_threshold, "top_k": dec.top_k,
                     "post_center_range": list(dec.post_center_range),
                     "nms": None if dec.nms is None else dataclasses.asdict(dec.nms)},
        "model_config": config_to_dict(cfg),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }

"""ONNX Runtime runs the exported graph as PyTorch runs the model: head maps within 1e-4 (fp32), the same decoded
boxes, temporal memory streamed through the graph's outputs (4-frame sequences), on data_samples' real frames.

Checkpoints are `noisy_checkpoint`s (perturbed weights and BatchNorm statistics): outputs spread over (0, 1) and
DCN offsets of a few pixels, so that a wrong graph shows beyond float rounding."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from conftest import DATA_SAMPLES
from deploy_cases import assert_same_detections, export_once, max_head_diff, scene_frames, stream
from noisy_checkpoints import noisy_checkpoint

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("parity")


def _setup(preset, sets, work, gain=None, **export_options):
    from polarbevdet.deploy.onnx_runtime import OnnxDetector
    from polarbevdet.inference.predict import load_model_for_inference

    ckpt = noisy_checkpoint(preset=preset, work=work, sets=tuple(sets), gain=gain)
    folder = export_once(ckpt, work, **export_options)
    model, cfg, _ = load_model_for_inference(ckpt, device=torch.device("cpu"))
    return model, cfg, OnnxDetector(folder / "model.onnx"), folder


def _ops(folder) -> dict[str, list]:
    import onnx

    out: dict[str, list] = {}
    for n in onnx.load(str(folder / "model.onnx")).graph.node:
        out.setdefault(n.op_type, []).append({a.name: onnx.helper.get_attribute_value(a) for a in n.attribute})
    return out


def _check_detections(model, ref, maps, detector) -> None:
    from polarbevdet.deploy.decode_numpy import decode_maps

    torch_dets = model.head.decode(ref.head_out)
    onnx_dets = decode_maps(maps, detector.grid, detector.decoding)
    for t, o in zip(torch_dets, onnx_dets):
        assert len(t) > 10
        swaps = assert_same_detections(t, o)
        assert swaps <= max(2, len(t) // 20), swaps  # near-tie swaps only (each checked within 1e-6)


SINGLE = {
    "tiny-polar": ("tiny-polar", ()),
    "tiny-cartesian": ("tiny-cartesian", ()),
    # DCNv2 in the depth net, SAE after the BEV encoder, the authors' zero padding at the seam
    "tiny-polar-dcn-sae-zero-seam": ("tiny-polar", ("depth.dcn=true", "sae.position=after_bev_encoder",
                                                    "grid.circular_azimuth=false")),
    "paper-r50-polar-128x352": ("paper-r50-polar", ("data.image_size=128,352",)),
}


SLOW = {"paper-r50-polar-128x352"}  # ResNet-50: ~25 s to export and verify alone, > 60 s on a loaded 2-core machine


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c in SLOW else c for c in sorted(SINGLE)])
def test_single_frame_graph_equals_the_model(case, work, data_samples_infos):
    preset, sets = SINGLE[case]
    # ResNet-50's noise alone spreads its heatmap; the tiny models get the helper's heatmap gain (x12), which would
    # scale the R50's logits (and their absolute rounding) past the 1e-4 tolerance
    model, cfg, detector, folder = _setup(preset, sets, work, gain=1.0 if preset.startswith("paper") else None)
    frames = scene_frames(cfg, data_samples_infos / "infos_val.npz", DATA_SAMPLES, 2, scene=0)
    for ref, maps, _ in stream(model, detector, frames):
        diff = max_head_diff(ref, maps)
        assert max(diff.values()) <= TOLERANCE, diff
        assert float(ref.head_out["heatmap"].std()) > 0.05  # outputs that a wrong graph would not reproduce
        _check_detections(model, ref, maps, detector)
    ops = _ops(folder)
    assert not any(a.get("reduction") not in (None, b"none", "none") for a in ops.get("ScatterND", []))
    assert any(a.get("reduction") in (b"add", "add") for a in ops["ScatterElements"])  # the splat
    if "depth.dcn=true" in sets or preset.startswith("paper"):
        assert "GridSample" in ops  # the deformable convolution


TEMPORAL = {
    # at 128 x 352 one frame of this noisy model has a chain of overlapping boxes whose scores differ by less than the
    # backends' rounding (3e-7): NMS keeps 70 boxes in one and 68 in the other (docs/deploy.md "Parity")
    "tiny-temporal-polar": ("tiny-temporal-polar", ("data.image_size=64,160",)),
    "tiny-temporal-cartesian-recursive": ("tiny-temporal-cartesian", ("temporal.align_mode=recursive",)),
    "tiny-temporal-stereo-polar": ("tiny-temporal-stereo-polar", ()),
    # a partial azimuth range (the authors' Waymo ±0.64π): binning, zero padding, alignment and decoding at its ends
    "tiny-temporal-polar-partial": ("tiny-temporal-polar", ("data.image_size=64,160",
                                                            f"grid.azimuth_range={-0.64 * math.pi!r},"
                                                            f"{0.64 * math.pi!r}")),
}


@pytest.mark.parametrize("case", sorted(TEMPORAL))
def test_temporal_stream_equals_the_model(case, work, data_samples_infos):
    from polarbevdet.deploy.frames import batch_to_frame

    preset, sets = TEMPORAL[case]
    model, cfg, detector, folder = _setup(preset, sets, work)
    frames = scene_frames(cfg, data_samples_infos / "infos_val.npz", DATA_SAMPLES, 4, scene=0)
    results = stream(model, detector, frames)
    for i, (ref, maps, memory) in enumerate(results):
        diff = max_head_diff(ref, maps)
        assert max(diff.values()) <= TOLERANCE, (i, diff)
        _check_detections(model, ref, maps, detector)
        m = ref.memory  # the graph's next memory is the model's, tensor by tensor
        assert np.abs(memory["memory_maps"] - m.maps.numpy()).max() <= TOLERANCE
        assert np.abs(memory["memory_global_T_bev"] - m.global_T_bev.numpy()).max() < 1e-12
        assert np.array_equal(memory["memory_timestamps"], m.timestamps.numpy())
        assert np.array_equal(memory["memory_valid"], m.valid.numpy())
        if model.stereo is not None:
            assert np.abs(memory["stereo_features"] - m.stereo.features.numpy()).max() <= TOLERANCE
            assert np.abs(memory["stereo_bev_T_cam"] - m.stereo.bev_T_cam.numpy()).max() == 0.0
            if i > 0:  # the stereo term is live from the second frame on
                assert float(ref.stereo_logits.abs().max()) > 1e-2
    # the history is used: the last frame fused with its memory differs from the same frame as a sequence start
    last = batch_to_frame(frames[-1], temporal=True)
    fresh, _ = detector.run({**last, "sequence_start": np.ones(1, dtype=bool)}, results[-2][2])
    gap = float(np.abs(fresh["heatmap"] - results[-1][1]["heatmap"]).max())
    assert gap > max(1e-5, 20 * max(max_head_diff(results[-1][0], results[-1][1]).values())), gap
    with torch.no_grad():
        alone = model(dataclasses.replace(frames[-1], sequence_start=torch.ones(1, dtype=torch.bool)))
    assert max(max_head_diff(alone, fresh).values()) <= TOLERANCE  # and the start-of-sequence path matches too


def test_batch_of_two_samples(work, data_samples_infos):
    from polarbevdet.deploy.frames import batch_to_frame

    model, cfg, detector, _ = _setup("tiny-polar", (), work, batch=2)
    a, b = scene_frames(cfg, data_samples_infos / "infos_val.npz", DATA_SAMPLES, 2, scene=0)
    batch = collate_batches(a, b)
    with torch.no_grad():
        ref = model(batch)
    maps, _ = detector.run(batch_to_frame(batch, temporal=False))
    assert max(max_head_diff(ref, maps).values()) <= TOLERANCE
    assert np.abs(maps["heatmap"][0] - maps["heatmap"][1]).max() > 1e-3  # two different samples, two results


def collate_batches(a, b):
    """Two one-sample batches as one batch of two."""
    cat = lambda x, y: torch.cat([x, y])  # noqa: E731
    return dataclasses.replace(a, images=cat(a.images, b.images),
                   geometry=a.geometry.__class__(*(cat(getattr(a.geometry, k), getattr(b.geometry, k))
                                                   for k in ("pix_T_cam", "post_T_img", "bev_T_cam"))),
                   ego_T_bev=cat(a.ego_T_bev, b.ego_T_bev), global_T_ego=cat(a.global_T_ego, b.global_T_ego),
                   global_T_bev=cat(a.global_T_bev, b.global_T_bev), timestamps=cat(a.timestamps, b.timestamps),
                   sequence_start=cat(a.sequence_start, b.sequence_start),
                   sample_tokens=a.sample_tokens + b.sample_tokens)


def test_fixed_geometry_is_exact_for_its_calibration_only(work, data_samples_infos):
    """`--fixed-geometry` bakes the cells of one calibration: exact there, wrong for another rig (docs/deploy.md)."""
    from polarbevdet.data.infofiles.infos import load_infos
    from polarbevdet.deploy.frames import batch_to_frame

    records = load_infos(data_samples_infos / "infos_val.npz")
    model, cfg, dynamic, _ = _setup("tiny-polar", (), work)
    _, _, fixed, folder = _setup("tiny-polar", (), work, fixed_geometry=True, infos=records, dataroot=DATA_SAMPLES)
    assert fixed.spec.fixed_geometry["sample_token"] == records[0].token
    assert "ScatterElements" in _ops(folder) and "Atan" not in _ops(folder)  # no geometry work in the graph
    (frame,) = scene_frames(cfg, data_samples_infos / "infos_val.npz", DATA_SAMPLES, 1, scene=0)
    assert frame.sample_tokens == [records[0].token]
    with torch.no_grad():
        ref = model(frame)
    maps, _ = fixed.run(batch_to_frame(frame, temporal=False))
    assert max(max_head_diff(ref, maps).values()) <= TOLERANCE
    # another calibration: every camera turned by 1.5° about z and moved 10 cm
    turn = torch.eye(4, dtype=torch.float64)
    c, s = np.cos(np.radians(1.5)), np.sin(np.radians(1.5))
    turn[:2, :2] = torch.tensor([[c, -s], [s, c]])
    turn[0, 3] = 0.1
    moved = dataclasses.replace(frame, geometry=dataclasses.replace(frame.geometry,
                                                                    bev_T_cam=turn @ frame.geometry.bev_T_cam))
    with torch.no_grad():
        ref = model(moved)
    maps_dynamic, _ = dynamic.run(batch_to_frame(moved, temporal=False))
    maps_fixed, _ = fixed.run(batch_to_frame(moved, temporal=False))
    assert max(max_head_diff(ref, maps_dynamic).values()) <= TOLERANCE
    assert max(max_head_diff(ref, maps_fixed).values()) > 10 * TOLERANCE  # measured: 2.7e-3

"""The mixed-precision policy (`polarbevdet.model.precision.POLICY`) on the CPU: under `torch.autocast("cpu",
torch.bfloat16)`, the GPU training path's dtype, every listed operation gives what it gives in float32 from the
same values, and one bf16 training step of each kind of model stays close to its float32 step.

The bug this guards: the temporal alignment cast its sampling positions to the map's dtype, so a bf16 map of a
bf16 training step was sampled up to a quarter of a column off (256 columns; 0.3 m at 50 m) after a 3 m / 10°
motion; every history frame was misaligned in training and aligned in float32 evaluation.
"""

from __future__ import annotations

import copy
import math
import sys
from pathlib import Path

import pytest
import torch

from conftest import DATA_SAMPLES
from polarbevdet.geometry.grids import PolarGrid
from polarbevdet.model.precision import POLICY, autocast_active, float32_region, to_float32
from polarbevdet.model.temporal.align import align_bev, relative_motion, sample_coords

sys.path.insert(0, str(Path(__file__).resolve().parent / "temporal"))
from temporal_world import Blobs, ego_pose, global_T_bev, render  # noqa: E402

BF16 = dict(device_type="cpu", dtype=torch.bfloat16)
POSE_PREV = ego_pose(100.0, 50.0, 0.3)
POSE_CUR = ego_pose(100.0 + 3.0 * math.cos(0.3), 50.0 + 3.0 * math.sin(0.3), 0.3 + math.radians(10.0))


def _sharp_map(grid: PolarGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """A sharp map (small blobs, ~1 cell wide at 30 m) seen from the previous pose, as bf16 values; prev_T_cur."""
    g = torch.Generator().manual_seed(3)
    centres = torch.stack([torch.rand(60, generator=g) * 90 + 55, torch.rand(60, generator=g) * 90 + 5], 1)
    world = Blobs(centres=centres.double(), sigma=0.6)
    g_prev = global_T_bev(POSE_PREV).unsqueeze(0)
    g_cur = global_T_bev(POSE_CUR).unsqueeze(0)
    history = render(grid, world, g_prev).to(torch.bfloat16)  # 1, 1, rows, cols: what a bf16 step stores
    return history, relative_motion(g_prev, g_cur)


def test_the_alignment_samples_a_bf16_map_at_float64_positions():
    grid = PolarGrid()  # the paper's 256 x 64
    history, prev_T_cur = _sharp_map(grid)
    exact = align_bev(history.float(), prev_T_cur, grid, circular_azimuth=True)  # the same values, fp32, no autocast
    with torch.autocast(**BF16):
        got = align_bev(history, prev_T_cur, grid, circular_azimuth=True)
    assert got.dtype == torch.float32
    assert float((got - exact).abs().max()) <= 0.01  # (equal here: the same float32 sampling)
    # what the old cast did: positions rounded to bf16 move the samples of this sharp map by a visible amount
    u, v, inside = sample_coords(grid, prev_T_cur)
    cols = grid.shape[1]
    gx = (u + 1.0) * (2.0 / (cols + 1)) - 1.0
    moved = ((gx.to(torch.bfloat16).double() - gx) * (cols + 1) / 2).abs()[inside]  # columns
    assert float(moved.max()) > 0.1  # up to a quarter of a column at the far columns


def test_the_memory_stays_float32_under_a_bf16_step():
    from polarbevdet.model.temporal.fusion import TemporalFusion

    grid = PolarGrid(n_azimuth=64, n_radius=16)
    fusion = TemporalFusion(grid=grid, in_channels=4, history_frames=3, frame_channels=4, fused_channels=4,
                            circular_azimuth=True)
    bev = torch.randn(2, 4, *grid.shape)
    pose = global_T_bev(POSE_CUR).unsqueeze(0).repeat(2, 1, 1)
    stamps = torch.tensor([0, 0])
    with torch.autocast(**BF16):
        fused, memory = fusion(bev.to(torch.bfloat16), global_T_bev=pose, timestamps=stamps,
                               sequence_start=torch.tensor([True, True]))
        assert memory.maps.dtype == torch.float32
        fused, memory = fusion(fused.detach(), global_T_bev=pose, timestamps=stamps + 500_000,
                               sequence_start=torch.tensor([False, False]), memory=memory)
    assert memory.maps.dtype == torch.float32 and memory.global_T_bev.dtype == torch.float64
    assert fused.dtype == torch.float32  # the fusion's 1x1 convs too (the authors' @force_fp32 fuse_history)
    plain, _ = fusion(fused.detach().clone(), global_T_bev=pose, timestamps=stamps + 10 ** 6,
                      sequence_start=torch.tensor([False, False]), memory=memory)
    with torch.autocast(**BF16):
        auto, _ = fusion(fused.detach().clone(), global_T_bev=pose, timestamps=stamps + 10 ** 6,
                         sequence_start=torch.tensor([False, False]), memory=memory)
    assert torch.equal(plain, auto)


def test_the_stereo_cost_volume_is_float32_under_autocast():
    from polarbevdet.model.stereo_cost import cost_volume

    g = torch.Generator().manual_seed(0)
    b, n, c, hs, ws, k = 1, 2, 8, 6, 10, 3
    cur = torch.randn(b, n, c, hs, ws, generator=g).to(torch.bfloat16)
    prev = torch.randn(b, n, c, hs, ws, generator=g).to(torch.bfloat16)
    lin = torch.eye(3, dtype=torch.float64).expand(b, n, n, 3, 3).clone()
    lin[..., 0, 2] = 0.37  # a sub-pixel shift the bf16 rounding of a 40-px image's positions would move
    tau = torch.zeros(b, n, n, 3, dtype=torch.float64)
    depths = torch.rand(b, n, k, hs, ws, generator=g, dtype=torch.float64) * 40 + 2
    exact = cost_volume(cur.float(), prev.float(), lin, tau, depths, groups=4, image_size=(24, 40))
    with torch.autocast(**BF16):
        got = cost_volume(cur, prev, lin, tau, depths, groups=4, image_size=(24, 40))
    assert got.dtype == torch.float32 and torch.equal(got, exact)


def test_float32_region_turns_autocast_off_and_promotes():
    with torch.autocast(**BF16):
        assert autocast_active("cpu")
        a = torch.randn(4, 4)
        assert (a @ a).dtype == torch.bfloat16
        with float32_region("cpu"):
            assert not autocast_active("cpu") and (a @ a).dtype == torch.float32
        assert autocast_active("cpu")
    assert to_float32(torch.zeros(1, dtype=torch.bfloat16)).dtype == torch.float32
    assert to_float32(torch.zeros(1, dtype=torch.float64)).dtype == torch.float64
    assert len({p.op for p in POLICY}) == len(POLICY) >= 9 and all(p.authors and p.why for p in POLICY)


# ------------------------------------------------------------------- one training step, bf16 against fp32
# |bf16 - fp32| <= REL * |fp32| + ABS per loss term. Measured: the tiny presets move by <= 4.2 %, a randomly
# initialised ResNet-50 (50 layers of bf16 activations) by <= 11.4 % (paper-r50-polar's loss_aux2d_center), so
# the bound is a little above that; a misaligned history or a bf16 loss would show up elsewhere first.
REL, ABS = 0.15, 0.02
REDUCED = ["data.image_size=128,352", "image_encoder.pretrained=none"]


def _batch(cfg, data_samples_infos, *, train: bool = True):
    from polarbevdet.data.loading.dataset import DetectionDataset, SampleKey, collate
    from polarbevdet.data.infofiles.infos import load_infos

    recs = load_infos(data_samples_infos / "infos_train.npz")
    ds = DetectionDataset(recs, dataroot=DATA_SAMPLES, cfg=cfg, train=train, seed=0)
    return collate([ds[SampleKey(i, 0, True)] for i in (0, 1)])


def _step(model, batch, amp):
    from polarbevdet.engine.distributed import DistContext
    from polarbevdet.engine.step import StepOptions, optimizer_step

    ctx = DistContext(rank=0, world_size=1, local_rank=0, local_world_size=1, device=torch.device("cpu"))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    return optimizer_step(model=model, optimizer=opt, scaler=None, ema=None, micro_batches=[batch], step=0, ctx=ctx,
                          options=StepOptions(amp_dtype=amp, grad_clip=5.0, use_history=True), memory=None)


@pytest.mark.parametrize("preset", ["tiny-polar", "tiny-temporal-polar", "tiny-temporal-stereo-polar",
                                    "polarbevdet-r50", "paper-r50-polar"])
def test_one_bf16_training_step_is_close_to_its_fp32_step(preset, data_samples_infos, restore_torch_threads):
    from polarbevdet.model.config import apply_overrides
    from polarbevdet.model.presets import get_preset
    from polarbevdet.model.detector import build_model

    cfg = apply_overrides(get_preset(preset), [] if preset.startswith("tiny") else REDUCED)
    torch.manual_seed(0)
    model = build_model(cfg).train()
    batch = _batch(cfg, data_samples_infos)
    ref = _step(copy.deepcopy(model), batch, None)
    got = _step(copy.deepcopy(model), batch, torch.bfloat16)
    assert ref.losses.keys() == got.losses.keys() and len(ref.losses) >= 6
    for name, value in got.losses.items():
        assert math.isfinite(value), name
        assert abs(value - ref.losses[name]) <= REL * abs(ref.losses[name]) + ABS, (name, value, ref.losses[name])
    assert math.isfinite(got.grad_norm) and got.grad_norm > 0
    if got.memory is not None:
        assert got.memory.maps.dtype == torch.float32


def test_losses_and_decoding_ignore_autocast(data_samples_infos, restore_torch_threads):
    """The loss terms and the decoded boxes of one forward output are the same with autocast on or off."""
    from polarbevdet.model.presets import get_preset
    from polarbevdet.model.detector import build_model

    cfg = get_preset("tiny-polar")
    torch.manual_seed(0)
    model = build_model(cfg).train()
    batch = _batch(cfg, data_samples_infos)
    with torch.autocast(**BF16):
        out = model(batch)
    plain = model.loss(batch, out)
    with torch.autocast(**BF16):
        auto = model.loss(batch, out)
    assert all(v.dtype == torch.float32 for v in auto.values())
    assert all(torch.equal(plain[k], auto[k]) for k in plain)
    model.eval()
    heads = model.head
    with torch.no_grad():
        out = model(batch)
        plain = heads.decode(out.head_out)
        with torch.autocast(**BF16), float32_region("cpu"):
            auto = heads.decode(out.head_out)
    assert all(torch.equal(a.boxes, b.boxes) and torch.equal(a.scores, b.scores) for a, b in zip(plain, auto))
    assert sum(len(d.boxes) for d in plain) > 0


@pytest.fixture
def restore_torch_threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def test_the_docs_table_is_the_policy():
    text = (Path(__file__).resolve().parents[2] / "docs" / "training.md").read_text()
    for entry in POLICY:
        assert f"| {entry.op} | {entry.authors} | {entry.ours} (`{entry.where}`) | {entry.why} |" in text, entry.op


def test_train_amp_bf16_runs_on_the_cpu_and_fp16_is_one_line(data_samples_infos, tmp_path, capsys,
                                                             restore_torch_threads):
    from conftest import FAST_TRAIN_SET
    from polarbevdet_cli.main import main

    sets = [a for item in FAST_TRAIN_SET for a in ("--set", item)]
    base = ["train", "--preset", "tiny-temporal-polar", "--infos", str(data_samples_infos), "--dataroot",
            str(DATA_SAMPLES), "--max-steps", "2", "--batch-size", "2", *sets]
    assert main([*base, "--run-dir", str(tmp_path / "bf16"), "--set", "train.amp=bf16"]) == 0
    ckpt = torch.load(tmp_path / "bf16" / "checkpoints" / "step_0000002.pt", weights_only=True)
    mine = ckpt["memory"][0]  # rank 0: one state per stream group (tiny-cpu streams 4)
    states = [m for m in (mine if isinstance(mine, list) else [mine]) if m is not None]
    assert states and all(m["maps"].dtype == torch.float32 for m in states)
    import json

    logged = [json.loads(x) for x in (tmp_path / "bf16" / "metrics.jsonl").read_text().splitlines()]
    assert all(math.isfinite(r["loss"]) for r in logged) and len(logged) == 2
    capsys.readouterr()
    assert main([*base, "--run-dir", str(tmp_path / "fp16"), "--set", "train.amp=fp16"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "train.amp=fp16 needs CUDA" in err[0], err
    assert not (tmp_path / "fp16").exists()

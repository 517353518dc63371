"""Temporal stereo (`polarbevdet.model.stereo`, `model.stereo_cost`, `model.temporal.stereo_memory`; docs/stereo.md).

- the proof: on a textured 3D world seen by the real rig from two ego poses (forward / turning, every camera
  augmented, an independent BDA per frame), the cost volume over all depth bins peaks at the true bin;
- the projection equals a numpy chain through `polarbevdet.geometry.transforms`, augmentation and BDA included;
- the fast cost volume equals the dense grid_sample reference (values, gradients); hypotheses and the
  interpolation onto the bins equal slow references (scipy's Gaussian, numpy.interp);
- gradients: the stereo term trains the stereo neck and the similarity net, never the image encoder (its input is
  detached) and never the mono net (an argmax); the sum trains the mono net;
- the memory round-trips through `torch.load(weights_only=True)` and a resumed sequence continues bitwise;
- the tiny stereo preset trains over 3 frames of data_samples with a sequence start.
"""

from __future__ import annotations

import dataclasses
import functools
import io

import numpy as np
import pytest
import torch

from polarbevdet.geometry.transforms import invert_transform, project_to_image, transform_points, unproject_from_image
from polarbevdet.model.frustum import DepthBins
from polarbevdet.model.stereo import interpolate_hypotheses, select_hypotheses, suppression_table
from polarbevdet.model.stereo_cost import cost_volume, cost_volume_reference, project_points, stereo_projection, \
    stride_pixels

from stereo_scene import IMAGE, TexturedWorld, ego_pose, rig_frame

BINS = DepthBins(1.0, 52.0, 2.0)  # the tiny presets' 26 bins
MOTIONS = {"forward": ego_pose(3.0, 0.0, 0.0), "turning": ego_pose(2.8, 0.5, 12.0)}  # from the previous ego pose


@pytest.fixture(autouse=True)
def one_thread():
    """Every test on one thread: small tensors, and a shared machine punishes oversubscription."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def world():
    return TexturedWorld()


@pytest.fixture(scope="module")
def previous_frame(world):
    """The previous frame at the origin: ((geometry, global_T_bev), (features, depth)), augmented (seed 0)."""
    prev = rig_frame(np.random.default_rng(0), ego_pose(0.0, 0.0, 0.0))
    return prev, world.render(*prev)


def _pair(world, previous_frame, motion: str):
    prev, prev_render = previous_frame
    cur = rig_frame(np.random.default_rng(1), MOTIONS[motion])  # its own image augmentation and BDA
    return prev, cur, prev_render, world.render(*cur)


def _peaks(cur, prev, cur_feats, prev_feats):
    """argmax over all D bins of the summed group correlation (cosine similarity), (1, N, H/4, W/4)."""
    lin, tau = stereo_projection(cur[0], cur[1], prev[0], prev[1])
    d = BINS.num_bins
    depths = BINS.values().view(1, 1, d, 1, 1).expand(1, 6, d, *cur_feats.shape[-2:])
    cost = cost_volume(cur_feats, prev_feats, lin, tau, depths, groups=8, image_size=IMAGE)  # 1, N, G, D, H, W
    return cost.sum(dim=2).argmax(dim=2)


# Measured on this world (seed 0), 128 x 352, 26 bins of 2 m, both frames augmented (image augmentation per camera,
# BDA and origin shift per frame): "textured pixels" = stride-4 cells whose surface point is in the depth range and
# visible (in view, not occluded) in the previous frame, about 10 000 of the 16 896 cells:
#   forward 3 m:             exact bin 0.674, within one bin 0.856
#   turning 2.8 m and 12°:   exact bin 0.706, within one bin 0.900
# Chance is 1/26. The peak is right for 71-75 % of the cells nearer than 21 m and 23-27 % of the farther ones (at
# 352 px, adjacent far bins move a point by about a pixel); most misses are one bin off. The hardest are points that
# the previous frame only sees from another camera at a steep angle near the image border (the back-right
# camera's near field, seen 3 m earlier by the front-right one). Controls: the previous frame assumed at the
# current pose, or with another camera's image augmentation: 0.005-0.13.
EXPECTED = {"forward": (0.65, 0.83), "turning": (0.68, 0.87)}


@pytest.mark.parametrize("motion", sorted(MOTIONS))
def test_cost_volume_peaks_at_the_true_depth_bin(world, previous_frame, motion):
    prev, cur, (prev_feats, _), (cur_feats, cur_depth) = _pair(world, previous_frame, motion)
    true = BINS.bin_index(cur_depth, rounding="nearest")  # 1, N, H/4, W/4
    textured = (true >= 0) & world.visible(cur_depth, *cur, *prev)
    assert textured.sum() > 9000
    peak = _peaks(cur, prev, cur_feats, prev_feats)
    exact = (peak == true)[textured].float().mean().item()
    within = ((peak - true).abs() <= 1)[textured].float().mean().item()
    lo_exact, lo_within = EXPECTED[motion]
    assert exact >= lo_exact and within >= lo_within, (exact, within)
    # controls: the previous frame assumed at the current pose (no motion), or with another image augmentation
    still = (prev[0], torch.from_numpy(MOTIONS[motion])[None] @ prev[1])
    other_aug = (type(prev[0])(pix_T_cam=prev[0].pix_T_cam, post_T_img=cur[0].post_T_img,
                               bev_T_cam=prev[0].bev_T_cam), prev[1])
    for wrong in (still, other_aug):
        fraction = (_peaks(cur, wrong, cur_feats, prev_feats) == true)[textured].float().mean().item()
        assert fraction < 0.5 * exact


# ------------------------------------------------------------------------------------------- projection
def test_projection_equals_the_numpy_chain_with_augmentation_and_bda():
    """Every hypothesis point: augmented pixel -> original pixel -> camera -> BEV -> global -> previous BEV ->
    previous camera -> previous original pixel -> previous augmented pixel, with geometry.transforms in numpy."""
    rng = np.random.default_rng(3)
    prev, cur = rig_frame(rng, ego_pose(0.0, 0.0, 0.0)), rig_frame(rng, ego_pose(4.0, -1.0, 20.0))
    lin, tau = stereo_projection(cur[0], cur[1], prev[0], prev[1])  # 1, M, N, 3, 3 / 1, M, N, 3
    pixels = stride_pixels(IMAGE, (32, 88))  # P, 3
    depths = torch.from_numpy(rng.uniform(0.5, 50.0, size=(1, 6, 3, pixels.shape[0])))  # 1, N, K, P
    np64 = lambda t: t.numpy().astype(np.float64)  # noqa: E731
    g_cur, g_prev = np64(cur[1][0]), np64(prev[1][0])
    checked = 0
    for m in range(6):
        u, v, z = project_points(lin[:, m], tau[:, m], pixels, depths)  # 1, N, K, P each
        for n in range(6):
            uv_orig = pixels.numpy() @ np.linalg.inv(np64(cur[0].post_T_img[0, n])).T  # P, 3 (last = 1)
            prev_bev_T_cam = np64(prev[0].bev_T_cam[0, m])
            for k in range(3):
                p_cam = unproject_from_image(np64(cur[0].pix_T_cam[0, n]), uv_orig[:, :2], depths[0, n, k].numpy())
                p_global = transform_points(g_cur @ np64(cur[0].bev_T_cam[0, n]), p_cam)
                p_prev = transform_points(np.linalg.inv(prev_bev_T_cam) @ np.linalg.inv(g_prev), p_global)
                uv_p, depth = project_to_image(np64(prev[0].pix_T_cam[0, m]), p_prev)
                uv_aug = np.concatenate([uv_p, np.ones_like(uv_p[:, :1])], 1) @ np64(prev[0].post_T_img[0, m]).T
                front = depth > 0.1
                np.testing.assert_allclose(z[0, n, k].numpy(), depth, atol=1e-9)
                np.testing.assert_allclose(u[0, n, k].numpy()[front], uv_aug[front, 0], atol=1e-7)
                np.testing.assert_allclose(v[0, n, k].numpy()[front], uv_aug[front, 1], atol=1e-7)
                checked += int(front.sum())
    assert checked > 100_000
    # the camera poses are rigid although bev_T_cam / global_T_bev carry BDA's scale and flips
    pose = (cur[1][:, None] @ cur[0].bev_T_cam)[0, 0].numpy()
    np.testing.assert_allclose(invert_transform(pose) @ pose, np.eye(4), atol=1e-12)


@functools.lru_cache(maxsize=2)
def _random_geometry(seed: int, batch: int):
    rng = np.random.default_rng(seed)
    return [(rig_frame(rng, ego_pose(0.0, 0.0, 0.0)), rig_frame(rng, ego_pose(3.0, 1.0, -15.0))) for _ in range(batch)]


def _random_problem(seed: int, *, dtype=torch.float64, batch: int = 2, k: int = 3):
    frames = _random_geometry(seed, batch)
    cat = lambda xs: torch.cat(xs, 0)  # noqa: E731
    geo = lambda i: type(frames[0][0][0])(*(cat([f[i][0].__dict__[a] for f in frames])  # noqa: E731
                                            for a in ("pix_T_cam", "post_T_img", "bev_T_cam")))
    prev = (geo(0), cat([f[0][1] for f in frames]))
    cur = (geo(1), cat([f[1][1] for f in frames]))
    lin, tau = stereo_projection(cur[0], cur[1], prev[0], prev[1])
    g = torch.Generator().manual_seed(seed)
    feats = lambda: torch.nn.functional.normalize(torch.randn(batch, 6, 16, 32, 88, generator=g, dtype=dtype), dim=2)  # noqa: E731
    depths = torch.rand(batch, 6, k, 32, 88, generator=g, dtype=torch.float64) * 45 + 0.3  # some behind the cameras
    return feats().requires_grad_(), feats(), lin, tau, depths


@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])  # float32: grid_sample's positions
def test_fast_cost_volume_equals_the_dense_reference(dtype, atol):
    cur, prev, lin, tau, depths = _random_problem(0, dtype=dtype)
    fast = cost_volume(cur, prev, lin, tau, depths, groups=4, image_size=IMAGE)
    ref = cost_volume_reference(cur, prev, lin, tau, depths, groups=4, image_size=IMAGE)
    assert fast.shape == (2, 6, 4, 3, 32, 88) and fast.dtype == dtype
    assert (fast != 0).float().mean() > 0.3 and (fast == 0).any()  # both matched and unmatched points
    torch.testing.assert_close(fast, ref, rtol=0, atol=atol)
    weight = torch.randn_like(fast)
    g_fast, = torch.autograd.grad((fast * weight).sum(), cur)
    g_ref, = torch.autograd.grad((ref * weight).sum(), cur)
    torch.testing.assert_close(g_fast, g_ref, rtol=0, atol=10 * atol)


def test_grid_sample_convention_equals_the_four_corner_gather():
    """The fast path's F.grid_sample(align_corners=False, zeros) on (2x + 1)/W - 1 is the bilinear sample between
    cell centres with zeros beyond them (`bilinear_gather`), also in the half cell outside the outer centres."""
    import torch.nn.functional as F

    from polarbevdet.model.stereo_cost import bilinear_gather

    g = torch.Generator().manual_seed(0)
    maps = torch.randn(3, 5, 7, 11, generator=g, dtype=torch.float64)  # 3 maps, C = 5, 7 x 11
    x = torch.rand(400, generator=g, dtype=torch.float64) * 12 - 1.0  # [-1, 11): inside and the outer margins
    y = torch.rand(400, generator=g, dtype=torch.float64) * 8 - 1.0
    which = torch.randint(0, 3, (400,), generator=g)
    flat = maps.permute(0, 2, 3, 1).reshape(-1, 5)  # 3·7·11, 5
    got = bilinear_gather(flat, which * 77, x, y, (7, 11))  # 400, 5
    grid = torch.stack([(2 * x + 1) / 11 - 1, (2 * y + 1) / 7 - 1], -1)
    ref = torch.stack([F.grid_sample(maps[i:i + 1], grid[j].view(1, 1, 1, 2), align_corners=False).view(5)
                       for j, i in enumerate(which.tolist())])
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-12)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cost_volume_on_cuda():
    cur, prev, lin, tau, depths = _random_problem(1, dtype=torch.float32)
    fast = cost_volume(cur.cuda(), prev.cuda(), lin.cuda(), tau.cuda(), depths.cuda(), groups=4, image_size=IMAGE)
    ref = cost_volume_reference(cur, prev, lin, tau, depths, groups=4, image_size=IMAGE)
    torch.testing.assert_close(fast.cpu(), ref, rtol=0, atol=1e-5)


# ------------------------------------------------------------------------------------------- hypotheses
def test_suppression_table_is_scipy_gaussian():
    from scipy.ndimage import gaussian_filter1d

    for d, sigma in ((26, 2.0), (102, 2.0), (40, 1.3)):
        g = gaussian_filter1d(np.eye(d), sigma, axis=1, mode="constant", cval=0.0)
        expected = np.log(1.0 - g / g.max() + 1e-5)
        np.fill_diagonal(expected, -1000.0)
        np.testing.assert_allclose(suppression_table(d, sigma).numpy(), expected, atol=1e-5)


def test_hypotheses_equal_a_per_pixel_loop():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 3, 26, 4, 5, generator=g) * 3
    table = suppression_table(26, 2.0)
    got = select_hypotheses(logits, 7, table)  # 2, 3, 7, 4, 5
    lp = logits.log_softmax(dim=2).numpy()
    for idx in np.ndindex(2, 3, 4, 5):
        score, picks = lp[idx[0], idx[1], :, idx[2], idx[3]].copy(), []
        for _ in range(7):
            best = int(np.argmax(score))
            picks.append(best)
            score = score + table[best].numpy()
        assert got[idx[0], idx[1], :, idx[2], idx[3]].tolist() == sorted(picks)
    assert int(got.unique(dim=2).shape[2]) == 7  # distinct per cell
    assert bool((got == logits.argmax(dim=2, keepdim=True)).any(dim=2).all())  # the mono peak is always one


def test_interpolation_equals_numpy_interp_with_zero_ends():
    g = torch.Generator().manual_seed(0)
    d, k = 26, 7
    bins = torch.stack([torch.randperm(d, generator=g)[:k].sort().values for _ in range(12)]).T.reshape(k, 3, 4)
    bins = bins.unsqueeze(0)  # 1, K, 3, 4
    scores = torch.randn(1, k, 3, 4, generator=g, dtype=torch.float64, requires_grad=True)
    out = interpolate_hypotheses(bins, scores, d)  # 1, D, 3, 4
    for i, j in np.ndindex(3, 4):
        ref = np.interp(np.arange(d), bins[0, :, i, j].numpy(), scores[0, :, i, j].detach().numpy(), left=0.0, right=0.0)
        np.testing.assert_allclose(out[0, :, i, j].detach().numpy(), ref, atol=1e-12)
    out.sum().backward()
    assert bool((scores.grad > 0).all())  # every hypothesis score reaches the bins


# ------------------------------------------------------------------------------------------------ model
def _batch(frames, starts, *, seed: int, stamp: int):
    """A Batch of random images on rig frames [(geometry, global_T_bev), ...] (one per slot)."""
    from polarbevdet.data.loading.batch import Batch, CameraGeometry

    g = torch.Generator().manual_seed(seed)
    cat = lambda name: torch.cat([getattr(f[0], name) for f in frames])  # noqa: E731
    b = len(frames)
    return Batch(images=torch.randn(b, 6, 3, *IMAGE, generator=g),
                 geometry=CameraGeometry(pix_T_cam=cat("pix_T_cam"), post_T_img=cat("post_T_img"),
                                         bev_T_cam=cat("bev_T_cam")),
                 global_T_bev=torch.cat([f[1] for f in frames]), timestamps=torch.full((b,), stamp),
                 sequence_start=torch.tensor(starts), gt_boxes=[torch.zeros(0, 9)] * b,
                 gt_labels=[torch.zeros(0, dtype=torch.int64)] * b)


def _drive(num_frames: int, slots: int = 2, seed: int = 0):
    """Batches of a drive: slot s moves 3 m per frame and turns s·5° per frame; frame 0 starts every sequence."""
    rng = np.random.default_rng(seed)
    out = []
    for t in range(num_frames):
        frames = [rig_frame(rng, ego_pose(3.0 * t, 0.0, 5.0 * s * t)) for s in range(slots)]
        out.append(_batch(frames, [t == 0] * slots, seed=seed + t, stamp=500_000 * t))
    return out


def _tiny_model(*overrides: str):
    from polarbevdet.model.config import apply_overrides
    from polarbevdet.model.presets import get_preset
    from polarbevdet.model.detector import build_model

    torch.manual_seed(0)
    return build_model(apply_overrides(get_preset("tiny-temporal-stereo-polar"), list(overrides)))


def test_gradients_reach_the_stereo_branch_but_not_the_encoder_through_it():
    model = _tiny_model("aux2d.enabled=false").train()
    b0, b1 = _drive(2)
    with torch.no_grad():
        memory = model(b0).memory
    assert not memory.stereo.features.requires_grad
    out = model(b1, memory=memory)
    assert out.stereo_logits is not None and out.stereo_logits.abs().sum() > 0
    out.stereo_logits.square().sum().backward()
    named = dict(model.named_parameters())
    grads = lambda prefix: [p.grad for k, p in named.items() if k.startswith(prefix)]  # noqa: E731
    for prefix in ("stereo.neck.", "stereo.similarity_net."):
        assert all(g is not None and g.abs().sum() > 0 for g in grads(prefix)), prefix
    for prefix in ("image_encoder.", "image_neck.", "depth_net."):  # detached input; hypotheses are an argmax
        assert all(g is None or g.abs().sum() == 0 for g in grads(prefix)), prefix
    model.zero_grad()
    out = model(b1, memory=memory)
    out.depth_logits.square().sum().backward()  # through the sum mono + stereo: both are trained
    for prefix in ("depth_net.depth_conv.", "image_encoder.layer1.", "stereo.similarity_net."):
        assert all(g is not None and g.abs().sum() > 0 for g in grads(prefix)), prefix


def test_sequence_starts_skip_the_stereo_term_or_match_themselves():
    b0, b1 = _drive(2)
    b1.sequence_start = torch.tensor([False, True])  # slot 1 starts a new sequence at frame 1
    for mode in ("skip", "self"):
        model = _tiny_model(f"stereo.start_mode={mode}").eval()
        with torch.no_grad():
            first = model(b0)
            second = model(b1, memory=first.memory)
        assert second.stereo_logits[0].abs().sum() > 0  # slot 0 has its previous frame
        if mode == "skip":
            assert first.stereo_logits.abs().sum() == 0 and second.stereo_logits[1].abs().sum() == 0
        else:  # the authors: a start matches a copy of itself (the same term with or without the memory)
            assert first.stereo_logits.abs().sum() > 0
            with torch.no_grad():
                alone = model(dataclasses.replace(b1, sequence_start=torch.tensor([True, True]))).stereo_logits
            torch.testing.assert_close(second.stereo_logits[1], alone[1])
        torch.testing.assert_close(second.memory.stereo.global_T_bev, b1.global_T_bev, rtol=0, atol=0)
        bins = model.view_transformer.depth_bins.num_bins
        assert second.depth_logits.shape == second.stereo_logits.shape == (2, 6, bins, 8, 22)


def test_memory_round_trip_and_bitwise_resume():
    model = _tiny_model().eval()
    b0, b1, b2 = _drive(3)
    with torch.no_grad():
        m0 = model(b0).memory
        m1 = model(b1, memory=m0).memory
        straight = model(b2, memory=m1)
    state = m1.state_dict()
    assert {k for k in state if k.startswith("stereo.")} == {
        "stereo.features", "stereo.pix_T_cam", "stereo.post_T_img", "stereo.bev_T_cam", "stereo.global_T_bev"}
    assert m1.stereo.features.shape == (2, 6, 16, 32, 88)
    buf = io.BytesIO()
    torch.save({"memory": state}, buf)
    buf.seek(0)
    from polarbevdet.model.temporal import TemporalMemory

    back = TemporalMemory.from_state_dict(torch.load(buf, weights_only=True)["memory"])
    for k, v in state.items():
        got = back.state_dict()[k]
        assert torch.equal(got, v) and got.dtype == v.dtype, k
    with torch.no_grad():
        resumed = model(b2, memory=back)
        model.stereo.reference = True  # the module with the dense reference cost volume: the same term
        dense = model(b2, memory=back).stereo_logits
    assert torch.equal(resumed.depth_logits, straight.depth_logits)
    assert torch.equal(resumed.head_out["heatmap"], straight.head_out["heatmap"])
    torch.testing.assert_close(dense, straight.stereo_logits, rtol=0, atol=1e-5)
    # the memory API keeps the stereo entry through every operation
    one = m1.select(slice(0, 1))
    assert one.batch_size == 1 and one.stereo.batch_size == 1 and torch.equal(one.stereo.features, m1.stereo.features[:1])
    assert m1.to("cpu").stereo is not None and m1.detached().stereo is not None
    assert m1.push(m1.maps[:, 0], b2.global_T_bev, b2.timestamps).stereo is m1.stereo
    assert m1.reset(torch.tensor([True, False]), m1.maps[:, 0], b2.global_T_bev, b2.timestamps).stereo is m1.stereo
    with pytest.raises(ValueError, match="stereo memory state"):
        TemporalMemory.from_state_dict({k: v for k, v in state.items() if k != "stereo.bev_T_cam"})
    plain = {k: v for k, v in state.items() if not k.startswith("stereo.")}
    assert TemporalMemory.from_state_dict(plain).stereo is None  # memories of models without stereo still load


def test_tiny_stereo_preset_trains_over_three_frames_with_a_sequence_start():
    """data_samples/: two slots, three steps, slot 1 starts a new scene at step 3 (as the temporal detector test)."""
    from conftest import DATA_SAMPLES
    from polarbevdet.data.loading.dataset import DetectionDataset, SampleKey, collate
    from polarbevdet.data.nuscenes.samples import load_samples
    from polarbevdet.data.loading.sequence_sampler import find_sequences
    from polarbevdet.model.temporal import TemporalMemory

    if not (DATA_SAMPLES / "v1.0-synth").is_dir():
        pytest.skip("data_samples/ not generated yet")
    records = load_samples(DATA_SAMPLES, "v1.0-synth")
    from polarbevdet.model.presets import get_preset

    model = _tiny_model().train()
    cfg = get_preset("tiny-temporal-stereo-polar")
    ds = DetectionDataset(records, dataroot=DATA_SAMPLES, cfg=cfg, train=True, seed=0)
    a, b, c = find_sequences(records)[:3]
    steps = [[SampleKey(a[0], 0, True), SampleKey(b[0], 0, True)],
             [SampleKey(a[1], 0, False), SampleKey(b[1], 0, False)],
             [SampleKey(a[2], 0, False), SampleKey(c[0], 0, True)]]
    memory = None
    for step, keys in enumerate(steps):
        batch = collate([ds[k] for k in keys])
        out = model(batch, memory=memory)
        losses = model.loss(batch, out)
        assert all(torch.isfinite(v) for v in losses.values())
        model.zero_grad()
        sum(losses.values()).backward()
        for name in ("stereo.neck.final_conv.0.weight", "stereo.similarity_net.0.0.weight", "depth_net.depth_conv.weight"):
            grad = dict(model.named_parameters())[name].grad
            assert grad is not None and torch.isfinite(grad).all(), (step, name)  # every step (DDP)
            assert (grad.abs().sum() > 0) == (step > 0 or name.startswith("depth")), (step, name)  # no term at step 0
        term = out.stereo_logits.flatten(1).abs().sum(1)  # per slot
        assert term.tolist() == [0.0, 0.0] if step == 0 else (term[0] > 0 and (term[1] > 0) == (step == 1))
        memory = out.memory
        assert isinstance(memory, TemporalMemory) and memory.stereo is not None
        assert memory.stereo.features.shape == (2, 6, 16, 32, 88) and not memory.stereo.features.requires_grad
        torch.testing.assert_close(memory.stereo.bev_T_cam, batch.geometry.bev_T_cam, rtol=0, atol=0)
    model.eval()
    dets, after = model.predict_step(batch, memory=memory)
    assert len(dets) == 2 and after.stereo is not None


def test_stereo_config_presets_and_old_configs():
    from polarbevdet.errors import UserError
    from polarbevdet.model.config import apply_overrides, config_from_dict, config_to_dict
    from polarbevdet.model.presets import get_preset

    for name in ("polarbevdet-r50", "polarbevdet-r50-cartesian", "paper-r50-polar-official",
                 "paper-r50-cartesian-official", "tiny-temporal-stereo-polar", "tiny-temporal-stereo-cartesian"):
        cfg = get_preset(name)
        assert cfg.stereo.enabled and cfg.stereo.hypotheses == 7 and cfg.stereo.sigma == 2.0, name
        assert cfg.stereo.groups == (4 if name.startswith("tiny") else 8), name
        assert cfg.stereo.start_mode == ("self" if name.endswith("official") else "skip"), name
    for name in ("paper-r50-polar", "tiny-temporal-polar", "bevdepth-polar", "bevdet4d-polar"):
        assert not get_preset(name).stereo.enabled, name
    r50 = get_preset("polarbevdet-r50").stereo
    assert (r50.stride, r50.neck_channels_per_level, r50.neck_mid_channels, r50.channels) == (4, 64, 128, 64)
    # stereo off is exactly the temporal tiny preset (the learn_synthetic comparison)
    off = config_to_dict(apply_overrides(get_preset("tiny-temporal-stereo-polar"), ["stereo.enabled=false"]))
    base = config_to_dict(get_preset("tiny-temporal-polar"))
    assert {k for k in base if off[k] != base[k]} == {"name", "stereo"}
    # a config saved before the stereo section existed loads with the stereo off
    old = config_to_dict(get_preset("tiny-temporal-polar"))
    del old["stereo"]
    assert not config_from_dict(old).stereo.enabled
    for bad, pattern in ((["temporal.history_frames=0"], "history_frames"), (["stereo.groups=5"], "groups"),
                         (["stereo.hypotheses=60"], "hypotheses"), (["stereo.stride=2"], "stride")):
        with pytest.raises(UserError, match=pattern):
            apply_overrides(get_preset("tiny-temporal-stereo-polar"), bad)


@pytest.mark.slow
def test_paper_size_stereo_branch():
    """polarbevdet-r50's stereo branch at 256 x 704 (features 64 x 176, 102 bins, K = 7), batch 1: the term, the
    memory, and the fast cost volume against the dense reference at that size."""
    from polarbevdet.model.presets import get_preset
    from polarbevdet.model.stereo import build_stereo

    cfg = get_preset("polarbevdet-r50")
    torch.manual_seed(0)
    stereo = build_stereo(cfg, in_channels=[256, 512, 1024, 2048], in_strides=[4, 8, 16, 32]).train()
    rng = np.random.default_rng(0)
    frames = [rig_frame(rng, ego_pose(3.0 * t, 0.0, 4.0 * t), image_size=(256, 704)) for t in range(2)]
    levels = lambda: [torch.randn(6, c, 256 // s, 704 // s) for c, s in ((256, 4), (512, 8), (1024, 16), (2048, 32))]  # noqa: E731
    logits = torch.randn(1, 6, 102, 16, 44, requires_grad=True)
    f0 = stereo.features(levels(), 1)
    assert f0.shape == (1, 6, 64, 64, 176)
    torch.testing.assert_close(f0.norm(dim=2), torch.ones(1, 6, 64, 176))
    _, mem = stereo(logits, f0, *frames[0], previous=None, sequence_start=None)
    f1 = stereo.features(levels(), 1)
    term, _ = stereo(logits, f1, *frames[1], previous=mem, sequence_start=torch.tensor([False]))
    assert term.shape == (1, 6, 102, 16, 44) and torch.isfinite(term).all() and term.abs().sum() > 0
    term.square().sum().backward()
    assert logits.grad is None  # the hypotheses are an argmax
    assert all(p.grad is not None for p in stereo.parameters())
    lin, tau = stereo_projection(frames[1][0], frames[1][1], frames[0][0], frames[0][1])
    depths = torch.rand(1, 6, 7, 64, 176, dtype=torch.float64) * 50 + 1
    with torch.no_grad():
        fast = cost_volume(f1, f0, lin, tau, depths, groups=8, image_size=(256, 704))
        ref = cost_volume_reference(f1, f0, lin, tau, depths, groups=8, image_size=(256, 704))
    torch.testing.assert_close(fast, ref, rtol=0, atol=1e-5)


def test_stereo_under_autocast():
    """bfloat16 autocast (the engine's AMP): the cost volume is sampled in float32, the term is finite and close."""
    model = _tiny_model().eval()
    b0, b1 = _drive(2)
    with torch.no_grad():
        memory = model(b0).memory
        full = model(b1, memory=memory).stereo_logits
        with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
            half = model(b1, memory=memory)
    assert torch.isfinite(half.stereo_logits).all() and torch.isfinite(half.depth_logits).all()
    assert (half.stereo_logits.float() - full).abs().mean() < 0.05 * full.abs().mean() + 1e-3


@pytest.mark.slow
def test_engine_resume_with_the_stereo_memory_is_bitwise(data_samples_infos, tmp_path):
    """`polarbev train` of the tiny stereo preset: 6 steps straight vs 4 steps + --resume (the checkpoint holds the
    memory with its stereo entry) end in the same weights and the same memory, bitwise."""
    from conftest import DATA_SAMPLES, FAST_TRAIN_SET
    from polarbevdet_cli.main import main

    def args(run_dir, steps, *extra):
        sets = [a for item in FAST_TRAIN_SET + ["train.checkpoint_every=1"] for a in ("--set", item)]
        return ["train", "--preset", "tiny-temporal-stereo-polar", "--infos", str(data_samples_infos), "--dataroot",
                str(DATA_SAMPLES), "--run-dir", str(run_dir), "--max-steps", str(steps), "--batch-size", "2", *sets,
                *extra]

    a, b = tmp_path / "straight", tmp_path / "resumed"
    assert main(args(a, 6)) == 0
    assert main(args(b, 4)) == 0 and main(args(b, 6, "--resume")) == 0
    ref, got = (torch.load(r / "checkpoints" / "step_0000006.pt", weights_only=True) for r in (a, b))
    mine, theirs = ref["memory"][0], got["memory"][0]  # rank 0: one memory per stream group (tiny-cpu: 4)
    assert len(mine) == len(theirs) == 4 and all(m is not None and "stereo.features" in m for m in mine)
    for k, v in ref["model"].items():
        assert torch.equal(v, got["model"][k]), k
    for m, t in zip(mine, theirs):
        for k, v in m.items():
            assert torch.equal(v, t[k]), k

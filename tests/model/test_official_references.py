"""Each inference switch of `official_switches` against a small reference written from the authors' code (their
`gen_grid` / `shift_feature` / `fuse_history`, `voxel_pooling_prepare_v2`, `DepthNetSOLOFusion.gen_grid` +
`calculate_cost_volumn`, `mmlabNormalize`, `PrepareImageInputs.img_transform`; facts §3–§4), and each one changes the
outputs of a small model on a real frame while the defaults stay ours.

The references follow the authors' formulas literally (float64 where they compute in float32, so the comparison is
about the rule, not rounding); none of them calls the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from noisy_checkpoints import perturb
from official_cases import real_frames, run_frames
from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.geometry.grids_torch import flat_cell_index
from polarbevdet.model.config import apply_overrides
from polarbevdet.model.presets import get_preset
from polarbevdet.model.detector import build_model
from polarbevdet.model.frustum import make_frustum, frustum_to_bev, reference_rig_geometry, DepthBins
from polarbevdet.model.inputs import ModelInputs, official_post_matrix
from polarbevdet.model.stereo_cost import cost_volume, stereo_projection
from polarbevdet.model.temporal.align import align_bev
from polarbevdet.model.temporal.fusion import TemporalFusion


def _motion(dx: float, dy: float, yaw: float, scale: float = 1.0) -> torch.Tensor:
    m = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64) * scale
    m[0, 3], m[1, 3] = dx, dy
    return m


# ------------------------------------------------------------------------------- temporal sample grid
def their_shift_feature(history: torch.Tensor, keyego2adjego: torch.Tensor, lower, interval, polar: bool):
    """PolarBEVDet.gen_grid + shift_feature (BEVDet4D's for a Cartesian grid): cells at lower + index·interval,
    the 3x3 of rows/cols (0, 1, 3) of the motion, back to fractional indices, grid_sample(align_corners=True)."""
    b, c, h, w = history.shape
    xs = torch.linspace(0, w - 1, w, dtype=torch.float64).view(1, w).expand(h, w)
    ys = torch.linspace(0, h - 1, h, dtype=torch.float64).view(h, 1).expand(h, w)
    grid = torch.stack((xs, ys, torch.ones_like(xs)), -1).view(1, h, w, 3, 1).expand(b, h, w, 3, 1)
    feat2bev = torch.tensor([[interval[0], 0, lower[0]], [0, interval[1], lower[1]], [0, 0, 1]], dtype=torch.float64)
    m = keyego2adjego[:, [0, 1, 3]][:, :, [0, 1, 3]].view(b, 1, 1, 3, 3)
    pts = feat2bev @ grid  # B, H, W, 3, 1
    if polar:
        a, d = pts[..., 0, :], pts[..., 1, :]
        pts = torch.stack([d * torch.cos(a), d * torch.sin(a), torch.ones_like(a)], dim=3)
    pts = m @ pts
    if polar:
        x, y = pts[..., 0, :], pts[..., 1, :]
        pts = torch.stack([torch.atan2(y, x), torch.sqrt(x ** 2 + y ** 2), torch.ones_like(x)], dim=3)
    idx = torch.inverse(feat2bev) @ pts
    g = idx[..., :2, 0] / torch.tensor([w - 1.0, h - 1.0], dtype=torch.float64) * 2.0 - 1.0
    return F.grid_sample(history, g, align_corners=True)  # bilinear, zero padding


@pytest.mark.parametrize("kind", ["polar", "cartesian"])
def test_edge_positions_and_zero_padding_are_their_gen_grid(kind):
    torch.manual_seed(0)
    if kind == "polar":
        grid = PolarGrid(n_azimuth=48, n_radius=12, r_max=24.0)
        lower, interval = (-math.pi, grid.r_min), (grid.azimuth_step, grid.radius_step)
    else:
        grid = CartesianGrid(n_x=20, n_y=16, x_min=-10, x_max=10, y_min=-8, y_max=8)
        lower, interval = (grid.x_min, grid.y_min), (grid.x_step, grid.y_step)
    history = torch.randn(3, 4, *grid.shape, dtype=torch.float64)
    motions = torch.stack([_motion(1.3, -0.4, 0.21), _motion(-3.0, 2.0, -0.6), _motion(0.2, 0.1, 3.0, scale=1.04)])
    ref = their_shift_feature(history, motions, lower, interval, polar=kind == "polar")
    ours = align_bev(history, motions, grid, circular_azimuth=False, positions="edge", padding="zeros")
    torch.testing.assert_close(ours, ref, rtol=0, atol=1e-9)
    slow = align_bev(history, motions, grid, circular_azimuth=False, positions="edge", padding="zeros", reference=True)
    torch.testing.assert_close(slow, ref, rtol=0, atol=1e-9)
    # each switch alone is half of it: neither reproduces theirs, and both differ from ours
    default = align_bev(history, motions, grid, circular_azimuth=False)
    for pos, pad in (("edge", "inside"), ("centre", "zeros")):
        half = align_bev(history, motions, grid, circular_azimuth=False, positions=pos, padding=pad)
        assert float((half - ref).abs().max()) > 0.1 and float((half - default).abs().max()) > 0.1, (pos, pad)


def test_frames_time_channel_is_their_history_sweep_time():
    """Their counters over a stream with restarts (slot 0 at steps 0 and 4, slot 1 at 0 and 2) and irregular
    timestamps: our 'frames' channel = history_sweep_time × 0.5 of every history entry, step by step."""
    t, b = 3, 2
    fusion = TemporalFusion(grid=PolarGrid(n_azimuth=8, n_radius=4), in_channels=2, history_frames=t, frame_channels=2,
                            fused_channels=2, circular_azimuth=True, time_channel="frames").eval()
    starts = [[True, True], [False, False], [False, True], [False, False], [True, False], [False, False]]
    stamps = torch.tensor([0, 430_000, 1_010_000, 1_480_000, 2_020_000, 2_470_000])
    sweep, memory = None, None
    for step, start in enumerate(starts):
        prev_exists = torch.tensor([not s for s in start], dtype=torch.float64)
        if sweep is None:  # their pre_update_memory
            sweep = torch.zeros(b, t, dtype=torch.float64)
        else:
            sweep = (sweep + 1)[:, :t] * prev_exists.view(b, 1)
        sweep = torch.cat([torch.zeros(b, 1, dtype=torch.float64), sweep], dim=1)  # fuse_history: current in front
        expected = sweep[:, 1:] * 0.5
        bev, pose = torch.randn(b, 2, 4, 8), torch.eye(4, dtype=torch.float64).repeat(b, 1, 1)
        now = stamps[step].repeat(b)
        seq = torch.tensor(start)
        used = fusion.start(bev, global_T_bev=pose, timestamps=now, sequence_start=seq, memory=memory, use_history=True)
        got = fusion.history_seconds(now, used.timestamps, used.valid)
        torch.testing.assert_close(got, expected, rtol=0, atol=0, msg=f"step {step}")
        with torch.no_grad():
            _, memory = fusion(bev, global_T_bev=pose, timestamps=now, sequence_start=seq, memory=memory)
    seconds = TemporalFusion(grid=PolarGrid(n_azimuth=8, n_radius=4), in_channels=2, history_frames=t, frame_channels=2,
                             fused_channels=2, circular_azimuth=True).history_seconds(now, used.timestamps, used.valid)
    assert not torch.allclose(seconds, expected)  # the timestamps give 0.45 s, 0.99 s, ...: not theirs


# ------------------------------------------------------------------------------------------ BEV binning
def their_voxel_index(points: torch.Tensor, lower, interval, size, polar: bool) -> torch.Tensor:
    """voxel_pooling_prepare_v2: ((φ, ρ, z) - lower) / interval, `.long()`, kept if 0 <= index < size; flat
    iρ·W + iφ (the single z bin), -1 where dropped."""
    p = points.reshape(-1, 3).to(torch.float64)
    if polar:
        p = torch.stack([torch.atan2(p[:, 1], p[:, 0]), torch.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2), p[:, 2]], dim=1)
    finite = torch.isfinite(p).all(dim=1)
    coor = ((torch.nan_to_num(p) - torch.tensor(lower, dtype=torch.float64)) / torch.tensor(interval, dtype=torch.float64)).long()
    kept = finite & (coor[:, 0] >= 0) & (coor[:, 0] < size[0]) & (coor[:, 1] >= 0) & (coor[:, 1] < size[1]) & \
        (coor[:, 2] >= 0) & (coor[:, 2] < 1)
    flat = coor[:, 1] * size[0] + coor[:, 0]
    return torch.where(kept, flat, torch.full_like(flat, -1)).reshape(points.shape[:-1])


def _adversarial(r_max: float, z_min: float) -> torch.Tensor:
    return torch.tensor([[-5.0, 0.0, 0.0], [-5.0, -0.0, 0.0], [-5.0, 1e-17, 0.0],  # φ = π, -π, π - tiny
                         [3.0, 4.0, z_min - 10.0], [3.0, 4.0, z_min - 20.5], [3.0, 4.0, z_min - 1e-9],
                         [r_max - 1e-6, 0.0, 0.0], [r_max, 0.0, 0.0], [1.0, 1.0, 9.999], [1.0, 1.0, 10.0],
                         [float("nan"), 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)


@pytest.mark.parametrize("kind", ["polar", "cartesian"])
def test_truncated_binning_is_their_voxel_index(kind):
    from polarbevdet.deploy.graph_ops import flat_cell_index as graph_cells

    geometry = reference_rig_geometry(1, image_size=(128, 352))
    frustum = make_frustum((128, 352), (8, 22), DepthBins(1.0, 60.0, 1.0), placement="official")
    points = torch.cat([frustum_to_bev(frustum, geometry).reshape(-1, 3), _adversarial(51.2, -10.0)])
    if kind == "polar":
        grid = PolarGrid(n_azimuth=256, n_radius=64)
        args = ((-math.pi, 0.0, -10.0), (2 * math.pi / 256, 0.8, 20.0), (256, 64), True)
    else:
        grid = CartesianGrid(n_x=128, n_y=128)
        args = ((-51.2, -51.2, -10.0), (0.8, 0.8, 20.0), (128, 128), False)
    ref = their_voxel_index(points, *args)
    ours = flat_cell_index(grid, points, "truncate")
    assert torch.equal(ours, ref)
    assert torch.equal(graph_cells(grid, points, "truncate")[:-12], ref[:-12])  # the export's twin (edges aside)
    row, col, valid = grid.cell_index(points.numpy(), "truncate")  # the numpy reference
    assert np.array_equal(np.where(valid, row * grid.shape[1] + col, -1), ref.numpy())
    floor = flat_cell_index(grid, points)
    differ = (floor != ref).nonzero().squeeze(1)
    assert len(differ) > 100  # far points below z_min: kept by truncation (the rig's lowest rays reach z ≈ -18 m)
    assert float(points[differ[:-6], 2].max()) < -10.0 or kind == "cartesian"
    if kind == "polar":
        assert ref[-12] == -1 and floor[-12] == 6 * 256  # φ = π at r = 5 m: dropped by theirs, row 6 column 0 for ours


# --------------------------------------------------------------------------------------- stereo pixel grid
def their_stereo_cost(prev_feat, cur_feat, prev_g2i, cur_g2i, prev_aug, cur_aug, depths, image_size, groups):
    """DepthNetSOLOFusion.gen_grid + calculate_cost_volumn, densely: the stride-4 grid at 4j + 2, (u, v, d, 1) through
    inv(img_aug), ×d, inv(global2img), the previous global2img, / max(z, 1e-5), the previous img_aug; px = u/W·2 − 1,
    valid where z > 1e-5 and |px|, |py| < 1; grid_sample(align_corners=False); group sums, mean over valid cameras."""
    b, n, c, hs, ws = cur_feat.shape
    k = depths.shape[2]
    h, w = image_size
    gy, gx = torch.meshgrid(torch.arange(hs), torch.arange(ws), indexing="ij")
    mesh = torch.stack([gx, gy], -1).to(torch.float64) * (h // hs) + (h // hs) / 2.0  # Hs, Ws, 2
    uvd1 = torch.cat([mesh.expand(b, n, k, hs, ws, 2), depths.unsqueeze(-1), torch.ones_like(depths).unsqueeze(-1)], -1)
    pts = torch.inverse(cur_aug)[:, :, None, None, None] @ uvd1.unsqueeze(-1)  # B, N, K, Hs, Ws, 4, 1
    pts = torch.cat([pts[..., :2, :] * pts[..., 2:3, :], pts[..., 2:, :]], dim=-2)
    glob = torch.inverse(cur_g2i)[:, :, None, None, None] @ pts
    prev = prev_g2i[:, :, None, None, None, None] @ glob.unsqueeze(1)  # B, M, N, K, Hs, Ws, 4, 1
    prev = torch.cat([prev[..., :2, :] / torch.clamp(prev[..., 2:3, :], min=1e-5), prev[..., 2:, :]], dim=-2)
    prev = (prev_aug[:, :, None, None, None, None] @ prev).squeeze(-1)
    px, py = prev[..., 0] / w * 2.0 - 1.0, prev[..., 1] / h * 2.0 - 1.0
    valid = (prev[..., 2] > 1e-5) & (px > -1) & (px < 1) & (py > -1) & (py < 1)  # B, M, N, K, Hs, Ws
    out = torch.zeros(b, n, groups, k, hs, ws, dtype=cur_feat.dtype)
    for m in range(prev_feat.shape[1]):
        g = torch.stack([px[:, m], py[:, m]], -1).reshape(b, n * k * hs, ws, 2).to(cur_feat.dtype)
        sampled = F.grid_sample(prev_feat[:, m], g, align_corners=False).reshape(b, c, n, k, hs, ws)
        prod = (cur_feat.permute(0, 1, 2, 3, 4).unsqueeze(3) * sampled.permute(0, 2, 1, 3, 4, 5))
        corr = prod.reshape(b, n, groups, c // groups, k, hs, ws).sum(3)
        out = out + corr * valid[:, m].unsqueeze(2).to(out.dtype)
    return out / valid.sum(1).clamp_min(1).unsqueeze(2).to(out.dtype)


def test_official_stereo_grid_is_their_cost_volume():
    torch.manual_seed(0)
    size, hs, ws = (64, 176), 16, 44
    geo = reference_rig_geometry(1, image_size=size)
    cur_pose, prev_pose = _motion(0.0, 0.0, 0.0), _motion(-1.5, 0.2, -0.03)
    prev_geo = CameraGeometry(pix_T_cam=geo.pix_T_cam, post_T_img=official_post_matrix(geo.post_T_img),
                              bev_T_cam=geo.bev_T_cam)
    cur_feat, prev_feat = torch.randn(1, 6, 8, hs, ws, dtype=torch.float64), torch.randn(1, 6, 8, hs, ws, dtype=torch.float64)
    depths = 2.0 + 30.0 * torch.rand(1, 6, 3, hs, ws, dtype=torch.float64)
    lin, tau = stereo_projection(geo, cur_pose.unsqueeze(0), prev_geo, prev_pose.unsqueeze(0))
    ours = cost_volume(cur_feat, prev_feat, lin, tau, depths, groups=4, image_size=size, pixel_offset=0.5)

    def g2i_aug(g, pose):
        k4 = torch.zeros(1, 6, 4, 4, dtype=torch.float64)
        k4[..., :3, :3], k4[..., 3, 3] = g.pix_T_cam, 1.0
        aug = torch.zeros(1, 6, 4, 4, dtype=torch.float64)
        aug[..., :2, :2], aug[..., :2, 3], aug[..., 2, 2], aug[..., 3, 3] = g.post_T_img[..., :2, :2], \
            g.post_T_img[..., :2, 2], 1.0, 1.0
        return k4 @ torch.inverse(pose @ g.bev_T_cam), aug

    (cg, ca), (pg, pa) = g2i_aug(geo, cur_pose), g2i_aug(prev_geo, prev_pose)
    ref = their_stereo_cost(prev_feat, cur_feat, pg, cg, pa, ca, depths, size, 4)
    torch.testing.assert_close(ours, ref, rtol=1e-9, atol=1e-9)
    centre = cost_volume(cur_feat, prev_feat, lin, tau, depths, groups=4, image_size=size)
    assert float((centre - ref).abs().max()) > 1e-2  # our grid is half a pixel off theirs


# --------------------------------------------------------------------------------------------- the inputs
def test_bgr_channel_order_is_mmlab_normalize_of_a_pil_image(real_a):
    from PIL import Image

    path = sorted((real_a / "samples" / "CAM_FRONT").glob("*.jpg"))[0]
    rgb = np.asarray(Image.open(path).resize((176, 99)), dtype=np.float32)  # PIL: RGB
    mean, std = np.array([123.675, 116.28, 103.53]), np.array([58.395, 57.12, 57.375])
    theirs = (rgb[..., ::-1] - mean) / std  # imnormalize(to_rgb=True): cv2 BGR2RGB swaps R and B, then RGB mean/std
    ours_batch = torch.from_numpy(((rgb - mean) / std).transpose(2, 0, 1)).to(torch.float32)  # what our batch holds
    got = ModelInputs(channel_order="bgr").images(ours_batch.view(1, 1, 3, 99, 176))[0, 0]
    torch.testing.assert_close(got, torch.from_numpy(theirs.transpose(2, 0, 1)).float(), rtol=1e-5, atol=1e-4)
    assert torch.equal(ModelInputs().images(ours_batch), ours_batch)


@pytest.mark.parametrize("resize,crop,flip,rotate", [(0.44, (0, 140), False, 0.0), (0.5, (23, 160), True, 0.0),
                                                     (0.47, (11, 150), True, 4.2), (0.41, (3, 120), False, -5.4)])
def test_official_post_matrix_is_their_img_transform(resize, crop, flip, rotate):
    from polarbevdet.data.loading.augment import ImageAug, image_aug_matrix

    fh, fw = 256, 704
    rot = torch.eye(2, dtype=torch.float64) * resize  # PrepareImageInputs.img_transform
    tran = -torch.tensor(crop, dtype=torch.float64)
    if flip:
        a, b = torch.tensor([[-1.0, 0.0], [0.0, 1.0]], dtype=torch.float64), torch.tensor([fw, 0.0], dtype=torch.float64)
        rot, tran = a @ rot, a @ tran + b
    h = rotate / 180 * np.pi
    a = torch.tensor([[np.cos(h), np.sin(h)], [-np.sin(h), np.cos(h)]], dtype=torch.float64)
    b = torch.tensor([fw / 2, fh / 2], dtype=torch.float64)
    rot, tran = a @ rot, a @ tran + (a @ -b + b)
    ours = torch.from_numpy(image_aug_matrix(ImageAug(resize=resize, crop_xy=crop, out_size=(fh, fw), flip=flip,
                                                      rotate_deg=rotate)))
    theirs = official_post_matrix(ours)
    torch.testing.assert_close(theirs[:2, :2], rot, rtol=0, atol=1e-12)
    torch.testing.assert_close(theirs[:2, 2], tran, rtol=0, atol=1e-9)
    assert float((ours[:2, 2] - tran).abs().max()) > 0.05  # ours is the exact (pixel-centre) matrix: not theirs


# ----------------------------------------------------------------------------- each switch on a real frame
SWITCHES = ["view_transformer.binning=truncate", "temporal.sample_positions=edge", "temporal.outer_padding=zeros",
            "temporal.time_channel=frames", "stereo.pixel_grid=official", "image_encoder.channel_order=bgr",
            "data.image_aug_matrix=official"]
DEFAULTS = ["view_transformer.binning=floor", "temporal.sample_positions=centre", "temporal.outer_padding=inside",
            "temporal.time_channel=timestamps", "stereo.pixel_grid=centre", "image_encoder.channel_order=rgb",
            "data.image_aug_matrix=exact"]


# the stage each switch acts on first: its change there is large; the heatmap then differs too
FIRST_STAGE = {"view_transformer.binning=truncate": "bev", "temporal.sample_positions=edge": "bev",
               "temporal.outer_padding=zeros": "bev", "temporal.time_channel=frames": "bev",
               "stereo.pixel_grid=official": "stereo_logits", "image_encoder.channel_order=bgr": "image_features",
               "data.image_aug_matrix=official": "depth_logits"}


@pytest.fixture(scope="module")
def switch_runs(real_a):
    """The second frame's outputs of tiny-temporal-stereo-polar (noisy weights) per switch, and the default's."""
    base = apply_overrides(get_preset("tiny-temporal-stereo-polar"), ["image_encoder.pretrained=none"])
    torch.manual_seed(0)
    weights = perturb(build_model(base).eval(), seed=5).state_dict()
    frames = real_frames(base, real_a)

    def run(sets):
        model = build_model(apply_overrides(base, sets)).eval()
        model.load_state_dict(weights)
        return run_frames(model, frames)[-1]

    return run([]), run(DEFAULTS), {s: run([s]) for s in SWITCHES}


def test_explicit_defaults_are_the_default(switch_runs):
    default, explicit, _ = switch_runs
    for name in ("image_features", "depth_logits", "stereo_logits", "bev"):
        assert torch.equal(getattr(default, name), getattr(explicit, name)), name
    assert torch.equal(default.head_out["heatmap"], explicit.head_out["heatmap"])


@pytest.mark.parametrize("switch", SWITCHES)
def test_each_switch_changes_the_outputs(switch_runs, switch):
    """A switch that changes nothing would be a defect: at the stage it acts on, the change is far above float32
    rounding (relative 1e-4, ~1000 ulp), and the detections' heatmap is not the default's."""
    default, _, runs = switch_runs
    stage = FIRST_STAGE[switch]
    a, b = getattr(default, stage), getattr(runs[switch], stage)
    relative = float((b - a).abs().max() / a.abs().max())
    assert relative > 1e-4, (switch, stage, relative)
    assert not torch.equal(runs[switch].head_out["heatmap"], default.head_out["heatmap"]), switch

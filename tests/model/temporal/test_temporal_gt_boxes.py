"""On a make-synthetic scene with a turning ego, GT boxes of frame t−1 moved by the alignment's own code path
(`relative_motion` + `transform_xy`, and `align_bev` on rendered footprints) land on the same instances' boxes at
frame t, with an independent BEV augmentation per frame as in training."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from polarbevdet.data.loading.augment import sample_bda
from polarbevdet.data.loading.dataset import bev_frame
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.geometry.grids_torch import cell_centres
from polarbevdet.model.config import ModelConfig
from polarbevdet.model.temporal.align import align_bev, relative_motion, sample_coords, transform_xy
from polarbevdet.synthetic import SyntheticConfig, make_synthetic


@pytest.fixture(scope="module")
def turning_scene(tmp_path_factory):
    """The make-synthetic scene whose ego turns most (its road is an arc), tables only (no sensor files)."""
    root = tmp_path_factory.mktemp("synth_turn")
    cfg = SyntheticConfig(seed=0, scenes=3, samples_per_scene=8, objects_per_scene=40, tables_only=True, workers=0)
    make_synthetic(root / "data", cfg)
    recs = load_samples(root / "data", cfg.version, check_files=False)
    scenes: dict[str, list] = {}
    for r in recs:
        scenes.setdefault(r.scene_token, []).append(r)
    yaw = lambda r: math.atan2(r.global_T_ego[1, 0], r.global_T_ego[0, 0])  # noqa: E731
    turn = lambda rs: abs(yaw(rs[-1]) - yaw(rs[0]))  # noqa: E731
    scene = max(scenes.values(), key=turn)
    scene.sort(key=lambda r: r.timestamp)
    assert turn(scene) > math.radians(1.5)  # the ego does turn (radius 300-900 m arcs)
    return scene


_CFG = ModelConfig()
_CFG.data.filter_empty_gt = False  # every GT box (with its instance token), not only those with points


def _frame(rec, rng):
    """`DetectionDataset`'s BEV frame and GT (`bev_frame`) under a BDA draw of the default augmentation."""
    f = bev_frame(rec, _CFG, sample_bda(rng, cfg=_CFG.augment, train=True))
    speed = np.linalg.norm(rec.gt.velocity_global[f.kept], axis=1)  # NaN for single-annotation instances
    tokens = [rec.gt.instance_tokens[i] for i in f.kept.tolist()]
    static = {tok for tok, v in zip(tokens, speed) if np.isfinite(v) and v < 1e-3}
    return {"boxes": f.boxes, "g": torch.from_numpy(f.global_T_bev), "tokens": tokens, "static": static,
            "t": rec.timestamp}


def _pairs(scene, seed):
    rng = np.random.default_rng(seed)
    frames = [_frame(r, rng) for r in scene]
    return [(frames[k - 1], frames[k]) for k in range(1, len(frames))] + [(frames[0], frames[-1])]


def _matched(prev, cur, static: bool):
    common = [t for t in prev["tokens"] if t in cur["tokens"]]
    if static:
        common = [t for t in common if t in prev["static"] and t in cur["static"]]
    else:
        common = [t for t in common if t not in prev["static"] and t not in cur["static"]]
    ip = [prev["tokens"].index(t) for t in common]
    ic = [cur["tokens"].index(t) for t in common]
    return prev["boxes"][ip], cur["boxes"][ic]


def _move(boxes, cur_T_prev):
    """Centre and heading of BEV boxes (M, 9) mapped by the alignment's point transform."""
    centre = torch.from_numpy(boxes[:, :2])[None]  # 1, M, 2
    tip = centre + torch.from_numpy(np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], 1))[None]
    moved, moved_tip = transform_xy(cur_T_prev[None], centre)[0], transform_xy(cur_T_prev[None], tip)[0]
    d = moved_tip - moved
    return moved.numpy(), torch.atan2(d[:, 1], d[:, 0]).numpy()


def test_static_boxes_land_on_their_next_frame_boxes(turning_scene):
    """The motion is exact in 3D (to the tables' mm rounding). The alignment works in the BEV plane z = 0, as
    the authors' (rows/cols x, y, t of the 4x4): a box centre at height z then also moves by z times the change
    of the ego's pitch/roll between the frames (the synthetic sway: < 0.01 rad)."""
    worst_3d, worst_xy, worst_yaw, n = 0.0, 0.0, 0.0, 0
    for prev, cur in _pairs(turning_scene, seed=0):
        bp, bc = _matched(prev, cur, static=True)
        cur_T_prev = relative_motion(cur["g"], prev["g"])  # prev BEV -> cur BEV
        xy, yaw = _move(bp, cur_T_prev)
        p3 = np.concatenate([bp[:, :3], np.ones((len(bp), 1))], 1) @ cur_T_prev.numpy().T  # M, 4
        dyaw = np.abs((yaw - bc[:, 6] + math.pi) % (2 * math.pi) - math.pi)
        worst_3d = max(worst_3d, float(np.abs(p3[:, :3] - bc[:, :3]).max(initial=0)))
        tilt_allowance = 0.01 * np.abs(bp[:, 2:3])  # M, 1
        worst_xy = max(worst_xy, float((np.abs(xy - bc[:, :2]) - tilt_allowance).max(initial=0)))
        worst_yaw = max(worst_yaw, float(dyaw.max(initial=0)))
        n += len(bp)
    print(f"static boxes: {n} matches, max 3D centre error {worst_3d * 1000:.2f} mm, BEV-plane error beyond the "
          f"tilt allowance {worst_xy * 1000:.2f} mm, max yaw error {worst_yaw:.2e} rad")
    assert n > 50
    assert worst_3d < 2e-3  # the tables round translations to the mm
    assert worst_xy < 2e-3
    assert worst_yaw < 1e-3


def test_moving_boxes_land_after_their_own_displacement(turning_scene):
    """Moving instances land on their next box once their own motion v·Δt (the GT velocity, mapped by the same
    linear part) is added; without it they miss by metres: the ego-motion part is exact, the rest is theirs."""
    worst, worst_raw, n = 0.0, 0.0, 0
    for prev, cur in _pairs(turning_scene, seed=1)[:-1]:  # consecutive frames
        bp, bc = _matched(prev, cur, static=False)
        ok = np.isfinite(bp[:, 7:9]).all(1) & np.isfinite(bc[:, 7:9]).all(1)
        bp, bc = bp[ok], bc[ok]
        cur_T_prev = relative_motion(cur["g"], prev["g"])
        xy, _ = _move(bp, cur_T_prev)
        dt = 1e-6 * (cur["t"] - prev["t"])
        lin = cur_T_prev[:2, :2].numpy()
        v = 0.5 * (bp[:, 7:9] @ lin.T + bc[:, 7:9])  # mean velocity over the interval, in the current BEV
        worst = max(worst, float(np.linalg.norm(xy + v * dt - bc[:, :2], axis=1).max(initial=0)))
        worst_raw = max(worst_raw, float(np.linalg.norm(xy - bc[:, :2], axis=1).max(initial=0)))
        n += len(bp)
    print(f"moving boxes: {n} matches, max error {worst:.3f} m with v·Δt, {worst_raw:.2f} m without")
    assert n > 20 and worst_raw > 1.0
    assert worst < 0.1


def _footprints(grid, boxes, soft=0.75):
    """Smooth footprint map (1, 1, rows, cols) of BEV boxes, sampled at the grid's cell centres: per box
    g(along; l)·g(across; w), g(x; e) = σ((e/2 + x)/soft)·σ((e/2 − x)/soft) (smooth, unlike σ(e/2 − |x|))."""
    g = lambda x, e: torch.sigmoid((e / 2 + x) / soft) * torch.sigmoid((e / 2 - x) / soft)  # noqa: E731
    c = cell_centres(grid, torch.float64).reshape(-1, 2)  # R·C, 2
    out = torch.zeros(c.shape[0], dtype=torch.float64)
    for x, y, _, l, w, _, yaw, _, _ in boxes:
        d = c - torch.tensor([x, y], dtype=torch.float64)
        along = d[:, 0] * math.cos(yaw) + d[:, 1] * math.sin(yaw)
        across = -d[:, 0] * math.sin(yaw) + d[:, 1] * math.cos(yaw)
        out += g(along, l) * g(across, w)
    return out.reshape(1, 1, *grid.shape)


@pytest.mark.parametrize("grid", [PolarGrid(), CartesianGrid()], ids=["polar", "cartesian"])
def test_aligned_footprints_land_on_the_next_frame(turning_scene, grid):
    """The static boxes rendered in frame t−1's BEV map and aligned by `align_bev` match frame t's rendering
    within interpolation error; without motion compensation they do not."""
    soft = 0.75
    # bilinear error bound (1/8)(h_u² + h_v²)·sup|f_ee|: |g''| ≤ (2·0.0962 + 2·0.25²)/soft², |g'| ≤ 0.25/soft, so
    # any second directional derivative of g·g is ≤ 0.38/soft²; cells at most 1/0.95 larger (BDA scale);
    # polar: h_u = r_max·Δθ plus the curvature term r_max·Δθ²·sup|f'| (chain rule in θ)
    if isinstance(grid, PolarGrid):
        h_u, h_v = grid.r_max * grid.azimuth_step, grid.radius_step
        extra = grid.r_max * grid.azimuth_step**2 * 0.5 / soft / 8
    else:
        h_u, h_v, extra = grid.x_step, grid.y_step, 0.0
    bound = ((h_u**2 + h_v**2) * 0.38 / soft**2 / 8 + extra) / 0.95**2
    worst, worst_uncomp = 0.0, 0.0
    for prev, cur in _pairs(turning_scene, seed=2):
        bp, bc = _matched(prev, cur, static=True)
        prev_map, cur_map = _footprints(grid, bp, soft), _footprints(grid, bc, soft)
        m = relative_motion(prev["g"][None], cur["g"][None])
        aligned = align_bev(prev_map, m, grid, circular_azimuth=True)
        rows, cols = grid.shape
        u, v, inside = sample_coords(grid, m)
        seen = inside & (v >= 0) & (v <= rows - 1)  # not in the clamped half-cell margins
        if isinstance(grid, CartesianGrid):
            seen &= (u >= 0) & (u <= cols - 1)
        seen = seen[0]
        worst = max(worst, float((aligned - cur_map)[0, 0][seen].abs().max()))
        worst_uncomp = max(worst_uncomp, float((prev_map - cur_map)[0, 0][seen].abs().max()))
    print(f"{type(grid).__name__} footprints: max error {worst:.3f} aligned (bound {bound:.3f}), "
          f"{worst_uncomp:.3f} not aligned")
    assert worst < bound and worst_uncomp > 0.5

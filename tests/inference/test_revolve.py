"""The revolving test's geometry (`polarbevdet.inference.revolve`) on the real rigs of real-a / real-b.

- the permutation is the paper's revolved view; k = 6 (and 0) is the identity;
- mode "slots": slot j gets image perm[j] with slot j's own pix_T_cam / bev_T_cam; mode "rig": image, lens
  and augmentation of camera perm[j], its true pose turned by k·60° about the rig centre, world poses kept;
- the per-slot yaw differences of the real rigs (about −55° / −70°), their mean exactly −60°·k;
- the rotation centre: the rig centre is the least-squares centre of the slot motions, and turning about it
  keeps every frustum point's radius (a polar BEV map only shifts in azimuth), the ego origin does not.
The export path and the oracles: tests/inference/test_revolve_oracles.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from polarbevdet.data.loading.augment import camera_center
from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.data.classes import CAMERA_CHANNELS
from polarbevdet.data.loading.dataset import DetectionDataset, collate
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.inference.revolve import (
    permute_cameras,
    revolve_angle,
    revolve_batch,
    revolve_permutation,
    rig_centers,
    rotate_detections,
    slot_yaw_differences,
    turn_about,
)
from polarbevdet.model.config import apply_overrides
from polarbevdet.model.presets import get_preset
from polarbevdet.model.frustum import DepthBins, frustum_to_bev, make_frustum
from polarbevdet.model.heads.decode import Detections

F, FR, FL, B, BL, BR = CAMERA_CHANNELS  # the data layer's order
RIGS = {"real-a": "v1.0-mini", "real-b": "v1.0-trainval"}


@pytest.fixture(scope="module")
def cfg():
    return apply_overrides(get_preset("tiny-polar"), ["data.image_size=64,160"])


@pytest.fixture(scope="module")
def real_batch(real_a, cfg):
    """real-a's key frame as the detector gets it at test time (B = 1)."""
    recs = load_samples(real_a, RIGS["real-a"])
    return collate([DetectionDataset(recs, dataroot=real_a, cfg=cfg, train=False)[0]])


def rig(root, version) -> np.ndarray:
    rec = load_samples(root, version)[0]
    return np.stack([c.keyego_T_cam(rec.global_T_ego) for c in rec.cameras])  # N, 4, 4 key ego <- camera


def yaw_deg(m) -> float:
    axis = np.asarray(m)[:3, :3] @ np.array([0.0, 0.0, 1.0])  # optical axis
    return math.degrees(math.atan2(axis[1], axis[0]))


def test_permutation_is_the_papers_revolved_view():
    fed = lambda k: {CAMERA_CHANNELS[j]: CAMERA_CHANNELS[p] for j, p in enumerate(revolve_permutation(k))}  # noqa: E731
    assert fed(1) == {F: FL, FR: F, BR: FR, B: BR, BL: B, FL: BL}
    # the paper: the positions [FL, F, FR, BR, B, BL] now hold [BL, FL, F, FR, BR, B]
    assert [fed(1)[p] for p in (FL, F, FR, BR, B, BL)] == [BL, FL, F, FR, BR, B]
    assert fed(2) == {slot: fed(1)[fed(1)[slot]] for slot in CAMERA_CHANNELS}  # two slots = one slot twice
    assert revolve_permutation(6) == revolve_permutation(0) == list(range(6))
    assert revolve_angle(1) == math.pi / 3 and revolve_angle(6) == 2 * math.pi


@pytest.mark.parametrize("k", [1, 2])
def test_slots_mode_feeds_each_image_with_the_slots_calibration(real_batch, k):
    perm = revolve_permutation(k)
    got, centers = revolve_batch(real_batch, k=k, mode="slots")
    g, o = got.geometry, real_batch.geometry
    for j in range(6):
        assert torch.equal(got.images[:, j], real_batch.images[:, perm[j]])
        assert torch.equal(g.pix_T_cam[:, j], o.pix_T_cam[:, j]) and torch.equal(g.bev_T_cam[:, j], o.bev_T_cam[:, j])
        assert torch.equal(g.post_T_img[:, j], o.post_T_img[:, perm[j]])  # the image's own pixels
    front = CAMERA_CHANNELS.index(F)
    src = CAMERA_CHANNELS.index(FL if k == 1 else BL)
    assert torch.equal(got.images[0, front], real_batch.images[0, src])  # FRONT_LEFT (k=2: BACK_LEFT) at FRONT
    assert not torch.equal(o.pix_T_cam[0, front], o.pix_T_cam[0, CAMERA_CHANNELS.index(B)])  # slots differ
    assert got.global_T_bev is real_batch.global_T_bev and got.gt_boxes is real_batch.gt_boxes
    assert torch.allclose(centers, torch.zeros(1, 2, dtype=torch.float64), atol=1e-9)  # align_camera_center


@pytest.mark.parametrize("k", [1, 2])
def test_rig_mode_turns_the_rig_and_keeps_every_camera_where_it_is_in_the_world(real_batch, real_a, k):
    perm = revolve_permutation(k)
    got, _ = revolve_batch(real_batch, k=k, mode="rig")
    g, o = got.geometry, real_batch.geometry
    a = revolve_angle(k)
    turn = np.array([[math.cos(a), math.sin(a), 0, 0], [-math.sin(a), math.cos(a), 0, 0], [0, 0, 1, 0],
                     [0, 0, 0, 1]])  # clockwise by a about the BEV origin = the rig centre (align_camera_center)
    slot_dyaw, slot_shift = [], []
    for j in range(6):
        s = perm[j]
        assert torch.equal(got.images[:, j], real_batch.images[:, s])
        assert torch.equal(g.pix_T_cam[:, j], o.pix_T_cam[:, s]) and torch.equal(g.post_T_img[:, j], o.post_T_img[:, s])
        np.testing.assert_allclose(g.bev_T_cam[0, j].numpy(), turn @ o.bev_T_cam[0, s].numpy(), atol=1e-12)
        world_now = got.global_T_bev[0].numpy() @ g.bev_T_cam[0, j].numpy()
        np.testing.assert_allclose(world_now, real_batch.global_T_bev[0].numpy() @ o.bev_T_cam[0, s].numpy(),
                                   atol=1e-6)  # the images are real: each camera stays where it was
        slot_dyaw.append((yaw_deg(g.bev_T_cam[0, j]) - yaw_deg(o.bev_T_cam[0, j]) + 180) % 360 - 180)
        slot_shift.append(float(np.linalg.norm(g.bev_T_cam[0, j, :2, 3] - o.bev_T_cam[0, j, :2, 3])))
    # the turned camera sits near the slot it is fed at (the rig is not 60 degrees apart)
    assert max(abs(d) for d in slot_dyaw) < (11.3 if k == 1 else 20.7), slot_dyaw  # measured 11.26 / 20.61
    assert max(slot_shift) < 0.75, slot_shift  # measured 0.71 m (k = 1)
    assert torch.allclose(rig_centers(g.bev_T_cam), rig_centers(o.bev_T_cam), atol=1e-12)  # still the BEV origin
    assert torch.equal(got.ego_T_bev, real_batch.ego_T_bev) and got.gt_boxes is real_batch.gt_boxes


@pytest.mark.parametrize("mode", ["rig", "slots"])
def test_six_slots_is_the_identity(real_batch, mode):
    got, _ = revolve_batch(real_batch, k=6, mode=mode)
    assert torch.equal(got.images, real_batch.images)
    for name in ("pix_T_cam", "post_T_img", "bev_T_cam"):
        assert torch.allclose(getattr(got.geometry, name), getattr(real_batch.geometry, name), atol=1e-12), name
    assert torch.allclose(got.global_T_bev, real_batch.global_T_bev, atol=1e-9)
    same = permute_cameras(real_batch, list(range(6)))
    assert torch.equal(same.images, real_batch.images)


# measured on real-a and real-b (the same rig, within 0.05 degrees), slots FRONT, FRONT_RIGHT, FRONT_LEFT,
# BACK, BACK_LEFT, BACK_RIGHT
SLOT_YAWS = {1: [-54.84, -56.72, -53.43, -69.35, -71.26, -54.39], 2: [-108.27, -111.56, -124.69, -123.74, -140.61,
                                                                       -111.11]}


@pytest.mark.parametrize("name", sorted(RIGS))
@pytest.mark.parametrize("k", [1, 2])
def test_slot_yaw_differences_of_the_real_rigs(request, name, k):
    root = request.getfixturevalue(name.replace("-", "_"))
    ego_T_cams = rig(root, RIGS[name])
    d = slot_yaw_differences(ego_T_cams, k)
    assert list(d) == list(CAMERA_CHANNELS)
    np.testing.assert_allclose(list(d.values()), SLOT_YAWS[k], atol=0.05)
    assert abs(np.mean(list(d.values())) + 60.0 * k) < 1e-9  # exactly the rig's turn, whatever the rig
    # independently: the turned content of slot j is camera perm[j]'s optical axis, seen by slot j's pose
    perm = revolve_permutation(k)
    for j, slot in enumerate(CAMERA_CHANNELS):
        assert abs((yaw_deg(ego_T_cams[j]) - yaw_deg(ego_T_cams[perm[j]]) - d[slot] + 180) % 360 - 180) < 1e-9


@pytest.mark.parametrize("name", sorted(RIGS))
@pytest.mark.parametrize("k", [1, 2])
def test_the_rig_centre_is_the_least_squares_centre_of_the_slot_motions(request, name, k):
    """min_q Σ_j |R(p_src − q) + q − p_slot|² for the turn R by −60°·k: (I − R) q = mean(p_slot − R p_src),
    and the means of the slot and source positions are both the camera centre c, so q = c for any rig."""
    ego_T_cams = rig(request.getfixturevalue(name.replace("-", "_")), RIGS[name])
    perm = revolve_permutation(k)
    p = ego_T_cams[:, :2, 3]  # N, 2 camera positions (key ego)
    a = -revolve_angle(k)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    q = np.linalg.solve(np.eye(2) - rot, np.mean([p[j] - rot @ p[perm[j]] for j in range(6)], axis=0))
    c = camera_center(ego_T_cams)[:2]
    np.testing.assert_allclose(q, c, atol=1e-12)

    def rms(q):
        return math.sqrt(np.mean([np.sum((rot @ (p[perm[j]] - q) + q - p[j]) ** 2) for j in range(6)]))

    assert rms(c) < 0.43 and rms(np.zeros(2)) > 2.3 * rms(c), (rms(c), rms(np.zeros(2)))  # 0.42 vs 1.02 m (a, k=1)
    assert 0.9 < np.linalg.norm(c) < 1.2  # the rig centre is about a metre ahead of the rear axle


def test_turning_about_the_rig_centre_only_shifts_a_polar_map_in_azimuth(real_batch, cfg):
    """The polar grid's pole is the BEV origin = the rig centre: the rig turned about it lifts every frustum
    point to the same radius at azimuth − 60°, so the polar BEV map is the original one shifted by 60° of
    columns (exactly rotation-equivariant); turned about the ego origin, radii change by up to |c|."""
    h, w = cfg.data.image_size
    frustum = make_frustum((h, w), (h // 16, w // 16), DepthBins(start=1.0, stop=52.0, step=5.0))  # D, Hf, Wf, 3
    a = revolve_angle(1)
    pts = lambda geo: frustum_to_bev(frustum, geo)[0].reshape(6, -1, 3)  # noqa: E731  N, P, 3
    got, _ = revolve_batch(real_batch, k=1, mode="rig")
    perm = revolve_permutation(1)
    before, after = pts(real_batch.geometry)[perm], pts(got.geometry)  # slot j of `after` is camera perm[j]
    r0, r1 = before[..., :2].norm(dim=-1), after[..., :2].norm(dim=-1)
    assert (r1 - r0).abs().max() < 1e-9
    dth = torch.atan2(after[..., 1], after[..., 0]) - torch.atan2(before[..., 1], before[..., 0])
    assert (torch.remainder(dth + a + math.pi, 2 * math.pi) - math.pi).abs().max() < 1e-9
    # counterfactual: the same turn about the ego origin (at −c in the BEV frame)
    ego_origin = torch.as_tensor(np.linalg.inv(real_batch.ego_T_bev[0].numpy())[:2, 3])[None]
    turn = turn_about(-a, ego_origin)  # 1, 4, 4
    moved = (turn[:, None] @ real_batch.geometry.bev_T_cam.double())[:, perm]
    other = frustum_to_bev(frustum, CameraGeometry(pix_T_cam=got.geometry.pix_T_cam,
                                                   post_T_img=got.geometry.post_T_img, bev_T_cam=moved))
    r2 = other[0].reshape(6, -1, 3)[..., :2].norm(dim=-1)
    c = float(ego_origin.norm())
    assert abs(float((r2 - r0).abs().max()) - c) < 0.01 and c > 0.8  # |(R − I) c| = |c| at 60°: > a 0.8 m row


def test_rotate_detections_about_a_centre():
    boxes = torch.tensor([[3.0, 1.0, 0.5, 4.0, 2.0, 1.5, 0.1, 1.0, 0.0]])
    det = Detections(boxes=boxes, scores=torch.tensor([0.5]), labels=torch.tensor([0]))
    out = rotate_detections(det, math.pi / 2, center=(1.0, 1.0)).boxes[0]
    torch.testing.assert_close(out, torch.tensor([1.0, 3.0, 0.5, 4.0, 2.0, 1.5, 0.1 + math.pi / 2, 0.0, 1.0]))
    back = rotate_detections(rotate_detections(det, 1.0, center=(1.0, 1.0)), -1.0, center=(1.0, 1.0))
    torch.testing.assert_close(back.boxes, boxes)
    wrapped = rotate_detections(det, 3.1).boxes[0, 6]
    assert -math.pi <= float(wrapped) < math.pi and abs(float(wrapped) - (0.1 + 3.1 - 2 * math.pi)) < 1e-6
    m = turn_about(0.7, torch.tensor([[2.0, -1.0]], dtype=torch.float64))[0]
    torch.testing.assert_close(m[:2, :2] @ torch.tensor([2.0, -1.0], dtype=torch.float64) + m[:2, 3],
                               torch.tensor([2.0, -1.0], dtype=torch.float64))  # the centre is fixed

"""The revolving test (paper "Polar vs. Cartesian on robustness to different azimuths", after AeDet).

The vehicle is turned clockwise by K camera slots relative to its cameras: the clockwise ring of the six
nuScenes cameras (the rig `CAMERA_CHANNELS`, always revolved by this fixed ring) is
    FRONT → FRONT_RIGHT → BACK_RIGHT → BACK → BACK_LEFT → FRONT_LEFT → FRONT
(slot yaws about 0°, −55°, −110°, 180°, 110°, 55°), and with K = 1 the FRONT_LEFT image is fed at slot FRONT,
FRONT at FRONT_RIGHT, …, BACK_LEFT at FRONT_LEFT — the paper's "revolved view" ([FL, F, FR, BR, B, BL] →
[BL, FL, F, FR, BR, B]). `revolve_permutation(K)[j]` is the camera whose image is fed at slot j.

The angle. The real rig is not 60° apart: the per-slot yaw differences yaw(slot) − yaw(source) of the real
rigs (`slot_yaw_differences`, real-a and real-b) are −54.8°, −56.7°, −53.4°, −69.4°, −71.3°, −54.4° at K = 1
(slots FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT, BACK_RIGHT). Over the ring they sum to exactly −360°
for any rig, so their mean is exactly −60°·K: `revolve_angle(K) = K · 2π/6` is the rig's rotation.

Two modes say what each slot's calibration is (`REVOLVE_MODES`):
- "rig" (default): the whole rig is turned clockwise by revolve_angle(K) about the rig centre, as a turned
  vehicle would carry it. Every image keeps its own lens (pix_T_cam) and augmentation (post_T_img) and its
  true pose turned by the angle: bev'_T_cam = R_c(−angle) · bev_T_cam, R_c the rotation about the rig centre
  c. The world the model sees is the true one expressed in the turned vehicle frame bev' (bev'_T_bev =
  R_c(−angle)), exactly and consistently over all cameras, so a rotation-equivariant perceiver loses
  nothing. The BEV frame's place in the world turns with it (global_T_bev' = global_T_bev · R_c(−angle)⁻¹),
  so a temporal model's ego-motion alignment is that of the turned vehicle (history stays aligned).
  Each camera now sits within 11.3° / 0.72 m of the slot it is fed at (the rig is not 60° apart).
- "slots": the image is fed with the calibration of the slot (the slot's pix_T_cam and bev_T_cam; post_T_img
  still moves with its image, it describes the image's own pixels). Each camera's content is then turned by
  its own slot yaw difference (−53° … −71°, not −60°), and the BACK slot's 110° lens is applied to a 70°
  image (and the reverse), so even a perfect perceiver misplaces far objects by metres: the exact lift of
  tests/inference/test_revolve_oracles.py (NDS 0.992 / mAP 0.988 on data_samples, unchanged in mode "rig")
  drops to 0.434 / 0.386 at K = 1 and 0.325 / 0.194 at K = 2. It measures the rig's irregularity more than
  azimuth robustness (the paper's polar drop is −0.003 mAP); kept for comparison.

The rotation centre. Predictions, made in the turned frame bev', are rotated back counter-clockwise by
revolve_angle(K) about the rig centre c = mean xy of the six camera positions in the BEV frame
(`rig_centers`) before export, and scored against the unmodified GT. c is the BEV origin (0, 0) with
`data.align_camera_center` (every preset): the polar grid's pole, the one point about which a polar grid is
rotation-equivariant (a turn about it only shifts the map in azimuth), so turning about it keeps the revolved input a
valid camera-centred BEV frame (the mean camera position stays the origin). It is also the unique centre of
the best rigid 60°·K turn carrying each source camera's position onto its slot (least squares over the six
pairs: (I − R)q = mean(p_slot) − R·mean(p_source) = (I − R)c), and the per-slot motions' fixed points lie
around it (rms misfit 0.42 m about c, 1.02 m about the ego origin, real-a, K = 1). The ego origin (rear
axle, 0.93–1.14 m behind c in the real rigs) would move the rig off the grid's pole by 2·sin(30°K)·|c|.
Without `align_camera_center` c is still the rig centre, now off the BEV origin.

Temporal models get the same revolve on every frame (`inference.predict` applies it to every batch; in
"rig" mode with each frame's own rig centre and the turned global_T_bev).

Other rigs (`RevolveRig`, from the batch's `camera_channels` and camera yaws). The test is defined when the rig
is regular: N >= 2 cameras whose yaws (optical axes in the BEV frame) are evenly spaced around the full turn,
each within `REGULAR_TOLERANCE_DEG` (10°) of the spacing 360°/N fitted to them; the ring is then the cameras in
clockwise order and one slot is 360°/N (`revolve_angle(K, N)`). Any other rig (a front-only or a front/side rig
such as a Waymo-like five-camera one, ±115° of coverage) is a one-line `UserError` that names the yaws. The
nuScenes rig is not regular by that rule (its cameras sit up to 11.3° off 60° spacing); it keeps the fixed ring
above, as the paper does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import torch

from polarbevdet.data.loading.batch import Batch, CameraGeometry
from polarbevdet.data.classes import CAMERA_CHANNELS
from polarbevdet.errors import UserError
from polarbevdet.inference.revolve_options import REVOLVE_MODES  # noqa: F401 - re-exported for its callers
from polarbevdet.model.heads.decode import Detections

CLOCKWISE_RING: tuple[str, ...] = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT",
                                   "CAM_FRONT_LEFT")
REGULAR_TOLERANCE_DEG = 10.0  # a regular rig: every camera within this of even spacing around the full turn


@dataclass(frozen=True)
class RevolveRig:
    """A rig the revolving test can turn: its cameras in slot order and `ring`, their slot indices in clockwise
    order (one revolve slot = 360° / N)."""

    channels: tuple[str, ...]
    ring: tuple[int, ...]

    def permutation(self, k: int = 1) -> list[int]:
        """perm[j] = slot index of the camera whose image is fed at slot j (the camera k slots counter-clockwise
        of slot j: the vehicle turned clockwise by k slots)."""
        pos = {slot: i for i, slot in enumerate(self.ring)}
        n = len(self.ring)
        return [self.ring[(pos[j] - k) % n] for j in range(n)]


NUSCENES_RIG = RevolveRig(CAMERA_CHANNELS, tuple(CAMERA_CHANNELS.index(c) for c in CLOCKWISE_RING))


def camera_yaws_deg(bev_T_cam: np.ndarray | torch.Tensor) -> np.ndarray:
    """Yaw (degrees, counter-clockwise from +x) of each camera's optical axis, (N, 4, 4) -> (N,)."""
    m = np.asarray(bev_T_cam.detach().cpu() if isinstance(bev_T_cam, torch.Tensor) else bev_T_cam, np.float64)
    axis = m[:, :3, 2]  # N, 3  camera +z in the BEV frame
    return np.degrees(np.arctan2(axis[:, 1], axis[:, 0]))


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def regular_ring(yaws_deg: Sequence[float]) -> tuple[tuple[int, ...], float]:
    """(the cameras' indices in clockwise order, starting at the one nearest straight ahead; the largest
    deviation in degrees of a camera from even spacing 360°/N about the best phase)."""
    yaw = np.asarray(yaws_deg, dtype=np.float64).reshape(-1)
    n = yaw.size
    start = int(np.argmin(np.abs(_wrap_deg(yaw))))
    clockwise = _wrap_deg(yaw[start] - yaw) % 360.0  # N  degrees clockwise from the start camera
    ring = tuple(int(i) for i in np.lexsort((np.arange(n), clockwise)))
    step = 360.0 / n
    phased = np.radians(yaw[list(ring)] + step * np.arange(n))  # all equal on an evenly spaced rig
    phase = math.degrees(math.atan2(np.sin(phased).mean(), np.cos(phased).mean()))
    return ring, float(np.abs(_wrap_deg(np.degrees(phased) - phase)).max())


def revolve_rig(channels: Sequence[str], yaws_deg: Sequence[float]) -> RevolveRig:
    """The rig of the revolving test: nuScenes' six cameras keep the fixed ring (`NUSCENES_RIG`); another rig
    must be regular (module docstring), else a one-line `UserError` says why."""
    channels = tuple(channels)
    if channels == CAMERA_CHANNELS:
        return NUSCENES_RIG
    yaws = [float(y) for y in yaws_deg]
    named = ", ".join(f"{c} {round(y, 1) + 0.0:.1f}°" for c, y in zip(channels, yaws))  # + 0.0: no "-0.0"
    if len(channels) < 2:
        raise UserError(f"revolve test: the rig has {len(channels)} camera(s) ({named or 'none'}); turning it by "
                        "one camera slot needs at least 2 cameras evenly spaced around the full turn")
    ring, off = regular_ring(yaws)
    if off > REGULAR_TOLERANCE_DEG:
        raise UserError(f"revolve test: the rig is not regular: its {len(channels)} cameras ({named}) are not evenly "
                        f"spaced around the full turn ({360 / len(channels):.1f}° apart, within "
                        f"{REGULAR_TOLERANCE_DEG:g}°; one is {off:.1f}° off), so turning it by one camera slot is "
                        "not defined")
    return RevolveRig(channels, ring)


def batch_rig(batch: Batch) -> RevolveRig:
    """The rig of a batch: its `camera_channels` (a batch without names and with six cameras is taken to be
    nuScenes', as before the data layer named them) and the yaws of its first sample's cameras."""
    n = batch.geometry.num_cameras
    channels = tuple(batch.camera_channels) or (CAMERA_CHANNELS if n == 6 else tuple(f"camera {j}" for j in range(n)))
    if len(channels) != n:
        raise ValueError(f"batch names {len(channels)} cameras but holds {n}")
    if channels == CAMERA_CHANNELS:
        return NUSCENES_RIG
    return revolve_rig(channels, camera_yaws_deg(batch.geometry.bev_T_cam[0]))


def infos_rig(samples) -> RevolveRig | None:
    """The revolving test's rig of an info file (`InfoSet`: its `camera_channels` and its first sample's camera
    yaws in the key ego frame), checked before any inference: an irregular rig is a one-line `UserError`. None for
    an empty file."""
    if not len(samples):
        return None
    rec = samples[0]
    channels = tuple(getattr(samples, "camera_channels", ())) or tuple(c.channel for c in rec.cameras)
    if channels == CAMERA_CHANNELS:
        return NUSCENES_RIG
    if tuple(c.channel for c in rec.cameras) != channels:
        raise UserError(f"revolve test: sample {rec.token} lacks cameras of the rig {', '.join(channels)}")
    return revolve_rig(channels, camera_yaws_deg(np.stack([c.keyego_T_cam(rec.global_T_ego) for c in rec.cameras])))


def revolve_permutation(k: int = 1, rig: RevolveRig = NUSCENES_RIG) -> list[int]:
    """perm[j] = index (in the rig's slot order, CAMERA_CHANNELS by default) of the camera whose image is fed at
    slot j."""
    return rig.permutation(k)


def revolve_angle(k: int = 1, num_cameras: int = len(CLOCKWISE_RING)) -> float:
    """Radians the rig is turned clockwise by a revolve of k slots, = how far predictions are turned back: k · 2π/N
    (N = 6: k · 60°)."""
    return k * 2.0 * math.pi / num_cameras


def rig_centers(bev_T_cam: torch.Tensor) -> torch.Tensor:
    """Mean xy of the camera positions, (B, N, 4, 4) -> (B, 2) float64 (0 with data.align_camera_center)."""
    return bev_T_cam[..., :2, 3].to(torch.float64).mean(dim=-2)  # B, 2


def turn_about(angle: float, centers: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) float64: rotation by `angle` (counter-clockwise, about z) about each (x, y) of `centers`."""
    c, s = math.cos(angle), math.sin(angle)
    q = centers.to(torch.float64)  # B, 2
    m = torch.eye(4, dtype=torch.float64, device=q.device).repeat(q.shape[0], 1, 1)  # B, 4, 4
    rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float64, device=q.device)
    m[:, :2, :2] = rot
    m[:, :2, 3] = q - q @ rot.T  # q − R q
    return m


def permute_cameras(batch: Batch, perm: Sequence[int]) -> Batch:
    """Mode "slots": feed image perm[j] at slot j; every slot keeps its own pix_T_cam and bev_T_cam.

    post_T_img (and the depth target) move with their image: they describe the image's own pixels."""
    idx = torch.as_tensor(list(perm), dtype=torch.long)
    move = lambda t: None if t is None else t.index_select(1, idx.to(t.device))  # noqa: E731
    return replace(batch, images=move(batch.images), depth_target=move(batch.depth_target),  # B, N, ...
                   geometry=CameraGeometry(pix_T_cam=batch.geometry.pix_T_cam,
                                           post_T_img=move(batch.geometry.post_T_img),
                                           bev_T_cam=batch.geometry.bev_T_cam))


def turn_rig(batch: Batch, *, k: int, rig: RevolveRig | None = None) -> Batch:
    """Mode "rig": image, lens and augmentation of camera perm[j] at slot j, with its true pose turned
    clockwise by revolve_angle(k, N) about the rig centre; the BEV frame's world pose turned alike. `rig`: default
    `batch_rig(batch)`."""
    rig = rig if rig is not None else batch_rig(batch)
    idx = torch.as_tensor(rig.permutation(k), dtype=torch.long)
    move = lambda t: None if t is None else t.index_select(1, idx.to(t.device))  # noqa: E731
    geo = batch.geometry
    turn = turn_about(-revolve_angle(k, len(rig.ring)), rig_centers(geo.bev_T_cam))  # B, 4, 4  bev'_T_bev
    bev_T_cam = (turn[:, None] @ geo.bev_T_cam.to(torch.float64)).to(geo.bev_T_cam.dtype)  # B, N, 4, 4
    global_T_bev = batch.global_T_bev
    if global_T_bev is not None:
        global_T_bev = (global_T_bev.to(torch.float64) @ torch.linalg.inv(turn)).to(global_T_bev.dtype)  # B, 4, 4
    return replace(batch, images=move(batch.images), depth_target=move(batch.depth_target),
                   global_T_bev=global_T_bev,
                   geometry=CameraGeometry(pix_T_cam=move(geo.pix_T_cam), post_T_img=move(geo.post_T_img),
                                           bev_T_cam=move(bev_T_cam)))


def revolve_batch(batch: Batch, *, k: int, mode: str = "rig") -> tuple[Batch, torch.Tensor]:
    """(the revolved batch, the rig centres (B, 2) to turn its predictions back about, by
    `revolve_angle(k, N)`). An irregular rig (`batch_rig`) is a one-line `UserError`."""
    if mode not in REVOLVE_MODES:
        raise ValueError(f"revolve mode {mode!r}: expected one of {', '.join(REVOLVE_MODES)}")
    rig = batch_rig(batch)
    centers = rig_centers(batch.geometry.bev_T_cam)  # B, 2
    if mode == "rig":
        return turn_rig(batch, k=k, rig=rig), centers
    return permute_cameras(batch, rig.permutation(k)), centers


def rotate_detections(det: Detections, angle: float, *, center: Sequence[float] | torch.Tensor = (0.0, 0.0)
                      ) -> Detections:
    """Rotate BEV boxes counter-clockwise by `angle` about `center` (centre, heading, velocity); float64 math."""
    boxes = det.boxes.to(torch.float64).clone()  # K, 9
    q = torch.as_tensor(center, dtype=torch.float64, device=boxes.device).reshape(2)
    c, s = math.cos(angle), math.sin(angle)
    x, y = boxes[:, 0] - q[0], boxes[:, 1] - q[1]
    boxes[:, 0], boxes[:, 1] = q[0] + c * x - s * y, q[1] + s * x + c * y
    boxes[:, 6] = torch.remainder(boxes[:, 6] + angle + math.pi, 2 * math.pi) - math.pi
    vx, vy = boxes[:, 7].clone(), boxes[:, 8].clone()
    boxes[:, 7], boxes[:, 8] = c * vx - s * vy, s * vx + c * vy
    return Detections(boxes=boxes.to(det.boxes.dtype), scores=det.scores, labels=det.labels)


def unrevolve_detections(dets: Sequence[Detections], *, k: int, centers: torch.Tensor,
                         num_cameras: int = len(CLOCKWISE_RING)) -> list[Detections]:
    """Predictions on a revolved batch -> the true BEV frame: turned back by revolve_angle(k, num_cameras) about
    centers[i]."""
    angle = revolve_angle(k, num_cameras)
    return [rotate_detections(d, angle, center=centers[i]) for i, d in enumerate(dets)]


def slot_yaw_differences(ego_T_cams: np.ndarray, k: int = 1, rig: RevolveRig = NUSCENES_RIG) -> dict[str, float]:
    """Per slot, degrees the content is turned in mode "slots": yaw(slot) − yaw(source camera), for one
    sample's cameras (N, 4, 4) in the rig's slot order (CAMERA_CHANNELS by default). Negative = clockwise; their
    mean is exactly −360·k/N (wrapped to [−180, 180) per slot, so for k ≤ 2 on a rig like nuScenes')."""
    def yaw(m: np.ndarray) -> float:
        forward = m[:3, :3] @ np.array([0.0, 0.0, 1.0])  # optical axis in ego
        return math.atan2(forward[1], forward[0])

    perm = rig.permutation(k)
    out = {}
    for j, name in enumerate(rig.channels):
        d = yaw(ego_T_cams[j]) - yaw(ego_T_cams[perm[j]])
        out[name] = math.degrees((d + math.pi) % (2 * math.pi) - math.pi)
    return out


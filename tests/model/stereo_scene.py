"""A static textured 3D world seen by the real nuScenes camera rig from two ego poses, for the stereo tests.

The world: the ground plane z = 0 and 40 vertical rectangles ("billboards", 1.5-4 m tall, 2-8 m wide) scattered
6-40 m around the origin. Its texture is a C-channel field of 3D plane waves (wavelengths 2-6 m), so every surface
is textured. A frame (`rig_frame`) is the rig at an ego pose with, optionally, an independent image augmentation
per camera and a BDA + camera-centre origin shift, exactly as the dataset builds `post_T_img`, `bev_T_cam` and
`global_T_bev`. `render` ray-casts every stride-4 cell of every camera through its augmented pixels: the cell's
feature is the texture averaged over 2 x 2 sub-pixel rays (a box filter, as a CNN feature pools its footprint),
L2-normalised; its depth is the camera z of the surface hit by the ray through the cell centre (0: sky).
Everything is numpy float64 and independent of `polarbevdet.model.stereo_cost` (only the rig and augmentation
helpers of the data layer are shared).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from polarbevdet.data.loading.augment import BDAParams, bev_T_ego_matrix, camera_center, image_aug_matrix, sample_image_aug
from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.model.config import AugmentConfig
from polarbevdet.model.frustum import reference_rig_geometry

IMAGE = (128, 352)  # the tiny presets' input
STRIDE = 4


def ego_pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    m = np.eye(4)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    m[:2, :2] = [[c, -s], [s, c]]
    m[0, 3], m[1, 3] = x, y
    return m


def rig_frame(rng: np.random.Generator, global_T_ego: np.ndarray, *, augment: bool = True,
              image_size: tuple[int, int] = IMAGE) -> tuple[CameraGeometry, torch.Tensor]:
    """(geometry (1, 6, ...), global_T_bev (1, 4, 4)) of the rig at `global_T_ego`, float64."""
    rig = reference_rig_geometry(1, image_size=image_size)
    ego_T_cam = rig.bev_T_cam[0].numpy()  # 6, 4, 4
    post = rig.post_T_img
    bda = BDAParams()
    if augment:
        post = torch.from_numpy(np.stack([image_aug_matrix(sample_image_aug(
            rng, src_size=(900, 1600), out_size=image_size, cfg=AugmentConfig(), train=True))
            for _ in range(ego_T_cam.shape[0])]))[None]  # 1, 6, 3, 3
        bda = BDAParams(rot_deg=float(rng.uniform(-22.5, 22.5)), scale=float(rng.uniform(0.95, 1.05)),
                        flip_dx=bool(rng.uniform() < 0.5), flip_dy=bool(rng.uniform() < 0.5))
    bev_T_ego = bev_T_ego_matrix(bda, camera_center(ego_T_cam))
    geometry = CameraGeometry(pix_T_cam=rig.pix_T_cam, post_T_img=post,
                              bev_T_cam=torch.from_numpy(bev_T_ego @ ego_T_cam)[None])
    return geometry, torch.from_numpy(global_T_ego @ np.linalg.inv(bev_T_ego))[None]


@dataclass(frozen=True)
class TexturedWorld:
    seed: int = 0
    channels: int = 32
    wavelength: tuple[float, float] = (2.0, 6.0)
    billboards: int = 40

    def rectangles(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, float, float]]:
        """(centre on the ground, unit normal, unit horizontal axis, half width, height) of each billboard."""
        rng = np.random.default_rng(self.seed)
        out = []
        for _ in range(self.billboards):
            r, a, yaw = rng.uniform(6, 40), rng.uniform(-math.pi, math.pi), rng.uniform(-math.pi, math.pi)
            centre = np.array([r * math.cos(a), r * math.sin(a), 0.0])
            normal = np.array([math.cos(yaw), math.sin(yaw), 0.0])
            axis = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
            out.append((centre, normal, axis, rng.uniform(1.0, 4.0), rng.uniform(1.5, 4.0)))
        return out

    def raycast(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameter t of the first hit of o + t·d (P,), inf where the ray hits nothing."""
        with np.errstate(divide="ignore", invalid="ignore"):
            t_ground = -origins[:, 2] / dirs[:, 2]
        t = np.where(t_ground > 0, t_ground, np.inf)
        for centre, normal, axis, half_width, height in self.rectangles():
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = ((centre - origins) @ normal) / (dirs @ normal)
            p = origins + np.where(np.isfinite(tt), tt, 0.0)[:, None] * dirs
            hit = (tt > 0) & (tt < t) & (np.abs((p - centre) @ axis) <= half_width) & (p[:, 2] >= 0) & (p[:, 2] <= height)
            t = np.where(hit, tt, t)
        return t

    def texture(self, points: np.ndarray) -> np.ndarray:
        """(P, 3) global points -> (P, C): per channel a sum of 6 plane waves of random 3D directions."""
        g = np.random.default_rng(self.seed + 1000)
        n = self.channels * 6
        dirs = g.normal(size=(n, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        k = dirs * (2 * math.pi / g.uniform(*self.wavelength, size=n))[:, None]  # n, 3
        waves = np.cos(points @ k.T + g.uniform(0, 2 * math.pi, size=n))  # P, n
        return waves.reshape(len(points), self.channels, 6).sum(axis=2)

    def render(self, geometry: CameraGeometry, global_T_bev: torch.Tensor, *, image_size: tuple[int, int] = IMAGE,
               supersample: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (features (1, N, C, H/4, W/4) float32, depth (1, N, H/4, W/4) float64 camera z, 0 = sky)."""
        h, w = image_size[0] // STRIDE, image_size[1] // STRIDE
        jj, ii = np.meshgrid(np.arange(w), np.arange(h))
        centres = np.stack([(jj + 0.5) * STRIDE - 0.5, (ii + 0.5) * STRIDE - 0.5], -1).reshape(-1, 2)  # P, 2
        a = (geometry.post_T_img[0].numpy() @ geometry.pix_T_cam[0].numpy())  # N, 3, 3
        poses = global_T_bev[0].numpy() @ geometry.bev_T_cam[0].numpy()  # N, 4, 4  global_T_cam
        offsets = [((i + 0.5) / supersample - 0.5) * STRIDE for i in range(supersample)]
        n = a.shape[0]
        feats, depth = np.zeros((n, self.channels, h * w)), np.zeros((n, h * w))
        for cam in range(n):
            def cast(uv):
                ray = np.concatenate([uv, np.ones_like(uv[:, :1])], 1) @ np.linalg.inv(a[cam]).T  # P, 3 (z = 1)
                dirs = ray @ poses[cam, :3, :3].T
                origins = np.broadcast_to(poses[cam, :3, 3], dirs.shape)
                t = self.raycast(origins, dirs)
                return t, origins + np.where(np.isfinite(t), t, 0.0)[:, None] * dirs
            t, _ = cast(centres)
            acc = np.zeros((h * w, self.channels))
            for ox in offsets:
                for oy in offsets:
                    ts, p = cast(centres + [ox, oy])
                    acc += self.texture(p) * np.isfinite(ts)[:, None]
            sky = ~np.isfinite(t)
            acc /= np.linalg.norm(acc, axis=1, keepdims=True).clip(1e-12)
            acc[sky] = 0.0
            feats[cam], depth[cam] = acc.T, np.where(sky, 0.0, t)
        return (torch.from_numpy(feats.reshape(1, n, self.channels, h, w)).float(),
                torch.from_numpy(depth.reshape(1, n, h, w)))

    def visible(self, depth: torch.Tensor, geometry: CameraGeometry, global_T_bev: torch.Tensor,
                prev_geometry: CameraGeometry, prev_global_T_bev: torch.Tensor, *,
                image_size: tuple[int, int] = IMAGE) -> torch.Tensor:
        """(1, N, H/4, W/4) bool: the surface point of the cell is inside some previous image and not occluded
        there (the ray from that previous camera reaches it)."""
        n, h, w = depth.shape[1:]
        jj, ii = np.meshgrid(np.arange(w), np.arange(h))
        uv1 = np.stack([(jj + 0.5) * STRIDE - 0.5, (ii + 0.5) * STRIDE - 0.5, np.ones((h, w))], -1).reshape(-1, 3)
        a = geometry.post_T_img[0].numpy() @ geometry.pix_T_cam[0].numpy()
        a_prev = prev_geometry.post_T_img[0].numpy() @ prev_geometry.pix_T_cam[0].numpy()
        poses = global_T_bev[0].numpy() @ geometry.bev_T_cam[0].numpy()
        prev_poses = prev_global_T_bev[0].numpy() @ prev_geometry.bev_T_cam[0].numpy()
        out = np.zeros((n, h * w), bool)
        for cam in range(n):
            d = depth[0, cam].numpy().reshape(-1)
            p = (uv1 @ np.linalg.inv(a[cam]).T) * d[:, None] @ poses[cam, :3, :3].T + poses[cam, :3, 3]  # P, 3
            for m in range(prev_poses.shape[0]):
                q = ((p - prev_poses[m, :3, 3]) @ prev_poses[m, :3, :3]) @ a_prev[m].T  # R^T (p - t), rigid
                with np.errstate(divide="ignore", invalid="ignore"):
                    u, v = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
                inside = (q[:, 2] > 0.1) & (u > -0.5) & (u < image_size[1] - 0.5) & (v > -0.5) & (v < image_size[0] - 0.5)
                reach = self.raycast(np.broadcast_to(prev_poses[m, :3, 3], p.shape), p - prev_poses[m, :3, 3])
                out[cam] |= inside & (reach > 1.0 - 1e-6) & (d > 0)
        return torch.from_numpy(out.reshape(1, n, h, w))

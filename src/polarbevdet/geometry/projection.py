"""Projection of 3D boxes into cameras (torch, float64): the corners and edges of a box and their pixels.

Frames and pixels (docs/conventions.md): a BEV point goes to the camera with `cam_T_bev = bev_T_cam⁻¹`, to
original-image pixels with `pix_T_cam`, to augmented-image pixels with `post_T_img`; integer coordinates are pixel
centres. Each cuboid edge is clipped to the half-space z_cam ≥ `near` before projection, so a box partly behind the
camera projects to the image of its visible part. Used by the 2D auxiliary targets (`model.heads.targets2d`), the
heatmap footprints (`model.heads.heatmap`) and the pictures (`analysis.visualize`).
"""

from __future__ import annotations

import torch
from torch import Tensor

# the 12 cuboid edges over the 8 corners: bottom 0-3, top 4-7 (same order as `box_corners`)
CUBOID_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def bev_corners(boxes: Tensor) -> Tensor:
    """(M, ≥7) boxes -> (M, 4, 2) BEV corners, counter-clockwise from (+l/2, +w/2) (as `box_corners`)."""
    sx = boxes.new_tensor([1.0, -1.0, -1.0, 1.0]) * 0.5
    sy = boxes.new_tensor([1.0, 1.0, -1.0, -1.0]) * 0.5
    lx = boxes[:, 3:4] * sx  # M, 4
    ly = boxes[:, 4:5] * sy  # M, 4
    cos, sin = torch.cos(boxes[:, 6:7]), torch.sin(boxes[:, 6:7])
    x = boxes[:, 0:1] + lx * cos - ly * sin
    y = boxes[:, 1:2] + lx * sin + ly * cos
    return torch.stack([x, y], dim=-1)


def cuboid_corners(boxes: Tensor) -> Tensor:
    """(M, ≥7) boxes x, y, z, l, w, h, yaw -> (M, 8, 3) corners: bottom face then top face (as `box_corners`)."""
    xy = bev_corners(boxes)  # M, 4, 2
    z0 = (boxes[:, 2] - boxes[:, 5] / 2)[:, None, None].expand(-1, 4, 1)
    z1 = (boxes[:, 2] + boxes[:, 5] / 2)[:, None, None].expand(-1, 4, 1)
    return torch.cat([torch.cat([xy, z0], -1), torch.cat([xy, z1], -1)], dim=1)


def apply_homogeneous(m: Tensor, p: Tensor) -> Tensor:
    """Homogeneous map: m (N, k+1, k+1) on points p (N, ..., k) -> (N, ..., k) (no perspective divide)."""
    k = p.shape[-1]
    shape = p.shape
    flat = p.reshape(shape[0], -1, k)
    out = flat @ m[:, :k, :k].transpose(1, 2) + m[:, None, :k, k]
    return out.reshape(shape)


def cam_to_pixels(pix_T_cam: Tensor, post_T_img: Tensor, p_cam: Tensor) -> Tensor:
    """Camera points (N, ..., 3) with z > 0 -> augmented-image pixels (N, ..., 2)."""
    shape = p_cam.shape
    flat = p_cam.reshape(shape[0], -1, 3)
    uvw = flat @ pix_T_cam.transpose(1, 2)  # N, P, 3
    uv1 = torch.cat([uvw[..., :2] / uvw[..., 2:3], torch.ones_like(uvw[..., :1])], dim=-1)
    aug = uv1 @ post_T_img.transpose(1, 2)  # affine: third coordinate stays 1
    return (aug[..., :2] / aug[..., 2:3]).reshape(shape[:-1] + (2,))


def project_edges(boxes: Tensor, *, bev_T_cam: Tensor, pix_T_cam: Tensor, post_T_img: Tensor,
                  near: float = 0.1) -> tuple[Tensor, Tensor]:
    """The 12 cuboid edges of boxes (M, ≥7) in BEV, projected into N cameras (float64).

    Each edge is clipped to the half-space z_cam ≥ `near` first (module docstring). Returns
    uv (N, M, 12, 2, 2): the clipped end points in augmented-image pixels (dummies where not visible), and
    visible (N, M, 12) bool: the edge has a part in front of the camera. The one projection of GT boxes
    into images: the 2D targets (`model.heads.targets2d.project_boxes`) and `analysis.visualize` both use it.
    """
    dtype = torch.float64  # geometry in float64 (it is tiny): no rounding at 1600 px
    boxes = boxes.to(dtype)
    n_cam, m = bev_T_cam.shape[0], boxes.shape[0]
    cam_T_bev = torch.linalg.inv(bev_T_cam.to(dtype))  # N, 4, 4
    k, post = pix_T_cam.to(dtype), post_T_img.to(dtype)
    corners = cuboid_corners(boxes)  # M, 8, 3
    c_cam = apply_homogeneous(cam_T_bev, corners[None].expand(n_cam, m, 8, 3))  # N, M, 8, 3
    e0 = torch.as_tensor([e[0] for e in CUBOID_EDGES], device=boxes.device)
    e1 = torch.as_tensor([e[1] for e in CUBOID_EDGES], device=boxes.device)
    p0, p1 = c_cam[:, :, e0], c_cam[:, :, e1]  # N, M, 12, 3
    z0, z1 = p0[..., 2:3], p1[..., 2:3]
    t = ((near - z0) / torch.where((z1 - z0).abs() > 1e-12, z1 - z0, torch.ones_like(z0))).clamp(0, 1)
    cut = p0 + t * (p1 - p0)  # the edge's crossing of z = near (where it crosses)
    q0 = torch.where(z0 >= near, p0, cut)
    q1 = torch.where(z1 >= near, p1, cut)
    vis = ((z0 >= near) | (z1 >= near))[..., 0]  # N, M, 12  edge has a part in front
    pts = torch.stack([q0, q1], dim=3)  # N, M, 12, 2, 3
    pts = torch.where(vis[..., None, None], pts, pts.new_tensor([0.0, 0.0, 1.0]).expand_as(pts))  # dummy
    return cam_to_pixels(k, post, pts), vis  # N, M, 12, 2, 2 ; N, M, 12

"""LiDAR depth supervision: points of the key-frame sweep -> minimum depth per image-feature cell.

As the authors (official_implementation_facts §2, "Depth loss"): the LIDAR_TOP points go
lidar -> key ego (ego_T_lidar) -> global (key pose) -> the camera's own ego pose (inverse of the camera's
global_T_ego, at the camera timestamp) -> camera (inverse of ego_T_cam), are projected with the
*augmented* intrinsics post_T_img @ pix_T_cam, and each stride x stride cell of the augmented image gets
the minimum depth (camera z, metres) of the points that fall into it; 0 marks a cell without a point.
Cells use the pixel convention of `polarbevdet.model.frustum` (integer pixel coordinates are pixel
centres): cell (r, c) covers [c·s - ½, (c+1)·s - ½) x [r·s - ½, (r+1)·s - ½), the same rule as
`frustum.pixel_to_feature_cell`, so target cells and frustum columns agree. Points outside
`depth_range` are dropped before the minimum, as BEVDet.

The one-hot bin targets and the loss are torch code in `polarbevdet.model.depth_net`.
"""

from __future__ import annotations

import numpy as np

from polarbevdet.data.infofiles.records import CameraRecord, LidarRecord
from polarbevdet.geometry.transforms import invert_transform, transform_points

MIN_DEPTH = 1e-3  # points closer than this (or behind the camera) never project


def cam_T_lidar(lidar: LidarRecord, camera: CameraRecord) -> np.ndarray:
    """4x4 LiDAR frame -> camera frame, through global, with each sensor's own ego pose."""
    return (invert_transform(camera.ego_T_cam) @ invert_transform(camera.global_T_ego)
            @ lidar.global_T_ego @ lidar.ego_T_lidar)


def lidar_to_camera(points_lidar: np.ndarray, lidar: LidarRecord, camera: CameraRecord) -> np.ndarray:
    """(P, >=3) LiDAR points -> (P, 3) float64 camera-frame points (x right, y down, z forward)."""
    return transform_points(cam_T_lidar(lidar, camera), np.asarray(points_lidar)[:, :3])


def project_points(points_cam: np.ndarray, pix_T_cam: np.ndarray, post_T_img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) camera points -> (uv (P, 2) in augmented-image pixels, depth (P,)); NaN uv where z <= MIN_DEPTH."""
    p = np.asarray(points_cam, dtype=np.float64)
    k_aug = np.asarray(post_T_img, dtype=np.float64) @ np.asarray(pix_T_cam, dtype=np.float64)
    depth = p[:, 2]
    front = depth > MIN_DEPTH
    uvw = p @ k_aug.T  # P, 3
    uv = np.full((p.shape[0], 2), np.nan)
    uv[front] = uvw[front, :2] / uvw[front, 2:3]
    return uv, depth


def depth_map(
    points_cam: np.ndarray,
    pix_T_cam: np.ndarray,
    post_T_img: np.ndarray,
    *,
    image_size: tuple[int, int],
    stride: int = 16,
    depth_range: tuple[float, float] | None = None,
) -> np.ndarray:
    """Minimum point depth per stride x stride cell of the augmented image -> (H // stride, W // stride) float32.

    image_size = (H, W) of the augmented image; 0 where no point falls into a cell.
    """
    h, w = image_size
    hf, wf = h // stride, w // stride
    uv, depth = project_points(points_cam, pix_T_cam, post_T_img)
    ok = np.isfinite(uv).all(axis=1)
    col = np.floor((uv[:, 0] + 0.5) / stride)
    row = np.floor((uv[:, 1] + 0.5) / stride)
    with np.errstate(invalid="ignore"):
        ok &= (col >= 0) & (col < wf) & (row >= 0) & (row < hf)
    if depth_range is not None:
        ok &= (depth >= depth_range[0]) & (depth < depth_range[1])
    col, row = col[ok].astype(np.int64), row[ok].astype(np.int64)
    out = np.full(hf * wf, np.inf)
    np.minimum.at(out, row * wf + col, depth[ok])
    out[~np.isfinite(out)] = 0.0
    return out.reshape(hf, wf).astype(np.float32)

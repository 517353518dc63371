"""Read sensor files: LIDAR_TOP `.pcd.bin` point clouds and camera JPEGs."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from polarbevdet.errors import UserError

LIDAR_POINT_DIMS = 5  # float32 x, y, z (lidar frame, m), intensity, ring index


def read_lidar_points(path: str | os.PathLike) -> np.ndarray:
    """nuScenes LIDAR_TOP sweep -> (P, 5) float32 [x, y, z, intensity, ring] in the lidar frame."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: LiDAR file not found")
    point_bytes = LIDAR_POINT_DIMS * np.dtype(np.float32).itemsize
    size = path.stat().st_size  # bytes, not floats: a file cut inside a float would otherwise pass
    if size == 0:
        raise UserError(f"{path}: empty LiDAR file (0 bytes); expected {point_bytes} bytes per point")
    if size % point_bytes:
        raise UserError(f"{path}: size {size} bytes is not a multiple of {point_bytes} ({LIDAR_POINT_DIMS} float32 "
                        "values per point); the file is truncated or not a nuScenes .pcd.bin")
    raw = np.fromfile(path, dtype=np.float32)
    return raw.reshape(-1, LIDAR_POINT_DIMS)


def read_image_rgb(path: str | os.PathLike) -> np.ndarray:
    """Camera image -> (H, W, 3) uint8 RGB."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: image file not found")
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except (OSError, SyntaxError, ValueError) as exc:  # PIL: "image file is truncated (N bytes not processed)", "cannot identify ..."
        why = "truncated" if "truncated" in str(exc) else str(exc)
        raise UserError(f"{path}: not a readable image ({why})") from None

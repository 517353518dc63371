"""Rigid transforms, quaternions and pinhole projection (numpy, float64). See docs/conventions.md.

Naming: `a_T_b` is a 4x4 homogeneous matrix that maps points expressed in frame b to frame a
(p_a = a_T_b @ p_b). Quaternions are (w, x, y, z), scalar first, as in nuScenes and pyquaternion.
Yaw is counter-clockwise about +z from +x.
"""

from __future__ import annotations

import numpy as np

ArrayLike = np.ndarray


def quat_to_matrix(q_wxyz: ArrayLike) -> np.ndarray:
    """Rotation matrix of unit quaternion(s). q: (..., 4) w, x, y, z -> (..., 3, 3). Normalises q."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    r = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return r.reshape(q.shape[:-1] + (3, 3))


def quat_x_axis(q_wxyz: ArrayLike) -> np.ndarray:
    """The first column of `quat_to_matrix` (the rotated +x axis), without the other eight entries.
    q: (..., 4) w, x, y, z -> (..., 3). Normalises q."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], axis=-1)


def matrix_to_quat(r: ArrayLike) -> np.ndarray:
    """Quaternion (w, x, y, z) with w >= 0 of rotation matrix(es) (..., 3, 3) -> (..., 4)."""
    r = np.asarray(r, dtype=np.float64)
    m = r.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    for i, a in enumerate(m):  # Shepperd's method: pick the largest pivot for stability
        tr = a[0, 0] + a[1, 1] + a[2, 2]
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            q = [0.25 * s, (a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s]
        elif a[0, 0] > a[1, 1] and a[0, 0] > a[2, 2]:
            s = 2.0 * np.sqrt(1.0 + a[0, 0] - a[1, 1] - a[2, 2])
            q = [(a[2, 1] - a[1, 2]) / s, 0.25 * s, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s]
        elif a[1, 1] > a[2, 2]:
            s = 2.0 * np.sqrt(1.0 + a[1, 1] - a[0, 0] - a[2, 2])
            q = [(a[0, 2] - a[2, 0]) / s, (a[0, 1] + a[1, 0]) / s, 0.25 * s, (a[1, 2] + a[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + a[2, 2] - a[0, 0] - a[1, 1])
            q = [(a[1, 0] - a[0, 1]) / s, (a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, 0.25 * s]
        q = np.asarray(q)
        q /= np.linalg.norm(q)
        out[i] = q if q[0] >= 0 else -q
    return out.reshape(r.shape[:-2] + (4,))


def quat_multiply(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Hamilton product a ⊗ b of (..., 4) quaternions (w, x, y, z)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_from_yaw(yaw: ArrayLike) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by `yaw` about +z. (...) -> (..., 4)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], axis=-1)


def yaw_from_quat(q_wxyz: ArrayLike) -> np.ndarray:
    """Yaw of the rotated +x axis, atan2(v_y, v_x), as the nuScenes devkit computes it. (..., 4) -> (...)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.arctan2(2 * (w * z + x * y), w * w + x * x - y * y - z * z)


def yaw_from_matrix(r: ArrayLike) -> np.ndarray:
    """Yaw of the rotated +x axis of rotation matrix(es) (..., 3, 3)."""
    r = np.asarray(r, dtype=np.float64)
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def make_transform(rotation: ArrayLike, translation: ArrayLike) -> np.ndarray:
    """4x4 a_T_b from a rotation (3x3 matrix or (w, x, y, z) quaternion) and a translation (3,)."""
    rotation = np.asarray(rotation, dtype=np.float64)
    r = quat_to_matrix(rotation) if rotation.shape == (4,) else rotation
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = np.asarray(translation, dtype=np.float64)
    return t


def invert_transform(a_T_b: ArrayLike) -> np.ndarray:
    """b_T_a of a rigid (..., 4, 4) transform, using R^T (exact for rotations)."""
    m = np.asarray(a_T_b, dtype=np.float64)
    r = m[..., :3, :3]
    t = m[..., :3, 3]
    out = np.zeros_like(m)
    rt = np.swapaxes(r, -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(a_T_b: ArrayLike, points_b: ArrayLike) -> np.ndarray:
    """Map points (N, 3) from frame b to frame a."""
    m = np.asarray(a_T_b, dtype=np.float64)
    p = np.asarray(points_b, dtype=np.float64)
    return p @ m[:3, :3].T + m[:3, 3]


def rotate_vectors(a_T_b: ArrayLike, vectors_b: ArrayLike) -> np.ndarray:
    """Rotate direction vectors (N, 3) from frame b to frame a (no translation)."""
    m = np.asarray(a_T_b, dtype=np.float64)
    return np.asarray(vectors_b, dtype=np.float64) @ m[:3, :3].T


def project_to_image(pix_T_cam: ArrayLike, points_cam: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection. points_cam (N, 3) in the camera frame (x right, y down, z forward).

    Returns (uv (N, 2) pixel coordinates, depth (N,) = z). Points with z <= 0 get NaN pixels.
    """
    k = np.asarray(pix_T_cam, dtype=np.float64)
    p = np.asarray(points_cam, dtype=np.float64)
    depth = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = p @ k.T
        uv = uvw[:, :2] / uvw[:, 2:3]
    uv[depth <= 0] = np.nan
    return uv, depth


def unproject_from_image(pix_T_cam: ArrayLike, uv: ArrayLike, depth: ArrayLike) -> np.ndarray:
    """Inverse of `project_to_image`: pixels (N, 2) at depths (N,) -> camera-frame points (N, 3)."""
    k_inv = np.linalg.inv(np.asarray(pix_T_cam, dtype=np.float64))
    uv = np.asarray(uv, dtype=np.float64)
    d = np.asarray(depth, dtype=np.float64)
    homog = np.concatenate([uv * d[:, None], d[:, None]], axis=1)
    return homog @ k_inv.T


def box_corners(center: ArrayLike, size_lwh: ArrayLike, yaw: ArrayLike) -> np.ndarray:
    """8 corners of yaw-rotated boxes. center (N, 3), size (N, 3) = l, w, h, yaw (N,) -> (N, 8, 3).

    Corner order: the bottom face (z - h/2) counter-clockwise from (+l/2, +w/2), then the top face.
    """
    c = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    s = np.asarray(size_lwh, dtype=np.float64).reshape(-1, 3)
    yaw = np.asarray(yaw, dtype=np.float64).reshape(-1)
    sx = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * 0.5
    sy = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * 0.5
    sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) * 0.5
    local = np.stack([s[:, :1] * sx, s[:, 1:2] * sy, s[:, 2:3] * sz], axis=-1)  # N, 8, 3
    cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = local[..., 0] * cos - local[..., 1] * sin
    y = local[..., 0] * sin + local[..., 1] * cos
    return np.stack([x, y, local[..., 2]], axis=-1) + c[:, None, :]


def wrap_angle(angle: ArrayLike) -> np.ndarray:
    """Wrap to [-π, π)."""
    a = np.asarray(angle, dtype=np.float64)
    return (a + np.pi) % (2 * np.pi) - np.pi

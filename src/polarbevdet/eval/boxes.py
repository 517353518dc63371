"""Flat, vectorised box sets for the metric, and the devkit's box geometry (yaw, rotation matrix).

GT and predictions of all evaluated samples are held as one `BoxArrays` each: row `i` is one box, in the
order that decides ties (spec §1c): sample-major, and within a sample the table / results-list order.
Everything is global-frame float64, exactly as the nuScenes results format and tables give it.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from polarbevdet.data.classes import ATTRIBUTES, DETECTION_CLASSES

NO_ATTRIBUTE = -1  # attribute index of '' (no attribute)


@dataclass
class BoxArrays:
    """N boxes of several samples. `sample` indexes the evaluation's sample list."""

    sample: np.ndarray  # N int64  index into the evaluated sample tokens
    label: np.ndarray  # N int64  index into DETECTION_CLASSES
    translation: np.ndarray  # N, 3  global centre (m)
    size: np.ndarray  # N, 3  w, l, h (m)
    rotation: np.ndarray  # N, 4  (w, x, y, z) global
    velocity: np.ndarray  # N, 2  global vx, vy (m/s); NaN allowed
    attribute: np.ndarray  # N int64  index into ATTRIBUTES, NO_ATTRIBUTE for ''
    score: np.ndarray  # N float64  detection_score (GT: -1)
    num_pts: np.ndarray  # N int64  lidar + radar points (predictions: -1 unless given)

    def __len__(self) -> int:
        return int(self.sample.shape[0])

    def subset(self, index: np.ndarray) -> "BoxArrays":
        """Rows `index` (a boolean mask or integer indices), order kept."""
        return BoxArrays(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @staticmethod
    def empty() -> "BoxArrays":
        i = np.zeros(0, dtype=np.int64)
        z = lambda w: np.zeros((0, w), dtype=np.float64)  # noqa: E731
        return BoxArrays(i, i.copy(), z(3), z(3), z(4), z(2), i.copy(), np.zeros(0), i.copy())

    @staticmethod
    def concatenate(parts: list["BoxArrays"]) -> "BoxArrays":
        if not parts:
            return BoxArrays.empty()
        return BoxArrays(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(BoxArrays)})

    def label_names(self) -> list[str]:
        return [DETECTION_CLASSES[i] for i in self.label.tolist()]

    def attribute_names(self) -> list[str]:
        return ["" if a == NO_ATTRIBUTE else ATTRIBUTES[a] for a in self.attribute.tolist()]


def _normalised(q: np.ndarray) -> np.ndarray:
    """pyquaternion's `_normalise`: divide by the norm unless |1 - |q|^2| < 1e-14; a zero q stays zero."""
    q = np.asarray(q, dtype=np.float64)  # N, 4
    ss = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2] + q[:, 3] * q[:, 3]  # N
    scale = np.ones_like(ss)
    redo = ~(np.abs(1.0 - ss) < 1e-14) & (ss > 0)
    scale[redo] = np.sqrt(ss[redo])
    return q / scale[:, None]


def rotation_matrices(q: np.ndarray) -> np.ndarray:
    """3x3 rotation matrices of (w, x, y, z) quaternions, as pyquaternion's `rotation_matrix` (normalising).

    Element (i, j) is the (i+1, j+1) entry of Q(q) @ Qbar(q)^T, summed in index order. Shape N, 3, 3.
    """
    w, x, y, z = _normalised(q).T  # each N
    m = np.empty((w.shape[0], 3, 3), dtype=np.float64)
    m[:, 0, 0] = x * x + w * w + (-z) * z + y * (-y)
    m[:, 0, 1] = x * y + w * (-z) + (-z) * w + y * x
    m[:, 0, 2] = x * z + w * y + (-z) * (-x) + y * w
    m[:, 1, 0] = y * x + z * w + w * z + (-x) * (-y)
    m[:, 1, 1] = y * y + z * (-z) + w * w + (-x) * x
    m[:, 1, 2] = y * z + z * y + w * (-x) + (-x) * w
    m[:, 2, 0] = z * x + (-y) * w + x * z + w * (-y)
    m[:, 2, 1] = z * y + (-y) * (-z) + x * w + w * x
    m[:, 2, 2] = z * z + (-y) * y + x * (-x) + w * w
    return m


def quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw of global-frame box quaternions: atan2 of the rotated unit x axis (devkit `quaternion_yaw`). Shape N."""
    w, x, y, z = _normalised(q).T  # each N
    vx = x * x + w * w + (-z) * z + y * (-y)  # R[0, 0]
    vy = y * x + z * w + w * z + (-x) * (-y)  # R[1, 0]
    return np.arctan2(vy, vx)


def angle_diff(a: np.ndarray, b: np.ndarray, period: np.ndarray | float) -> np.ndarray:
    """Signed smallest angle from b to a modulo `period` (devkit `angle_diff`; floor-type modulo)."""
    period = np.asarray(period, dtype=np.float64)
    diff = np.mod(a - b + period / 2, period) - period / 2
    return np.where(diff > np.pi, diff - 2 * np.pi, diff)

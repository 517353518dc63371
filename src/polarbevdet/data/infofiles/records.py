"""Per-key-frame sample records: what the data layer hands to datasets, the model and the analyses.

All arrays are numpy float64 (poses, calibration) or as stated. Frames (docs/conventions.md):
- `ego`: the ego frame at the key frame's LIDAR_TOP timestamp (x forward, y left, z up). GT boxes are here.
- `global`: the nuScenes map frame.
- each camera: x right, y down, z forward; `ego_T_cam` maps camera points to *that camera's own* ego frame
  (at the camera's timestamp) and `global_T_ego` is the ego pose at the camera's timestamp. The transform
  into the key frame's ego is `keyego_T_cam = inv(key global_T_ego) @ cam.global_T_ego @ cam.ego_T_cam`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from polarbevdet.geometry.transforms import invert_transform


@dataclass
class CameraRecord:
    channel: str  # e.g. CAM_FRONT
    image_path: str  # relative to the dataroot
    timestamp: int  # µs
    intrinsics: np.ndarray  # 3, 3  pix_T_cam of the original image
    ego_T_cam: np.ndarray  # 4, 4  camera -> ego at the camera's timestamp
    global_T_ego: np.ndarray  # 4, 4  ego pose at the camera's timestamp
    width: int = 0
    height: int = 0
    sample_data_token: str = ""

    def keyego_T_cam(self, key_global_T_ego: np.ndarray) -> np.ndarray:
        """Camera -> key-frame ego (compensates the ego motion between camera and LiDAR timestamps)."""
        return invert_transform(key_global_T_ego) @ self.global_T_ego @ self.ego_T_cam


@dataclass
class LidarRecord:
    path: str  # relative to the dataroot (samples/LIDAR_TOP/....pcd.bin)
    timestamp: int  # µs
    ego_T_lidar: np.ndarray  # 4, 4
    global_T_ego: np.ndarray  # 4, 4  the key frame's ego pose
    sample_data_token: str = ""


@dataclass
class GTBoxes:
    """Ground-truth boxes of the 10 detection classes of one sample (all annotations, no filtering).

    Shapes: N = number of boxes. Sizes follow our convention l, w, h (nuScenes stores w, l, h).
    """

    center_ego: np.ndarray  # N, 3   box centre in the key-frame ego frame
    size_lwh: np.ndarray  # N, 3
    yaw_ego: np.ndarray  # N      counter-clockwise from ego +x
    velocity_ego: np.ndarray  # N, 2   vx, vy in the ego frame (NaN where the devkit gives NaN)
    center_global: np.ndarray  # N, 3
    rotation_global: np.ndarray  # N, 4   (w, x, y, z) as in the table
    velocity_global: np.ndarray  # N, 2
    labels: np.ndarray  # N int64  index into DETECTION_CLASSES
    attributes: list[str]  # N      attribute name or ''
    num_lidar_pts: np.ndarray  # N int64
    num_radar_pts: np.ndarray  # N int64
    visibility: list[str]  # N      visibility token ('' if none)
    instance_tokens: list[str]  # N
    annotation_tokens: list[str]  # N

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    @property
    def num_points(self) -> np.ndarray:
        return self.num_lidar_pts + self.num_radar_pts

    @staticmethod
    def empty() -> "GTBoxes":
        z = lambda *s: np.zeros(s, dtype=np.float64)  # noqa: E731
        return GTBoxes(z(0, 3), z(0, 3), z(0), z(0, 2), z(0, 3), z(0, 4), z(0, 2),
                       np.zeros(0, np.int64), [], np.zeros(0, np.int64), np.zeros(0, np.int64), [], [], [])


@dataclass
class SampleRecord:
    token: str
    scene_token: str
    scene_name: str
    timestamp: int  # µs (equals the LIDAR_TOP timestamp)
    prev: str  # previous key sample token or ''
    next: str  # next key sample token or ''
    lidar: LidarRecord
    cameras: list[CameraRecord]  # in CAMERA_CHANNELS order
    gt: GTBoxes = field(default_factory=GTBoxes.empty)

    @property
    def global_T_ego(self) -> np.ndarray:
        """The key frame's ego pose (that of LIDAR_TOP)."""
        return self.lidar.global_T_ego

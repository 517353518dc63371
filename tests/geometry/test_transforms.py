"""Geometry round trips: quaternion <-> matrix, yaw, rigid transforms (ego <-> global), pinhole projection.

pyquaternion is the independent oracle for quaternion maths (it is what nuscenes-devkit uses).
"""

from __future__ import annotations

import numpy as np
import pytest
from pyquaternion import Quaternion

from polarbevdet.data.infofiles.records import CameraRecord
from polarbevdet.geometry.transforms import (
    box_corners,
    invert_transform,
    make_transform,
    matrix_to_quat,
    project_to_image,
    quat_from_yaw,
    quat_multiply,
    quat_to_matrix,
    rotate_vectors,
    transform_points,
    unproject_from_image,
    wrap_angle,
    yaw_from_matrix,
    yaw_from_quat,
)

RNG = np.random.default_rng(20240601)


def random_quats(n: int) -> np.ndarray:
    q = RNG.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def random_transform() -> np.ndarray:
    return make_transform(random_quats(1)[0], RNG.normal(scale=50.0, size=3))


def test_quat_to_matrix_matches_pyquaternion_and_is_a_rotation():
    q = random_quats(200) * RNG.uniform(0.2, 3.0, size=(200, 1))  # not normalised: both normalise
    r = quat_to_matrix(q)
    for qi, ri in zip(q, r):
        np.testing.assert_allclose(ri, Quaternion(qi).rotation_matrix, atol=1e-12)
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    assert quat_to_matrix(q[0]).shape == (3, 3)


@pytest.mark.parametrize("angle", [0.0, 0.3, np.pi / 2, np.pi - 1e-9, np.pi])
@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1), (-2, 0.5, 0.1)])
def test_matrix_to_quat_round_trip_every_branch(angle, axis):
    """Rotations near 180° exercise every pivot branch of Shepperd's method."""
    q = Quaternion(axis=np.asarray(axis, float), angle=angle).elements
    back = matrix_to_quat(quat_to_matrix(q))
    assert back[0] >= 0
    np.testing.assert_allclose(quat_to_matrix(back), quat_to_matrix(q), atol=1e-9)
    np.testing.assert_allclose(np.abs(back @ q), 1.0, atol=1e-9)  # same rotation: q or -q


def test_matrix_to_quat_batched():
    q = random_quats(100)
    back = matrix_to_quat(quat_to_matrix(q).reshape(10, 10, 3, 3))
    assert back.shape == (10, 10, 4)
    sign = np.sign(q[:, 0])[:, None]
    np.testing.assert_allclose(back.reshape(100, 4), q * sign, atol=1e-10)


def test_quat_multiply_matches_pyquaternion_and_matrix_product():
    a, b = random_quats(50), random_quats(50)
    ab = quat_multiply(a, b)
    for ai, bi, abi in zip(a, b, ab):
        np.testing.assert_allclose(abi, (Quaternion(ai) * Quaternion(bi)).elements, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(ab), quat_to_matrix(a) @ quat_to_matrix(b), atol=1e-12)


def test_yaw_round_trips_and_matches_devkit_yaw():
    yaw = RNG.uniform(-np.pi, np.pi, size=300)
    np.testing.assert_allclose(yaw_from_quat(quat_from_yaw(yaw)), yaw, atol=1e-12)
    np.testing.assert_allclose(yaw_from_matrix(quat_to_matrix(quat_from_yaw(yaw))), yaw, atol=1e-12)
    for yi in yaw[:20]:  # pyquaternion's own construction of a yaw rotation
        np.testing.assert_allclose(quat_from_yaw(yi), Quaternion(axis=[0, 0, 1], angle=yi).elements, atol=1e-12)
    # General rotations: yaw of the rotated +x axis, as the devkit's eval `quaternion_yaw` measures it.
    # (pyquaternion's `yaw_pitch_roll[0]` is a different Tait-Bryan angle; equal only without pitch/roll.)
    q = random_quats(200)
    ref = np.array([np.arctan2(*Quaternion(qi).rotate([1.0, 0.0, 0.0])[1::-1]) for qi in q])
    np.testing.assert_allclose(yaw_from_quat(q), ref, atol=1e-12)
    np.testing.assert_allclose(yaw_from_matrix(quat_to_matrix(q)), ref, atol=1e-12)


def test_wrap_angle_half_open_interval():
    a = np.array([-np.pi, np.pi, 3 * np.pi, -3 * np.pi + 1e-3, 0.0, 7.0, -7.0])
    w = wrap_angle(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert w[1] == pytest.approx(-np.pi)


def test_ego_global_round_trip_and_composition():
    global_T_ego = random_transform()
    ego_T_global = invert_transform(global_T_ego)
    np.testing.assert_allclose(ego_T_global @ global_T_ego, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(ego_T_global, np.linalg.inv(global_T_ego), atol=1e-10)
    p_ego = RNG.normal(scale=30.0, size=(500, 3))
    p_global = transform_points(global_T_ego, p_ego)
    np.testing.assert_allclose(transform_points(ego_T_global, p_global), p_ego, atol=1e-9)
    # a_T_c = a_T_b @ b_T_c, applied right to left
    ego_T_lidar = random_transform()
    np.testing.assert_allclose(transform_points(global_T_ego @ ego_T_lidar, p_ego),
                               transform_points(global_T_ego, transform_points(ego_T_lidar, p_ego)), atol=1e-9)
    # the devkit way: rotate by the quaternion, then translate
    q = matrix_to_quat(global_T_ego[:3, :3])
    devkit = p_ego @ Quaternion(q).rotation_matrix.T + global_T_ego[:3, 3]
    np.testing.assert_allclose(p_global, devkit, atol=1e-9)
    # directions ignore translation
    v = RNG.normal(size=(10, 3))
    np.testing.assert_allclose(rotate_vectors(global_T_ego, v), v @ global_T_ego[:3, :3].T, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(rotate_vectors(global_T_ego, v), axis=1), np.linalg.norm(v, axis=1))
    batch = np.stack([random_transform() for _ in range(7)])
    np.testing.assert_allclose(invert_transform(batch) @ batch, np.broadcast_to(np.eye(4), batch.shape), atol=1e-12)


K = np.array([[1266.417203046554, 0.0, 816.2670197447984],
              [0.0, 1266.417203046554, 491.50706579294757],
              [0.0, 0.0, 1.0]])  # the real CAM_FRONT intrinsics of scene-0061


def test_projection_known_values_and_behind_camera():
    pts = np.array([[0.0, 0.0, 10.0], [1.0, -0.5, 5.0], [0.0, 0.0, -3.0], [2.0, 1.0, 0.0]])
    uv, depth = project_to_image(K, pts)
    np.testing.assert_allclose(uv[0], [K[0, 2], K[1, 2]])  # optical axis -> principal point
    np.testing.assert_allclose(uv[1], [K[0, 2] + K[0, 0] * 1.0 / 5.0, K[1, 2] - K[1, 1] * 0.5 / 5.0])
    assert np.isnan(uv[2]).all() and np.isnan(uv[3]).all()  # behind or on the image plane
    np.testing.assert_allclose(depth, pts[:, 2])


def test_project_unproject_round_trip():
    uv = RNG.uniform([0, 0], [1600, 900], size=(400, 2))
    d = RNG.uniform(0.5, 80.0, size=400)
    p = unproject_from_image(K, uv, d)
    np.testing.assert_allclose(p[:, 2], d, atol=1e-12)
    uv2, d2 = project_to_image(K, p)
    np.testing.assert_allclose(uv2, uv, atol=1e-9)
    np.testing.assert_allclose(d2, d, atol=1e-12)


def test_camera_chain_key_ego_to_pixels():
    """key ego -> global -> camera's ego -> camera -> pixels equals the composed keyego_T_cam inverse."""
    key_pose, cam_pose, ego_T_cam = random_transform(), random_transform(), random_transform()
    cam = CameraRecord(channel="CAM_FRONT", image_path="x.jpg", timestamp=0, intrinsics=K, ego_T_cam=ego_T_cam,
                       global_T_ego=cam_pose, width=1600, height=900)
    keyego_T_cam = cam.keyego_T_cam(key_pose)
    p_cam = unproject_from_image(K, RNG.uniform([0, 0], [1600, 900], size=(50, 2)), RNG.uniform(1, 60, 50))
    p_key = transform_points(keyego_T_cam, p_cam)
    step = transform_points(invert_transform(key_pose), transform_points(cam_pose, transform_points(ego_T_cam, p_cam)))
    np.testing.assert_allclose(p_key, step, atol=1e-9)
    back = transform_points(invert_transform(keyego_T_cam), p_key)
    np.testing.assert_allclose(project_to_image(K, back)[0], project_to_image(K, p_cam)[0], atol=1e-7)


def test_box_corners_geometry():
    center = np.array([[10.0, -4.0, 1.0]])
    size = np.array([[4.0, 2.0, 1.5]])  # l, w, h
    yaw = np.array([0.7])
    c = box_corners(center, size, yaw)[0]  # 8, 3
    np.testing.assert_allclose(c.mean(axis=0), center[0], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(c[0] - c[1]), 4.0)  # (+l,+w) -> (-l,+w): the length
    heading = np.array([np.cos(0.7), np.sin(0.7)])
    np.testing.assert_allclose((c[0] - c[3])[:2] @ heading, 0.0, atol=1e-12)  # (+l,+w)-(+l,-w): across
    np.testing.assert_allclose(np.linalg.norm(c[0] - c[3]), 2.0, atol=1e-12)  # width
    np.testing.assert_allclose((c[0] - c[1])[:2] @ heading, 4.0, atol=1e-12)  # length along the heading
    np.testing.assert_allclose(c[:4, 2], 0.25)
    np.testing.assert_allclose(c[4:, 2], 1.75)
    # the devkit's Box corners (w, l, h order) describe the same point set
    from pyquaternion import Quaternion as Q

    r = Q(axis=[0, 0, 1], angle=0.7).rotation_matrix
    local = np.array([[sx * 2.0, sy * 1.0, sz * 0.75] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)])
    ref = local @ r.T + center[0]
    assert sorted(map(tuple, np.round(ref, 9))) == sorted(map(tuple, np.round(c, 9)))


def test_quat_x_axis_is_the_first_column_of_the_matrix():
    from polarbevdet.geometry.transforms import quat_x_axis

    rng = np.random.default_rng(3)
    q = rng.normal(size=(500, 4)) * rng.uniform(0.1, 10.0, size=(500, 1))  # not unit: both normalise
    np.testing.assert_allclose(quat_x_axis(q), quat_to_matrix(q)[:, :, 0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(quat_x_axis(q[0]), quat_to_matrix(q[0])[:, 0], rtol=0, atol=1e-15)

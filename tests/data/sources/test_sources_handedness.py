"""CARLA's left-handed frames → ours (docs/data-contract.md §1), the conversion every adapter
applies at the edge."""

import numpy as np

from mmcd_data.geometry.quaternion import quaternion_from_matrix
from mmcd_data.sources.handedness import (
    carla_rotation_matrix,
    carla_transform_to_pose,
    points_to_right_handed,
    pose_to_right_handed,
    quaternion_to_right_handed,
)


def _zyx(roll, pitch, yaw):
    r, p, y = np.radians([roll, pitch, yaw])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    return rz @ ry @ rx


def test_points_negate_y_only():
    pts = np.array([[1.0, 2.0, 3.0, 0.5]], dtype=np.float32)
    out = points_to_right_handed(pts)
    assert out.dtype == np.float32 and out.tolist() == [[1.0, -2.0, 3.0, 0.5]]
    assert pts[0, 1] == 2.0  # input untouched


def test_carla_yaw_right_becomes_negative_yaw():
    pose = carla_transform_to_pose(
        10.0, 4.0, 1.0, yaw=90.0
    )  # CARLA: facing +y, which is to the right
    assert np.allclose(pose[:3, 3], [10.0, -4.0, 1.0])
    assert np.allclose(pose[:3, 0], [0.0, -1.0, 0.0], atol=1e-12)  # forward axis points right = −y


def test_euler_angles_map_like_carla_ros_bridge():
    rot = carla_transform_to_pose(0, 0, 0, roll=10.0, pitch=20.0, yaw=30.0)[:3, :3]
    assert np.allclose(rot, _zyx(10.0, -20.0, -30.0), atol=1e-12)  # (roll, −pitch, −yaw)


def test_transforming_commutes_with_conversion():
    rng = np.random.default_rng(3)
    lh_pose = np.eye(4)
    lh_pose[:3, :3] = carla_rotation_matrix(*rng.uniform(-180, 180, 3))
    lh_pose[:3, 3] = rng.normal(size=3)
    p = rng.normal(size=(5, 3))
    world_lh = (lh_pose[:3, :3] @ p.T).T + lh_pose[:3, 3]
    rh_pose = pose_to_right_handed(lh_pose)
    world_rh = (rh_pose[:3, :3] @ points_to_right_handed(p).T).T + rh_pose[:3, 3]
    assert np.allclose(world_rh, points_to_right_handed(world_lh))
    assert np.isclose(np.linalg.det(rh_pose[:3, :3]), 1.0)  # still a proper rotation


def test_quaternion_conversion_matches_the_matrix_one():
    rot = carla_rotation_matrix(15.0, -40.0, 120.0)
    q_lh = quaternion_from_matrix(rot)
    pose = np.eye(4)
    pose[:3, :3] = rot
    q_rh = quaternion_from_matrix(pose_to_right_handed(pose)[:3, :3])
    q = quaternion_to_right_handed(q_lh)
    assert np.allclose(q, q_rh) or np.allclose(q, -q_rh)

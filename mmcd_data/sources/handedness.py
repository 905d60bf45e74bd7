"""CARLA / Unreal Engine 4 frames are left-handed (x forward, y right, z up); ours are right-handed
ISO 8855 (x forward, y left, z up), docs/data-contract.md §1. The conversion is the reflection
S = diag(1, −1, 1):

- a point or position p ↦ S p (negate y);
- a pose T (4×4, child → parent) ↦ S T S, so that S (T p) = (S T S)(S p): converting the points
  and the pose and then transforming gives the converted result of transforming first;
- a quaternion (x, y, z, w) ↦ (−x, y, −z, w) (the same reflection: the rotation axis is reflected
  and, the reflection flipping handedness, the angle changes sign);
- CARLA Euler angles (roll, pitch, yaw) ↦ (roll, −pitch, −yaw) in the right-handed z-y-x
  convention, as carla-ros-bridge's transforms.carla_rotation_to_RPY does (CARLA's positive yaw
  turns right and positive pitch raises the nose; ours turn left and lower it).

carla-ros-bridge already applies this before publishing (lidar.py negates y; transforms.py
converts locations and rotations), so ROS bags from it are right-handed and need nothing; data
read straight from CARLA (COOPERNAUT / AutoCast folders) is converted here, at the edge.
"""

from __future__ import annotations

import numpy as np

_REFLECT = np.diag([1.0, -1.0, 1.0])


def points_to_right_handed(points: np.ndarray) -> np.ndarray:
    """(N, ≥3) points with y to the right → y to the left (a copy, same dtype)."""
    out = np.array(points, copy=True)
    out[:, 1] = -out[:, 1]
    return out


def pose_to_right_handed(pose: np.ndarray) -> np.ndarray:
    """(4, 4) left-handed pose → right-handed: S T S."""
    s = np.eye(4)
    s[:3, :3] = _REFLECT
    return s @ np.asarray(pose, dtype=np.float64) @ s


def quaternion_to_right_handed(quat) -> np.ndarray:
    x, y, z, w = (float(v) for v in quat)
    return np.array([-x, y, -z, w])


def carla_rotation_matrix(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """CARLA's rotation (left-handed, degrees) as its own 3×3 matrix, the formula of
    carla::geom::Transform (also AutoCast's Utils.TransformMatrix_WorldCoords)."""
    cy, sy = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    cr, sr = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    cp, sp = np.cos(np.radians(pitch_deg)), np.sin(np.radians(pitch_deg))
    return np.array(
        [
            [cp * cy, cy * sp * sr - sy * cr, -(cy * sp * cr + sy * sr)],
            [sy * cp, sy * sp * sr + cy * cr, cy * sr - sy * sp * cr],
            [sp, -(cp * sr), cp * cr],
        ]
    )


def carla_transform_to_pose(
    x: float, y: float, z: float, roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0
) -> np.ndarray:
    """A CARLA transform (metres, degrees, left-handed) → our right-handed 4×4 pose."""
    pose = np.eye(4)
    pose[:3, :3] = carla_rotation_matrix(roll, pitch, yaw)
    pose[:3, 3] = (x, y, z)
    return pose_to_right_handed(pose)

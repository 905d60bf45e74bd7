"""4×4 poses ↔ translation + unit quaternion (x, y, z, w), the form foxglove.FrameTransform,
geometry_msgs/Pose and tf2 carry.

The round trip matrix → quaternion → matrix is exact up to float64 rounding (≈1e-16 per entry
for a proper rotation): the quaternion is taken from the largest diagonal combination
(Shepperd's method), which keeps the square root well conditioned for every rotation.

Rounding makes quaternion → matrix → quaternion differ from the start in the last bits, so a
trial read and written again would not reproduce its own /tf bytes. `split_pose` therefore takes
`known`: matrix bytes → the unit quaternion a reader decoded them from (`remember`), and gives
that quaternion back for a pose that is still bit for bit that matrix.
"""

from __future__ import annotations

import numpy as np


def quaternion_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) rotation → (4,) float64 quaternion (x, y, z, w) with w ≥ 0."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    candidates = (trace, m[0, 0], m[1, 1], m[2, 2])
    k = int(np.argmax(candidates))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s)
    quat = np.array(q, dtype=np.float64)
    quat /= np.linalg.norm(quat)
    return -quat if quat[3] < 0 else quat


def matrix_from_quaternion(quat: np.ndarray) -> np.ndarray:
    """(4,) quaternion (x, y, z, w), normalised here → (3, 3) float64 rotation."""
    x, y, z, w = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ],
        dtype=np.float64,
    )


def split_pose(
    pose: np.ndarray, known: dict[bytes, np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) pose → translation (3,), quaternion (4,) x, y, z, w."""
    pose = np.asarray(pose, dtype=np.float64)
    quat = known.get(pose.tobytes()) if known else None
    return pose[:3, 3].copy(), (
        quat.copy() if quat is not None else quaternion_from_matrix(pose[:3, :3])
    )


def remember(known: dict[bytes, np.ndarray], pose: np.ndarray, quat) -> None:
    """Note that `pose` was made from `quat`, if that is a unit quaternion with w ≥ 0 (the form
    `quaternion_from_matrix` gives: a canonical trial never carries another)."""
    q = np.array(quat, dtype=np.float64)
    if q.shape == (4,) and q[3] >= 0 and abs(float(q @ q) - 1.0) <= 4e-16:
        known.setdefault(np.asarray(pose, dtype=np.float64).tobytes(), q)


def pose_from(translation, quat) -> np.ndarray:
    """translation (3,), quaternion (x, y, z, w) → (4, 4) float64 pose."""
    pose = np.eye(4, dtype=np.float64)
    pose[:3, :3] = matrix_from_quaternion(quat)
    pose[:3, 3] = np.asarray(translation, dtype=np.float64)
    return pose


def yaw_of(pose: np.ndarray) -> float:
    """Heading (rotation about z) of a pose, radians."""
    return float(np.arctan2(pose[1, 0], pose[0, 0]))


def pose_from_xyz_yaw(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4, dtype=np.float64)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = (x, y, z)
    return pose

"""The LiDAR stage of the model input: what each agent's cloud is
reduced to before the encoder samples its keypoints.

A raw return set is ~5,000 points per view, mostly road. Sampling `lidar_points` of them at
random and then farthest-point keypoints spends the budget on the ground and on far clutter, so
a hazard of a few dozen returns rarely reaches the model. The stage keeps the returns inside a
box in the ego's ground frame (its base_link: x forward, y left, z up from the road surface):
a z_min above the road removes the ground, the x / y limits remove what cannot matter to the
ego's decision. A voxel grid (`lidar_voxel` metres) then keeps one return per occupied voxel:
a near wall or car returns hundreds of points, a distant hazard a few dozen, and the grid evens
that out before the point budget is sampled, so the distant hazard keeps its share. The agent's cloud stays in its own LiDAR frame afterwards: the stage only chooses
points, so a collaborator's message (its keypoints) is still what it would send, and the ROI
needs only the ego's pose, which the ego shares anyway.

The stage is part of the model config (`lidar_roi`), saved in the checkpoint and applied by the
one decoder (`mmcd_model.data.loader.decode_sample`) that fit, the cache and eval all use.
"""

from __future__ import annotations

import numpy as np


def roi_mask(xyz: np.ndarray, to_ego_ground: np.ndarray, roi: tuple[float, ...]) -> np.ndarray:
    """xyz (N, 3) in the agent's LiDAR frame, to_ego_ground (4, 4): agent LiDAR → ego base_link,
    roi (x_min, x_max, y_min, y_max, z_min, z_max) → (N,) bool, True inside the box."""
    p = xyz.astype(np.float64) @ to_ego_ground[:3, :3].T + to_ego_ground[:3, 3]  # (N, 3) ego ground frame
    lo, hi = np.asarray(roi[0::2]), np.asarray(roi[1::2])
    return np.all((p >= lo) & (p <= hi), axis=1)


def keep_roi(points: np.ndarray, to_ego_ground: np.ndarray, roi: tuple[float, ...]) -> np.ndarray:
    """points (N, 4) → the rows inside the ROI, unchanged (agent LiDAR frame); all rows if no ROI."""
    if not roi or len(points) == 0:
        return points
    return points[roi_mask(points[:, :3], to_ego_ground, roi)]


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel of side `voxel` m (the first in the cloud's order), in the
    cloud's order; all points if voxel is 0."""
    if voxel <= 0 or len(points) == 0:
        return points
    cells = np.floor(points[:, :3] / voxel).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    return points[np.sort(first)]

"""Training targets every recording with a camera and a LiDAR has (docs/data-contract.md §4.3).

The auxiliary heads that help the RGB models most read the simulator's ground truth
(mmcd_data.dataset.view_targets): a user's CARLA bag without `/carla/objects`, or an AutoCast
trace, has none. But each of its samples holds dense geometry for every camera: the agent's own
LiDAR, the
camera and LiDAR mounts, and every agent's pose. Driving models of this field learn much from
targets of this kind (TransFuser: depth and bird's-eye maps from the sensors). From one sample
this module derives:

- per agent with a camera and a LiDAR, a sparse depth map: its LiDAR returns projected into its
  front camera (pinhole, the recorded intrinsics), on a TARGET_DEPTH_SHAPE grid over the image,
  the nearest return per cell (a z-buffer), uint16 mm, 0 where no return falls;
- per sample, a bird's-eye grid around the ego (OCCUPANCY_GRID, the ego's base_link): how many
  returns of every agent's LiDAR lie in each cell on that agent's own ground (the road: the cell
  is seen and free), at a vehicle's height above it and higher (OCCUPANCY_BANDS_M): a cell with
  returns at a vehicle's height and none higher holds something of a vehicle's size, a wall or a
  tree has returns higher up. Each agent's ground is its own base_link, so a collaborator on a
  slope keeps its road as road.

Only geometry the recording holds is used; a sample without a LiDAR, a camera or its mounts gets
no such target, and the card says how many trials have each (mmcd_data.split.cases).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from mmcd_data import schema
from mmcd_data.dataset import sample_meta
from mmcd_data.dataset.view_targets import intrinsics_matrix, pinhole

MIN_DEPTH_M = 0.5  # nearer returns are the agent's own body or noise
MAX_DEPTH_MM = np.iinfo(schema.DEPTH_DTYPE).max  # 65.535 m: farther returns are left out


def camera_depth(
    points: np.ndarray,
    camera_from_lidar: np.ndarray,
    camera: Mapping,
    shape: tuple[int, int] = schema.TARGET_DEPTH_SHAPE,
) -> np.ndarray:
    """(rows, cols) uint16 mm: the nearest of `points` (N, ≥3, LiDAR frame) per cell of a
    `shape` grid over the camera's image (optical frame: z forward, x right, y down)."""
    xyz = np.asarray(points, np.float64)[:, :3]
    cam = xyz @ camera_from_lidar[:3, :3].T + camera_from_lidar[:3, 3]
    z = cam[:, 2]
    mm = np.round(z * schema.DEPTH_MM_PER_M)
    keep = (z >= MIN_DEPTH_M) & (mm <= MAX_DEPTH_MM)
    cam, z, mm = cam[keep], z[keep], mm[keep]
    uv = pinhole(cam, intrinsics_matrix(camera), np.ones(len(cam), bool))
    u, v = uv[:, 0] / float(camera["width"]), uv[:, 1] / float(camera["height"])
    rows, cols = shape
    inside = (u >= 0) & (u < 1) & (v >= 0) & (v < 1)
    r = np.minimum((v[inside] * rows).astype(np.int64), rows - 1)
    c = np.minimum((u[inside] * cols).astype(np.int64), cols - 1)
    # A z-buffer: the nearest return of each cell. ufunc.at, not an indexed assignment, whose
    # order NumPy leaves open where a cell is written twice; so the bytes depend on the points.
    none = MAX_DEPTH_MM + 1
    nearest = np.full(shape, none, np.int64)
    np.minimum.at(nearest, (r, c), mm[inside].astype(np.int64))
    return np.where(nearest == none, 0, nearest).astype(schema.DEPTH_DTYPE)


def occupancy(clouds: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """OCCUPANCY_SHAPE uint8 counts from `clouds` of (points (N, ≥3) in an agent's LiDAR frame,
    that LiDAR → the agent's base_link, the agent's base_link → the ego's base_link)."""
    grid = schema.OCCUPANCY_GRID
    bands, nx, ny = schema.OCCUPANCY_SHAPE
    edges = (-np.inf, *schema.OCCUPANCY_BANDS_M)
    counts = np.zeros((bands, nx * ny), np.int64)
    for points, base_from_lidar, ego_from_base in clouds:
        xyz = np.asarray(points, np.float64)[:, :3]
        base = xyz @ base_from_lidar[:3, :3].T + base_from_lidar[:3, 3]
        ego = base @ ego_from_base[:3, :3].T + ego_from_base[:3, 3]
        ix = np.floor((ego[:, 0] - grid["x"][0]) / grid["cell_m"]).astype(np.int64)
        iy = np.floor((ego[:, 1] - grid["y"][0]) / grid["cell_m"]).astype(np.int64)
        on_grid = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        cell = ix * ny + iy
        height = base[:, 2]
        for band in range(bands):
            which = on_grid & (height >= edges[band]) & (height < edges[band + 1])
            counts[band] += np.bincount(cell[which], minlength=nx * ny)
    clipped = np.minimum(counts, np.iinfo(schema.OCCUPANCY_DTYPE).max)
    return clipped.astype(schema.OCCUPANCY_DTYPE).reshape(schema.OCCUPANCY_SHAPE)


def sample_lidar_targets(
    clouds: Mapping[str, np.ndarray], meta: Mapping, cameras: Sequence[str], where: str
) -> dict[str, np.ndarray]:
    """The target members (name → array) of one sample: `clouds` are the decoded LiDAR members
    by agent (those the case keeps), `cameras` the agents whose camera the case keeps. A depth
    map for each of `cameras` with a LiDAR, a camera record and both mounts; the occupancy grid
    when some agent in `clouds` and the ego have poses."""
    entries = sample_meta.agents(meta)
    out: dict[str, np.ndarray] = {}
    for agent in cameras:
        entry = entries.get(agent) or {}
        if agent not in clouds or entry.get(schema.META_CAMERA) is None:
            continue
        lidar_mount = sample_meta.agent_matrix(meta, agent, schema.META_LIDAR_MOUNT, where, False)
        camera_mount = sample_meta.agent_matrix(meta, agent, schema.META_CAMERA_MOUNT, where, False)
        if lidar_mount is None or camera_mount is None:
            continue
        camera_from_lidar = np.linalg.inv(camera_mount) @ lidar_mount
        out[schema.member(schema.MEMBER_TARGET_DEPTH, agent)] = camera_depth(
            clouds[agent], camera_from_lidar, entry[schema.META_CAMERA]
        )
    ego_pose = sample_meta.agent_matrix(meta, schema.EGO, schema.META_POSE, where, False)
    placed = []
    for agent, points in clouds.items():
        pose = sample_meta.agent_matrix(meta, agent, schema.META_POSE, where, False)
        mount = sample_meta.agent_matrix(meta, agent, schema.META_LIDAR_MOUNT, where, False)
        if ego_pose is not None and pose is not None and mount is not None:
            placed.append((points, mount, np.linalg.inv(ego_pose) @ pose))
    if placed:
        out[schema.MEMBER_TARGET_OCCUPANCY] = occupancy(placed)
    return out

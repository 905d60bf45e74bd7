"""Feature vectors of the learnability probe (`mmcd_data.probe.learnability`), one per WebDataset
sample.

Every feature is expressed in the ego's base_link frame (ISO 8855: x forward, y left, z up),
the frame the decision is made in (paper §III-C moves collaborator LiDAR into it the same way):

- `oracle_features`: the privileged state of the hazard actor relative to the ego, i.e. what
  perfect perception would hand the decision model. Zeros and a "no hazard" flag where the frame
  has no hazard actor.
- `lidar_grid`: a bird's-eye occupancy grid of above-ground LiDAR returns, log(1 + count) per
  cell. Each agent's points go LiDAR frame → its base_link (`lidar_mount`) → world (`pose`) →
  ego base_link (inverse ego pose); ground returns are dropped by height, as a flat road is what
  the built-in scenarios have (README, "The built-in generator").
- `rgb_grid`: the front camera image area-averaged to a coarse colour grid, in [0, 1].

Pure functions over decoded meta.json dicts and member bytes; no file I/O.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from mmcd_data import schema
from mmcd_data.dataset import sample_meta, samples, view_targets
from mmcd_data.errors import DataError

ORACLE_FEATURES = (
    "no_hazard",
    "rel_x",
    "rel_y",
    "rel_z",
    "distance",
    "rel_vx",
    "rel_vy",
    "closing_speed",
    "time_to_closest_s",
    "closest_distance",
    "rel_yaw_cos",
    "rel_yaw_sin",
    "hazard_speed",
    "ego_speed",
    "length",
    "width",
)
HORIZON_S = 20.0  # cap of time_to_closest_s: beyond it the actor is no threat at this frame


@dataclass(frozen=True)
class GridSpec:
    """The bird's-eye grid (metres, ego base_link) and the coarse image size of the probe.

    4 m cells over 100 m × 100 m, 20 m behind to 80 m ahead: wide enough for the oncoming car of
    `overtaking` 40–60 m ahead and the cross traffic of `red_light` (README, "The built-in
    generator").
    """

    x_min: float = -20.0
    x_max: float = 80.0
    y_min: float = -50.0
    y_max: float = 50.0
    cell_m: float = 4.0
    z_min: float = 0.5  # returns lower than this above the ego's road plane count as ground
    z_max: float = 4.0  # and higher than this as buildings' upper floors / sky clutter
    image_w: int = 16
    image_h: int = 12

    @property
    def shape(self) -> tuple[int, int]:
        return (
            math.ceil((self.x_max - self.x_min) / self.cell_m),
            math.ceil((self.y_max - self.y_min) / self.cell_m),
        )

    @property
    def rgb_size(self) -> int:
        return self.image_w * self.image_h * 3


def ego_from_world(meta: Mapping, where: str) -> np.ndarray:
    return np.linalg.inv(sample_meta.agent_matrix(meta, schema.EGO, schema.META_POSE, where))


# --- (a) oracle ----------------------------------------------------------------------------------
def oracle_features(meta: Mapping, where: str) -> np.ndarray:
    """The `ORACLE_FEATURES` of one frame: hazard box and velocity relative to the ego, ego
    speed."""
    ego_pose = sample_meta.agent_matrix(meta, schema.EGO, schema.META_POSE, where)
    ego_speed = float(sample_meta.agents(meta)[schema.EGO].get(schema.META_SPEED) or 0.0)
    hazard = meta.get(schema.META_HAZARD_ACTOR)
    if not hazard:
        return _no_hazard(ego_speed)
    try:
        center = np.asarray(hazard["center"], dtype=np.float64).reshape(3)
        velocity = np.asarray(hazard["velocity"], dtype=np.float64).reshape(3)
        size = np.asarray(hazard["size"], dtype=np.float64).reshape(3)
        yaw = float(hazard["yaw"])
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(where, f"meta.json: malformed {schema.META_HAZARD_ACTOR!r}: {e}") from None
    rot = ego_pose[:3, :3].T  # world → ego rotation
    rel = rot @ (center - ego_pose[:3, 3])
    ego_velocity = ego_speed * ego_pose[:3, 0]  # the ego drives along its x axis
    rel_v = rot @ (velocity - ego_velocity)
    distance = float(np.linalg.norm(rel[:2]))
    closing = -float(rel[:2] @ rel_v[:2]) / distance if distance > 1e-6 else 0.0
    # Constant-velocity closest approach: when and how near the actor passes the ego.
    v2 = float(rel_v[:2] @ rel_v[:2])
    t_close = (
        float(np.clip(-(rel[:2] @ rel_v[:2]) / v2, 0.0, HORIZON_S)) if v2 > 1e-9 else HORIZON_S
    )
    closest = float(np.linalg.norm(rel[:2] + t_close * rel_v[:2]))
    ego_yaw = math.atan2(ego_pose[1, 0], ego_pose[0, 0])
    return np.array(
        [
            0.0,
            *rel,
            distance,
            *rel_v[:2],
            closing,
            t_close,
            closest,
            math.cos(yaw - ego_yaw),
            math.sin(yaw - ego_yaw),
            float(np.linalg.norm(velocity[:2])),
            ego_speed,
            size[0],
            size[1],
        ]
    )


def _no_hazard(ego_speed: float) -> np.ndarray:
    out = np.zeros(len(ORACLE_FEATURES))
    out[ORACLE_FEATURES.index("no_hazard")] = 1.0
    out[ORACLE_FEATURES.index("time_to_closest_s")] = HORIZON_S
    out[ORACLE_FEATURES.index("ego_speed")] = ego_speed
    return out


# --- (b) LiDAR occupancy -------------------------------------------------------------------------
def points_in_ego(
    meta: Mapping, agent: str, points: np.ndarray, ego_inv: np.ndarray, where: str
) -> np.ndarray:
    """(N, 3) float64: `agent`'s LiDAR points in the ego base_link frame."""
    pose = sample_meta.agent_matrix(meta, agent, schema.META_POSE, where)
    t = ego_inv @ pose @ sample_meta.agent_matrix(meta, agent, schema.META_LIDAR_MOUNT, where)
    return points[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]


def occupancy_counts(
    points_ego: np.ndarray, grid: GridSpec, weights: np.ndarray | None = None
) -> np.ndarray:
    """(H·W,) int64 above-ground return counts per cell; points outside the grid are dropped.
    With `weights` (one per point), the float64 sum of the kept points' weights per cell."""
    nx, ny = grid.shape
    ix = np.floor((points_ego[:, 0] - grid.x_min) / grid.cell_m)
    iy = np.floor((points_ego[:, 1] - grid.y_min) / grid.cell_m)
    keep = (
        (points_ego[:, 2] > grid.z_min)
        & (points_ego[:, 2] < grid.z_max)
        & (ix >= 0)
        & (ix < nx)
        & (iy >= 0)
        & (iy < ny)
    )
    cells = (ix[keep] * ny + iy[keep]).astype(np.int64)
    kept = None if weights is None else np.asarray(weights, np.float64)[keep]
    return np.bincount(cells, weights=kept, minlength=nx * ny)


def lidar_grids(
    sample: Mapping, meta: Mapping, grid: GridSpec, where: str
) -> tuple[np.ndarray, np.ndarray]:
    """(ego-only grid, collaborative grid), each (H·W,) float32 log(1 + count): the collaborative
    one adds every collaborator's returns that the sample carries to the ego's."""
    ego_inv = ego_from_world(meta, where)
    ego = np.zeros(grid.shape[0] * grid.shape[1], dtype=np.int64)
    collab = ego.copy()
    for agent in samples.sample_agents(sample):
        name = schema.member(schema.MEMBER_LIDAR, agent)
        if name not in sample:
            continue
        counts = occupancy_counts(
            points_in_ego(meta, agent, samples.decode_npy(sample[name]), ego_inv, where), grid
        )
        collab += counts
        if agent == schema.EGO:
            ego += counts
    return np.log1p(ego).astype(np.float32), np.log1p(collab).astype(np.float32)


# --- (c) RGB -------------------------------------------------------------------------------------
def rgb_grid(jpeg: bytes, grid: GridSpec, where: str) -> np.ndarray:
    """(image_h · image_w · 3,) float32 in [0, 1]: the image area-averaged to the coarse grid."""
    # Decoding at 1/4 scale is several times faster and loses nothing a 16 × 12 grid keeps.
    img = cv2.imdecode(np.frombuffer(jpeg, dtype=np.uint8), cv2.IMREAD_REDUCED_COLOR_4)
    if img is None:
        raise DataError(where, "a JPEG member does not decode")
    small = cv2.resize(img, (grid.image_w, grid.image_h), interpolation=cv2.INTER_AREA)
    return (small.astype(np.float32) / 255.0).ravel()


def rgb_slots(sample: Mapping, slots: Sequence[str], grid: GridSpec, where: str) -> np.ndarray:
    """Each slot's coarse image and a presence flag, concatenated in `slots` order; zeros for an
    agent the sample lacks (out of range, masked), so the linear probe sees a fixed layout."""
    parts = []
    for agent in slots:
        jpeg = sample.get(schema.member(schema.MEMBER_RGB, agent))
        if jpeg is None:
            parts.append(np.zeros(grid.rgb_size + 1, dtype=np.float32))
        else:
            parts.append(np.append(rgb_grid(jpeg, grid, where), np.float32(1.0)))
    return np.concatenate(parts)


# --- (d) ideal per-camera perception -------------------------------------------------------------
def rgb_box_slots(sample: Mapping, meta: Mapping, slots: Sequence[str], where: str) -> np.ndarray:
    """What a perfect hazard detector in each camera would give, and where each camera is: per slot
    a presence flag, whether the hazard is in view (mmcd_data.dataset.view_targets, occlusion
    included), the centre (u, v) of its projected box, and the slot's pose in the ego frame (x, y,
    cos and
    sin of the yaw). Zeros for an agent the sample lacks. It is told which car is the hazard, so
    it bounds from above what an RGB model can learn from single frames."""
    present = [
        a if sample.get(schema.member(schema.MEMBER_RGB, a)) is not None else None for a in slots
    ]
    targets = view_targets.sample_targets(meta, [a or "" for a in present], len(slots))
    ego_inv = ego_from_world(meta, where)
    parts = []
    for i, agent in enumerate(present):
        if agent is None:
            parts.append(np.zeros(8))
            continue
        pose = ego_inv @ sample_meta.agent_matrix(meta, agent, schema.META_POSE, where)
        yaw = math.atan2(pose[1, 0], pose[0, 0])
        parts.append(
            np.array(
                [
                    1.0,
                    float(targets.in_view[i]),
                    *targets.centre[i],
                    pose[0, 3],
                    pose[1, 3],
                    math.cos(yaw),
                    math.sin(yaw),
                ]
            )
        )
    return np.concatenate(parts)

"""Auxiliary perception targets from a sample's ground truth (docs/data-contract.md §3.3).

The brake bit alone says *whether* to brake, never *what* in a camera calls for it, and a model
trained on it from scratch learns which trial it sees rather than the scene
(docs/benchmarks-history.md, f05672a, "Why the RGB-side models stay weak"). The simulator knows
what each camera sees: the hazard actor's box (`hazard_actor` in meta.json), how many of each
camera's pixels fall on it (`hazard.agents.<agent>.pixels`), every agent's pose, camera mount and
intrinsics. From those this module derives, per sample, targets that say *where*:

- per view: whether the hazard is in that camera (≥ `MIN_PIXELS` pixels on it, so occlusion is
  respected), and where: the centre of its projected box in normalised image coordinates;
- per sample: the hazard's position and velocity in the ego's ground frame (base_link: x forward,
  y left), when some camera sees it;
- and the same about every vehicle (`actors` in meta.json, `vehicle_targets`): per view the box
  centres of the vehicles it sees, an occluded one left out by its LiDAR returns, and per sample
  their positions and velocities in the ego's ground frame.

They are training targets only: a model is never given them as input, and `mmcd-model eval`
never computes them. A source without the ground truth (no `hazard_actor`, no `actors` in
meta.json) gets none (`available` False), and a trainer that asks for them says so.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from mmcd_data import schema
from mmcd_data.dataset import sample_meta

# A hazard under this many camera pixels (at the recorded resolution) counts as not in view:
# a few pixels at 224 × 168 are under one pixel of the model's input.
MIN_PIXELS = 30


@dataclass(frozen=True)
class SampleTargets:
    available: bool  # the sample's meta.json has the hazard ground truth
    in_view: np.ndarray  # (V,) bool: the hazard is in that agent's camera
    centre: np.ndarray  # (V, 2) float32: (u, v) of its projected box centre in [0, 1], 0 where not
    hazard_seen: bool  # some camera has the hazard in view
    hazard_ego: (
        np.ndarray
    )  # (4,) float32: x, y (m), vx, vy (m/s) in the ego's ground frame; 0 if unseen


def box_corners(box: dict) -> np.ndarray:
    """(8, 3) world corners of a ground-truth box {center, size, yaw}; corner k has bit 0 set for
    +length/2, bit 1 for +width/2, bit 2 for +height/2."""
    half = np.asarray(box["size"], np.float64) / 2
    signs = np.array([[1 if k & bit else -1 for bit in (1, 2, 4)] for k in range(8)], np.float64)
    local = signs * half
    c, s = np.cos(box["yaw"]), np.sin(box["yaw"])
    xy = local[:, :2] @ np.array([[c, s], [-s, c]])
    return np.column_stack([xy, local[:, 2]]) + np.asarray(box["center"], np.float64)


def in_boxes(points: np.ndarray, boxes: Sequence[Mapping]) -> np.ndarray:
    """(P, M) bool: whether point p lies inside ground-truth box m {center, size, yaw}."""
    centre = np.array([b["center"] for b in boxes], np.float64).reshape(-1, 3)
    half = np.array([b["size"] for b in boxes], np.float64).reshape(-1, 3) / 2
    yaw = np.array([b["yaw"] for b in boxes], np.float64)
    d = points[:, None, :] - centre[None]  # (P, M, 3)
    c, s = np.cos(yaw)[None], np.sin(yaw)[None]
    return (
        (np.abs(c * d[..., 0] + s * d[..., 1]) <= half[None, :, 0])
        & (np.abs(-s * d[..., 0] + c * d[..., 1]) <= half[None, :, 1])
        & (np.abs(d[..., 2]) <= half[None, :, 2])
    )


def project(
    world: np.ndarray, world_from_camera: np.ndarray, k: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (u, v) of world points in an optical camera (z forward), and whether each is in
    front."""
    cam = (np.linalg.inv(world_from_camera) @ np.column_stack([world, np.ones(len(world))]).T).T[
        :, :3
    ]
    front = cam[:, 2] > 0.1
    return pinhole(cam, k, front), front


def pinhole(cam: np.ndarray, k: np.ndarray, front: np.ndarray) -> np.ndarray:
    """(N, 2) pixel (u, v) of points in the optical frame (N, 3) through intrinsics `k`; a point
    not `front` gets the pixel of depth 1 (a number, never a division by zero)."""
    z = np.where(front, cam[:, 2], 1.0)
    return np.column_stack([k[0, 0] * cam[:, 0] / z + k[0, 2], k[1, 1] * cam[:, 1] / z + k[1, 2]])


def intrinsics_matrix(camera: dict) -> np.ndarray:
    return np.array(
        [[camera["fx"], 0.0, camera["cx"]], [0.0, camera["fy"], camera["cy"]], [0.0, 0.0, 1.0]]
    )


def box_centre_in_image(
    box: dict, world_from_camera: np.ndarray, camera: dict
) -> tuple[float, float] | None:
    """Centre of the box's projection clipped to the image, in [0, 1] × [0, 1]; None when no corner
    is in front of the camera or the clipped box is empty."""
    uv, front = project(box_corners(box), world_from_camera, intrinsics_matrix(camera))
    if not front.any():
        return None
    w, h = float(camera["width"]), float(camera["height"])
    u0, v0 = np.clip(uv[front].min(0), 0, [w, h])
    u1, v1 = np.clip(uv[front].max(0), 0, [w, h])
    if u1 <= u0 or v1 <= v0:
        return None
    return float((u0 + u1) / 2 / w), float((v0 + v1) / 2 / h)


def sample_targets(meta: dict, agents: Sequence[str], views: int) -> SampleTargets:
    """The targets of one sample for its agents in slot order (agent 0 = the ego), padded to
    `views`."""
    in_view = np.zeros(views, bool)
    centre = np.zeros((views, 2), np.float32)
    hazard_ego = np.zeros(4, np.float32)
    box = meta.get(schema.META_HAZARD_ACTOR)
    visibility = (meta.get(schema.META_HAZARD) or {}).get(schema.META_AGENTS) or {}
    if box is None:
        return SampleTargets(False, in_view, centre, False, hazard_ego)
    entries = sample_meta.agents(meta)
    for i, agent in enumerate(list(agents)[:views]):
        entry = entries.get(agent) or {}
        if (
            int((visibility.get(agent) or {}).get("pixels", 0)) < MIN_PIXELS
            or entry.get(schema.META_CAMERA) is None
        ):
            continue
        mount = entry.get(schema.META_CAMERA_MOUNT)
        mount = np.asarray(mount if mount is not None else np.eye(4))
        uv = box_centre_in_image(
            box, np.asarray(entry[schema.META_POSE], np.float64) @ mount, entry[schema.META_CAMERA]
        )
        if uv is not None:
            in_view[i] = True
            centre[i] = uv
    seen = bool(in_view.any())
    if seen:
        hazard_ego[:] = box_in_ego_frame(
            box, np.asarray(entries[schema.EGO][schema.META_POSE], np.float64)
        )
    return SampleTargets(True, in_view, centre, seen, hazard_ego)


def box_in_ego_frame(box: dict, ego_pose: np.ndarray) -> np.ndarray:
    """(x, y, vx, vy) of the box's centre and velocity in the ego's base_link (x forward, y
    left)."""
    centre = np.linalg.inv(ego_pose) @ np.append(np.asarray(box["center"], np.float64), 1.0)
    velocity = ego_pose[:3, :3].T @ np.asarray(box.get("velocity", (0.0, 0.0, 0.0)), np.float64)
    return np.array([centre[0], centre[1], velocity[0], velocity[1]], np.float32)


# A vehicle with fewer of an agent's LiDAR returns inside its box counts as hidden from that
# agent's camera: the LiDAR sits on the same roof, and at the downsampled 8192 points vehicles
# 40–55 m from an agent in the default set keep 4–5 of its returns, nearer ones tens to hundreds.
MIN_RETURNS = 3
# The nearest vehicles kept per view and per sample; the default set's views see 2–8.
MAX_VEHICLES = 12


@dataclass(frozen=True)
class VehicleTargets:
    """Targets about every vehicle, not only the hazard (docs/data-contract.md §3.3): what a view
    sees, so the RGB trunk learns to find cars, and where they stand around the ego, so the
    aggregator learns to place them. Slots are nearest first; unused slots are 0 and not valid."""

    available: bool  # the sample's meta.json lists the actors
    known: np.ndarray  # (V,) bool: the view has an image and its agent a LiDAR count
    centre: np.ndarray  # (V, K, 2) float32: (u, v) in [0, 1] of each vehicle the view sees
    valid: np.ndarray  # (V, K) bool
    ego_state: np.ndarray  # (K, 4) float32: x, y, vx, vy in the ego's ground frame
    ego_valid: np.ndarray  # (K,) bool: seen by some view of the sample


def own_body(pose: np.ndarray, actors: Sequence[Mapping]) -> np.ndarray:
    """(M,) bool: which boxes hold the agent whose base_link → world is `pose` (its footprint
    holds the agent's origin; the origin is on the ground, which a box may start just above)."""
    return np.array(
        [in_boxes(np.array([[*pose[:2, 3], box["center"][2]]]), [box])[0, 0] for box in actors],
        bool,
    )


def vehicle_targets(
    meta: dict, agents: Sequence[str], views: int, k: int = MAX_VEHICLES
) -> VehicleTargets:
    """Every vehicle of `actors` that a view sees (≥ MIN_RETURNS of its agent's LiDAR returns in
    the box and the box projected into its image; the agent's own body left out), per view as
    image centres and per sample in the ego's ground frame."""
    known = np.zeros(views, bool)
    centre = np.zeros((views, k, 2), np.float32)
    valid = np.zeros((views, k), bool)
    ego_state = np.zeros((k, 4), np.float32)
    ego_valid = np.zeros(k, bool)
    actors = meta.get(schema.META_ACTORS)
    if not isinstance(actors, list):
        return VehicleTargets(False, known, centre, valid, ego_state, ego_valid)
    entries = sample_meta.agents(meta)
    seen_by_any: dict[int, float] = {}  # actor index → its distance to the nearest viewer
    for i, agent in enumerate(list(agents)[:views]):
        entry = entries.get(agent) or {}
        if entry.get(schema.META_CAMERA) is None or not actors:
            continue
        if agent not in (actors[0].get(schema.META_LIDAR_RETURNS) or {}):
            continue
        known[i] = True
        pose = np.asarray(entry[schema.META_POSE], np.float64)
        mount = entry.get(schema.META_CAMERA_MOUNT)
        world_from_camera = pose @ np.asarray(mount if mount is not None else np.eye(4))
        own = own_body(pose, actors)
        found = []
        for m, box in enumerate(actors):
            returns = int((box.get(schema.META_LIDAR_RETURNS) or {}).get(agent, 0))
            if own[m] or returns < MIN_RETURNS:
                continue
            uv = box_centre_in_image(box, world_from_camera, entry[schema.META_CAMERA])
            if uv is None:
                continue
            distance = float(np.linalg.norm(np.asarray(box["center"], np.float64) - pose[:3, 3]))
            found.append((distance, m, uv))
            seen_by_any[m] = min(distance, seen_by_any.get(m, np.inf))
        for slot, (_, _, uv) in enumerate(sorted(found)[:k]):
            centre[i, slot], valid[i, slot] = uv, True
    ego = entries.get(schema.EGO) or {}
    if seen_by_any and ego.get(schema.META_POSE) is not None:
        ego_pose = np.asarray(ego[schema.META_POSE], np.float64)
        ego_own = own_body(ego_pose, actors)
        placed = sorted(
            (float(np.hypot(*s[:2])), m, s)
            for m in seen_by_any
            if not ego_own[m]
            for s in [box_in_ego_frame(actors[m], ego_pose)]
        )
        for slot, (_, _, state) in enumerate(placed[:k]):
            ego_state[slot], ego_valid[slot] = state, True
    return VehicleTargets(True, known, centre, valid, ego_state, ego_valid)

"""Ground-truth boxes of every actor, per frame (schema.TOPIC_ACTORS; docs/data-contract.md).

A box is the actor's mesh bounds in its own frame, grown by `BOX_MARGIN_M` on every side, placed
at the actor's pose: so every LiDAR return on the actor (hits on its triangles, moved along the
ray by the range noise) lies inside it, and a consumer can count the returns that survive
sampling by a point-in-box test. Velocity is the world-frame velocity of the footprint centre:
speed along the route plus the sideways rate of a lane change. Values are rounded to 0.1 mm
(0.1 mrad, 0.1 mm/s) so the JSON stays short and byte-stable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmcd_data.sim.meshes import Mesh
from mmcd_data.sim.traffic import State, Traffic

BOX_MARGIN_M = 0.1  # five times the LiDAR's range noise σ (sensors.LidarSpec.range_noise_m)
DIGITS = 4


@dataclass(frozen=True)
class LocalBox:
    centre: np.ndarray  # (3,) in the actor's base_link
    size: np.ndarray  # (3,) length, width, height


def local_box(mesh: Mesh, margin: float = BOX_MARGIN_M) -> LocalBox:
    lo, hi = mesh.vertices.min(0).astype(np.float64), mesh.vertices.max(0).astype(np.float64)
    return LocalBox((lo + hi) / 2, hi - lo + 2 * margin)


def entry(
    actor_id: int, kind: str, box: LocalBox, x: float, y: float, z: float, yaw: float, velocity
) -> dict:
    """One actor's record: its box centre in the world, size, yaw about +z and velocity."""
    c, s = np.cos(yaw), np.sin(yaw)
    cx, cy, cz = box.centre
    centre = (x + c * cx - s * cy, y + s * cx + c * cy, z + cz)
    return _record(actor_id, kind, centre, box, yaw, velocity)


def _record(actor_id: int, kind: str, centre, box: LocalBox, yaw: float, velocity) -> dict:
    return {
        "id": int(actor_id),
        "class": kind,
        "center": [round(float(v), DIGITS) for v in centre],
        "size": [round(float(v), DIGITS) for v in box.size],
        "yaw": round(float(yaw), DIGITS),
        "velocity": [round(float(v), DIGITS) for v in velocity],
    }


def vehicle_entries(traffic: Traffic, st: State, boxes: list[LocalBox]) -> list[dict]:
    """`entry` of every vehicle, its box centres placed by one vectorised expression (the same
    operations per element as `entry`'s), from the traffic's memoised lane and pose."""
    lane, lane_cos, lane_sin, yaw = traffic.lane_trig(st)
    vx = (st.v * lane_cos - st.d_rate * lane_sin).tolist()
    vy = (st.v * lane_sin + st.d_rate * lane_cos).tolist()
    n = len(traffic.actors)
    cx, cy, cz = np.array([b.centre for b in boxes[:n]]).T
    c, s = np.cos(yaw), np.sin(yaw)
    centres = zip(
        (lane.x + c * cx - s * cy).tolist(),
        (lane.y + s * cx + c * cy).tolist(),
        (0.0 + cz).tolist(),
    )
    return [
        _record(i, a.shape.kind, centre, boxes[i], yaw_i, (vx_i, vy_i, 0.0))
        for i, (a, centre, yaw_i, vx_i, vy_i) in enumerate(
            zip(traffic.actors, centres, yaw.tolist(), vx, vy)
        )
    ]


def actors_message(
    scene,
    traffic: Traffic,
    st: State,
    boxes: list[LocalBox],
    hazard: int | None,
    extra: list[dict] | None = None,
) -> dict:
    """The frame's TOPIC_ACTORS message: every vehicle (and `extra` actors, e.g. a UAV)."""
    return {
        "hazard": None if hazard is None else int(hazard),
        "actors": vehicle_entries(traffic, st, boxes) + list(extra or []),
    }

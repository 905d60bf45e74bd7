"""Where the ego is exposed, and how close it comes: the geometry of an episode's outcome
(`episode.py`, docs/generator.md §11).

Every measure is on the actors' footprints, the rectangles the traffic moves (`Traffic.length`,
`Traffic.width` at the pose of `Traffic.poses`), the same ones the expert's look-ahead tests.

The conflict zone of each scenario is where the ego's path meets the hazard's, from the layouts
of `world.py` and the routes of `scenarios.py`; at the junctions the ego has cleared it when
every corner of its footprint is at least the margin beyond the zone's far edge:

- `left_turn`: the main road the ego turns across (the oncoming left-turn lane, where the truck
  waits, and the oncoming through lane, where the platoon comes); cleared when the ego's
  footprint is north of the main road's far edge (y ≥ `world.MAIN_HALF` + margin);
- `red_light`: the cross street, where the red-light runner crosses the ego's lane; cleared when
  the ego's footprint is east of the cross street's far edge (x ≥ `world.CROSS_HALF` + margin);
- `overtaking`: the oncoming lane, which the ego pulls out into to pass the truck and where the
  oncoming platoon comes (hidden by the truck). The decision the scenario asks for is when to pull
  out, so the zone is cleared once the ego has pulled out past the point of no return (half the
  plan's offset: `Traffic` then keeps it pulling out, braking or not) with every car of the
  hazard platoon (`Scene.hazards`; none in a normal trial) behind its footprint by the margin.
  Not the whole pass: 13–21 s in the ego is still beside the slow truck when the road's oncoming
  traffic (kept off only its first 230 m, `scenarios.overtaking`) reaches it, and those cars do
  not brake for a car in their lane, so a pass waited out to its end ends head-on for every
  policy, the expert included (all 24 trials of seed 0).

The aerial variants share their ground scenario's zone (the UAV is not in the traffic).
"""

from __future__ import annotations

import numpy as np

from mmcd_data.sim import world
from mmcd_data.sim.scenarios import Scene
from mmcd_data.sim.traffic import State, Traffic, footprints_overlap


def corners(traffic: Traffic, poses, i: int) -> np.ndarray:
    """(4, 2) corners of actor i's footprint, in turn around it."""
    x, y, yaw = poses
    c, s = np.cos(yaw[i]), np.sin(yaw[i])
    hl, hw = traffic.length[i] / 2, traffic.width[i] / 2
    along, side = np.array([c, s]) * hl, np.array([-s, c]) * hw
    centre = np.array([x[i], y[i]])
    return centre + np.array([along + side, -along + side, -along - side, along - side])


def cleared(scene: Scene, traffic: Traffic, st: State, poses, margin_m: float) -> bool:
    """Whether the ego's footprint is beyond the scenario's conflict zone by `margin_m`."""
    box = corners(traffic, poses, scene.ego)
    ground = scene.scenario.removeprefix("aerial_")
    if ground == "left_turn":
        return bool(box[:, 1].min() >= world.MAIN_HALF + margin_m)
    if ground == "red_light":
        return bool(box[:, 0].min() >= world.CROSS_HALF + margin_m)
    if ground == "overtaking":
        if st.d[scene.ego] < scene.overtake.offset / 2:  # `Traffic._lateral`'s point of no return
            return False
        # along the road (east): every hazard's footprint behind the ego's rear by the margin
        rear = box[:, 0].min()
        return all(corners(traffic, poses, h)[:, 0].max() <= rear - margin_m for h in scene.hazards)
    raise ValueError(f"no conflict zone for scenario {scene.scenario}")


def overlapping(traffic: Traffic, poses) -> np.ndarray:
    """Per actor, whether its footprint overlaps the ego's (no safety margin)."""
    x, y, yaw = poses
    half_len, half_wid = traffic.length / 2, traffic.width / 2
    return footprints_overlap(x, y, yaw, half_len, half_wid, traffic.ego, inflate=(0, 0))


def collided(traffic: Traffic, poses) -> int | None:
    """The actor whose footprint overlaps the ego's (the nearest, if several), or None."""
    hit = overlapping(traffic, poses)
    if not hit.any():
        return None
    x, y, _ = poses
    e = traffic.ego
    return int(np.argmin(np.where(hit, np.hypot(x - x[e], y - y[e]), np.inf)))


def gap(traffic: Traffic, poses, j: int) -> float:
    """The distance between the ego's footprint and actor j's (0 where they overlap): between two
    convex polygons apart, the least distance from a corner of one to an edge of the other."""
    if overlapping(traffic, poses)[j]:
        return 0.0
    a, b = corners(traffic, poses, traffic.ego), corners(traffic, poses, j)
    return float(min(_corner_to_edge(a, b), _corner_to_edge(b, a)))


def _corner_to_edge(points: np.ndarray, polygon: np.ndarray) -> float:
    start = polygon
    edge = np.roll(polygon, -1, axis=0) - start  # (4, 2): edge k from corner k to k + 1
    rel = points[:, None, :] - start[None, :, :]  # (points, edges, 2)
    t = np.clip((rel * edge).sum(-1) / (edge * edge).sum(-1), 0.0, 1.0)
    return float(np.linalg.norm(rel - t[..., None] * edge, axis=-1).min())


def ttc(traffic: Traffic, st: State, poses, j: int) -> float | None:
    """Time until the ego's and actor j's footprints meet if both kept their present velocity and
    heading (0 if they overlap now; None if they never would).

    Exact for the two rectangles: on each axis of the separating-axis test the footprints overlap
    during one interval of time, and they meet at the start of the intervals' intersection."""
    _, lane_cos, lane_sin, _ = traffic.lane_trig(st)
    vx = st.v * lane_cos - st.d_rate * lane_sin  # as `ground_truth.vehicle_entries`
    vy = st.v * lane_sin + st.d_rate * lane_cos
    x, y, yaw = poses
    e = traffic.ego
    p = np.array([x[j] - x[e], y[j] - y[e]])
    u = np.array([vx[j] - vx[e], vy[j] - vy[e]])
    rects = [
        (np.cos(yaw[k]), np.sin(yaw[k]), traffic.length[k] / 2, traffic.width[k] / 2)
        for k in (e, j)
    ]
    lo, hi = 0.0, np.inf
    for c, s, _, _ in rects:
        for ax, ay in ((c, s), (-s, c)):
            reach = sum(
                abs(hl * (ax * ck + ay * sk)) + abs(hw * (ay * ck - ax * sk))
                for ck, sk, hl, hw in rects
            )
            at, rate = float(ax * p[0] + ay * p[1]), float(ax * u[0] + ay * u[1])
            if rate == 0.0:
                if abs(at) > reach:
                    return None  # apart on this axis for ever
                continue
            t1, t2 = (-reach - at) / rate, (reach - at) / rate
            lo, hi = max(lo, min(t1, t2)), min(hi, max(t1, t2))
            if lo > hi:
                return None
    return float(lo)

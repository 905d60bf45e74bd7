"""The privileged time-to-collision expert (docs/generator.md §5; COOPERNAUT / AutoCast's rule-based
expert).

It knows every actor's route and intent, visible or not, and asks: if the ego went on as planned
(IDM along its route, overtaking manoeuvre included), when would its footprint first overlap
another vehicle's? It rolls the whole scene forward with the same `Traffic.step` that drives the
recording, so predicted and real motion agree. A conflict within `horizon_s` → brake; the ego
then drives by that decision, so the label is exactly the motion recorded.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from mmcd_data import schema
from mmcd_data.sim.traffic import MAX_DECEL, State, Traffic, clip_scalar

TTC_HORIZON_S = 3.0  # AutoCast's expert brakes for conflicts about 3 s ahead
RELEASE_HORIZON_S = 4.0  # once braking, hold the brake until no conflict within 4 s (hysteresis:
# without it a nearly stopped ego toggles, since crawling pushes the conflict past 3 s)
LOOKAHEAD_DT = 0.1
PROCEED_SPEED = 0.6  # share of its desired speed the ego is assumed to go on at: a slowed ego
# still "would" meet the threat, so it waits for it to pass instead of creeping into its path
FOLLOWING_GAP_M = 20.0


@dataclass(frozen=True)
class Conflict:
    ttc_s: float
    actor: int  # index of the actor the ego would hit first


def first_conflict(
    traffic: Traffic, st: State, horizon_s: float = TTC_HORIZON_S, dt: float = LOOKAHEAD_DT
) -> Conflict | None:
    """Roll the scene forward with the ego proceeding; the earliest predicted overlap, if any.

    Through the traffic's memo (`Traffic.leader_gap`, `lookahead`): the same values as `leaders`,
    `footprints_overlap` at `poses` and `step`, and while the ego goes on as predicted, the next
    frame's look-ahead is this one's shifted by a step, already computed.
    """
    e = traffic.ego
    gap = traffic.leader_gap(st)
    if gap[e] > FOLLOWING_GAP_M:  # not when following a vehicle: that would be a phantom conflict
        v = st.v.copy()
        v[e] = max(v[e], PROCEED_SPEED * traffic.v0[e])
        st = replace(st, v=v)
    for k in range(int(round(horizon_s / dt)) + 1):
        overlap, st = traffic.lookahead(st, dt)
        if overlap is not None:
            hit, x, y = overlap
            near = np.where(hit, np.hypot(x - x[e], y - y[e]), np.inf)
            return Conflict(round(k * dt, 6), int(np.argmin(near)))
    return None


@dataclass(frozen=True)
class Action:
    brake: int
    brake_raw: float
    throttle: float
    steer: float
    speed: float
    ttc_s: float | None
    cause: int | None  # actor index that made the ego brake

    def as_dict(self) -> dict:
        return {
            "brake": self.brake,
            "brake_raw": self.brake_raw,
            "throttle": self.throttle,
            "steer": self.steer,
            "speed": self.speed,
            "ttc_s": self.ttc_s,
            "cause": self.cause,
        }


def action(
    traffic: Traffic,
    st: State,
    conflict: Conflict | None,
    accel: float,
    yaw_rate: float,
    braking: bool,
) -> Action:
    """The ego's recorded action: the expert's brake, or IDM's own braking when it is hard.

    brake_raw is 1 for an expert brake, otherwise IDM's deceleration as a fraction of the
    physical maximum, so gentle car-following stays below the label threshold.
    """
    horizon = RELEASE_HORIZON_S if braking else TTC_HORIZON_S
    expert = conflict is not None and conflict.ttc_s <= horizon
    return _action(traffic, st, conflict, expert, accel, yaw_rate)


def driven(
    traffic: Traffic,
    st: State,
    conflict: Conflict | None,
    accel: float,
    yaw_rate: float,
    brake: bool,
) -> Action:
    """The recorded action of an ego whose brake another policy decided (`policies.py`): `action`
    with that brake in place of the expert's, so the label is still the motion recorded (IDM's
    own hard braking counts too); ttc_s is the expert's predicted conflict, and its actor is the
    cause of a brake when there is one."""
    return _action(traffic, st, conflict, brake, accel, yaw_rate)


def _action(
    traffic: Traffic,
    st: State,
    conflict: Conflict | None,
    expert: bool,
    accel: float,
    yaw_rate: float,
) -> Action:
    e = traffic.ego
    # clip_scalar: np.clip's result on one number, without its overhead
    raw = 1.0 if expert else float(clip_scalar(-accel / MAX_DECEL, 0.0, 1.0))
    brake = int(raw >= schema.DEFAULT_BRAKE_THRESHOLD)
    cause = conflict.actor if expert and conflict is not None else None
    if brake and cause is None:
        _, lead = traffic.idm(st)
        cause = int(lead[e]) if lead[e] >= 0 else None
    v = float(st.v[e])
    wheelbase = 0.6 * traffic.length[e]
    steer = float(clip_scalar(np.arctan(wheelbase * yaw_rate / max(v, 1.0)) / 0.6, -1, 1))
    throttle = 0.0 if brake else float(clip_scalar(accel / traffic.a_max[e], 0.0, 1.0))
    return Action(
        brake,
        round(raw, 6),
        round(throttle, 6),
        round(steer, 6),
        round(v, 6),
        None if conflict is None else conflict.ttc_s,
        cause,
    )


def decide(traffic: Traffic, st: State, accel: float, yaw_rate: float, braking: bool) -> Action:
    """The expert's action at this state, given whether it was braking a frame ago."""
    return action(
        traffic, st, first_conflict(traffic, st, RELEASE_HORIZON_S), accel, yaw_rate, braking
    )

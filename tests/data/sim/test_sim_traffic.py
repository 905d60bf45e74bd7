"""Routes, IDM traffic and the TTC expert on hand-built scenes (no rendering)."""

from __future__ import annotations

import numpy as np
import pytest

from mmcd_data.sim import expert, world
from mmcd_data.sim.meshes import VehicleShape
from mmcd_data.sim.routes import RouteTable, build_route
from mmcd_data.sim.traffic import Actor, Traffic, footprints_overlap

CAR = VehicleShape("car", 4.5, 1.8, 1.5)
RED = np.zeros(3, np.float32)


def _actor(route, s, v, v0, role="background", stop_s=np.inf):
    return Actor(role, CAR, RED, route, s, v, v0, stop_s)


def _run(traffic, seconds, dt=0.1, ego_brake=False):
    st = traffic.initial_state()
    out = [st]
    for _ in range(int(seconds / dt)):
        st, _ = traffic.step(st, dt, ego_brake)
        out.append(st)
    return out


def test_left_turn_route_ends_heading_north_in_its_lane():
    radius = 8.0
    r = world.left_turn_route(-20.0, radius)
    k = int(np.argmax(r.yaw >= np.pi / 2 - 1e-9))  # the end of the arc
    lw = world.LANE_W
    assert r.xy[k] == pytest.approx([lw / 2, -lw / 2 + radius], abs=0.05)
    assert r.xy[-1, 0] == pytest.approx(lw / 2, abs=0.05)  # then straight up the northbound lane


def test_follower_keeps_its_distance():
    routes = RouteTable([build_route(0, 0, 0, [("line", 500)])])
    traffic = Traffic(routes, [_actor(0, 50, 4, 4), _actor(0, 20, 12, 14)], ego=1)
    for st in _run(traffic, 30):
        gap = st.s[0] - st.s[1] - CAR.length
        assert gap > 1.5  # IDM never lets it touch
    assert st.v[1] == pytest.approx(4, abs=0.3)  # and it settles at the leader's speed


def test_red_light_stops_those_who_obey_only():
    routes = RouteTable([build_route(0, 0, 0, [("line", 300)])])
    stop = 60.0
    traffic = Traffic(
        routes, [_actor(0, 10, 9, 9, stop_s=stop), _actor(0, 0, 9, 9, role="ego")], ego=1
    )
    st = _run(traffic, 20)[-1]
    assert st.v[0] == pytest.approx(0, abs=0.05) and st.s[0] + CAR.length / 2 <= stop + 0.1
    runner = Traffic(routes, [_actor(0, 10, 9, 9)], ego=0)
    assert _run(runner, 10)[-1].s[0] > stop + 20


def _crossing(offset_s: float):
    """Ego eastbound, a car southbound; both reach (0, 0) after ≈4 s, the car `offset_s` later."""
    east = build_route(-40, 0, 0, [("line", 200)])
    south = build_route(0, 40, -np.pi / 2, [("line", 200)])
    routes = RouteTable([east, south])
    v = 10.0
    ego = _actor(0, 0, v, v, role="ego")
    car = _actor(1, -v * offset_s, v, v, role="threat")
    return Traffic(routes, [ego, car], ego=0)


def test_expert_sees_a_crossing_conflict_and_brakes_in_time():
    traffic = _crossing(0.0)
    st = traffic.initial_state()
    assert expert.first_conflict(traffic, st) is None  # 4 s away: beyond the 3 s horizon
    braking, collided = False, False
    for _ in range(80):
        a = float(traffic.idm(st)[0][0])
        act = expert.decide(traffic, st, a, 0.0, braking)
        braking = bool(act.brake)
        if braking:
            assert act.cause == 1 and act.ttc_s <= expert.RELEASE_HORIZON_S
        st, _ = traffic.step(st, 0.1, braking)
        x, y, yaw = traffic.poses(st)
        collided |= bool(
            footprints_overlap(x, y, yaw, traffic.length / 2, traffic.width / 2, 0, (0, 0))[1]
        )
    assert not collided


def test_no_brake_when_the_car_is_long_gone():
    traffic = _crossing(-3.0)  # the crossing car passes 3 s before the ego arrives
    st = traffic.initial_state()
    for _ in range(60):
        act = expert.decide(traffic, st, float(traffic.idm(st)[0][0]), 0.0, False)
        assert act.brake == 0
        st, _ = traffic.step(st, 0.1, False)

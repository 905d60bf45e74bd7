"""The six scenarios of docs/generator.md §1, after AutoCast scenes 6, 8 and 10 (paper §IV-A).

Each builder places the ego, the occluder (a truck or a queue of trucks), the threat (in
accident-prone trials), the witnesses that see the threat (the collaborator candidates) and
background traffic, all randomised from the trial's generator. The threat is timed against a
look-ahead of the ego alone, so in an accident-prone trial it really reaches the conflict point
when the ego would; in a normal trial there is none (or, at the red light, the cross car stops).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmcd_data import schema
from mmcd_data.sim import world
from mmcd_data.sim.meshes import cargo_colour, random_paint, random_shape
from mmcd_data.sim.routes import ROUTE_DS, Route, RouteTable
from mmcd_data.sim.shading import Lighting, random_lighting
from mmcd_data.sim.traffic import Actor, OvertakePlan, Traffic
from mmcd_data.sim.uav import Drift

KMH = 1 / 3.6
FOURTH_SHARE = 0.25
HOVER_HEIGHT_M = (22.0, 30.0)
LATE_S = 10.0  # a normal trial's oncoming platoon meets the ego this long after the start
WITNESS_HEADWAY_S = 0.3  # a close follower: about 4.5 m at 30 km/h, near enough to fill the camera


@dataclass(frozen=True)
class Hover:
    """An aerial collaborator holding station (22–30 m up, camera pitched down) with drift."""

    x: float
    y: float
    z: float
    yaw: float
    pitch_deg: float
    drift: Drift | None = None

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(x, y, z, yaw) at time t and its rate (vx, vy, vz, yaw rate)."""
        base = np.array([self.x, self.y, self.z, self.yaw])
        if self.drift is None:
            return base, np.zeros(4)
        return base + self.drift.offset(t), self.drift.rate(t)


@dataclass
class Scene:
    scenario: str
    accident: bool
    layout: world.Layout
    routes: RouteTable
    actors: list[Actor]
    ego: int
    threat: int | None
    collaborators: dict[str, int]  # agent name → actor index
    hover: Hover | None
    overtake: OvertakePlan | None
    lighting: Lighting
    # the threat and the cars close behind it (`_Builder.add_platoon`), which the ego must let
    # pass too; empty in a normal trial
    hazards: tuple[int, ...] = ()

    def traffic(self) -> Traffic:
        return Traffic(self.routes, self.actors, self.ego, self.overtake)


class _Builder:
    """Accumulates actors on a layout's lanes (plus extra routes) and their no-spawn zones."""

    def __init__(
        self, layout: world.Layout, rng: np.random.Generator, extra: dict[str, Route] | None = None
    ):
        self.layout, self.rng = layout, rng
        self.route_list = list(layout.lanes.values()) + list((extra or {}).values())
        self.route_index = {n: i for i, n in enumerate(list(layout.lanes) + list(extra or {}))}
        self.actors: list[Actor] = []
        self.keep_out: list[tuple[int, float, float]] = []  # (route, s_lo, s_hi)
        self.platoons: dict[int, list[int]] = {}  # lead actor → the cars close behind it
        self._table: RouteTable | None = None

    def table(self) -> RouteTable:
        """The routes' table, built once: the look-ahead (`_alone`) and the scene share it (the
        route list never changes, and traffic only reads the table)."""
        if self._table is None:
            self._table = RouteTable(self.route_list)
        return self._table

    def s_at(self, lane: str, x: float, y: float) -> float:
        r = self.route_list[self.route_index[lane]]
        h = np.array([np.cos(r.yaw[0]), np.sin(r.yaw[0])])
        return float((np.array([x, y]) - r.xy[0]) @ h)

    def add(
        self, role: str, kind: str, lane: str, s: float, v: float, v0: float, obeys_red: bool = True
    ) -> int:
        shape = random_shape(kind, self.rng)
        cargo = cargo_colour(self.rng) if kind == "truck" else None
        stop = self.layout.red_stop_s.get(lane, np.inf) if obeys_red else np.inf
        self.actors.append(
            Actor(
                role, shape, random_paint(self.rng), self.route_index[lane], s, v, v0, stop, cargo
            )
        )
        return len(self.actors) - 1

    def add_platoon(self, threat: int, lane: str, rng: np.random.Generator) -> list[int]:
        """Two cars close behind the threat: the first sees the threat; the ego must wait for it
        too (the gap is too short to go in), and while it does the second one sees the first."""
        first = self.add_behind(threat, lane, rng.uniform(4.0, 5.5))
        self.platoons[threat] = [first, self.add_behind(first, lane, rng.uniform(4.0, 5.5))]
        return list(self.platoons[threat])

    def add_behind(self, lead: int, lane: str, gap: float) -> int:
        """A witness car following `lead` closely (bumper gap `gap` m, short headway): it keeps the
        lead in its camera and LiDAR at close range all the way, as the car behind a hazard does."""
        a = self.actors[lead]
        i = self.add("witness", "car", lane, 0.0, a.v, a.v * 1.08, obeys_red=a.stop_s < np.inf)
        w = self.actors[i]
        w.s, w.headway_s = a.s - (a.shape.length + w.shape.length) / 2 - gap, WITNESS_HEADWAY_S
        return i

    def add_front(
        self, role: str, kind: str, lane: str, x: float, y: float, v: float, v0: float
    ) -> int:
        """A vehicle whose front bumper is at (x, y), e.g. waiting at a stop line."""
        i = self.add(role, kind, lane, 0.0, v, v0)
        self.actors[i].s = self.s_at(lane, x, y) - self.actors[i].shape.length / 2
        return i

    def forbid(self, lane: str, s_lo: float, s_hi: float) -> None:
        self.keep_out.append((self.route_index[lane], min(s_lo, s_hi), max(s_lo, s_hi)))

    def background(self, n: int, lanes: list[str]) -> None:
        """n lane-following vehicles, away from the scripted ones and the keep-out zones."""
        rng = self.rng
        idx = [self.route_index[lane] for lane in lanes]
        lengths = np.array([self.route_list[i].length for i in idx])
        placed, tries = 0, 0
        while placed < n and tries < 40 * n:
            tries += 1
            k = rng.choice(len(idx), p=lengths / lengths.sum())
            r, s = idx[k], rng.uniform(10.0, lengths[k] - 10.0)
            if any(r == kr and lo <= s <= hi for kr, lo, hi in self.keep_out):
                continue
            if any(a.route == r and abs(a.s - s) < 14.0 for a in self.actors):
                continue
            kind = rng.choice(["car", "van", "truck"], p=[0.72, 0.18, 0.10])
            v0 = rng.uniform(8.0, 12.0) * (0.8 if kind == "truck" else 1.0)
            lane = lanes[k]
            stop = self.layout.red_stop_s.get(lane, np.inf)
            queued = s < stop < s + 45.0  # close to a red light: already waiting
            self.add(
                "background", str(kind), lane, s, 0.0 if queued else v0 * rng.uniform(0.8, 1.0), v0
            )
            placed += 1


def _arrival(traffic: Traffic, until: float, dt: float, condition) -> float:
    """Time at which the ego, going on undisturbed, first meets `condition(x, y, state)`."""
    st = traffic.initial_state()
    for k in range(int(until / dt)):
        x, y, _ = traffic.poses(st)
        if condition(x[traffic.ego], y[traffic.ego], st):
            return k * dt
        st, _ = traffic.step(st, dt, ego_brake=False)
    return until


def _alone(b: _Builder, keep: list[int], ego: int, overtake: OvertakePlan | None = None) -> Traffic:
    """A traffic of only some actors (the ego and what it follows), to time the threat against."""
    actors = [b.actors[i] for i in keep]
    plan = None if overtake is None else OvertakePlan(overtake.start_s, keep.index(overtake.truck))
    return Traffic(b.table(), actors, keep.index(ego), plan)


def _witnesses_then_nearby(b: _Builder, ego: int, witnesses: list[int], n: int, rng) -> list[int]:
    """First the three best-placed witnesses (listed first: between them they have the hazard in
    view while the ego brakes), then the other witnesses and vehicles nearby in random order."""
    chosen = witnesses[:3]
    ex, ey = _xy(b, ego)
    near = [
        i
        for i, a in enumerate(b.actors)
        if i != ego and i not in witnesses and np.hypot(*(np.subtract(_xy(b, i), (ex, ey)))) < 100
    ]
    rest = list(witnesses[3:])
    rng.shuffle(rest)
    rng.shuffle(near)
    pool = rest + near  # the other witnesses come before the nearby traffic
    return (chosen + pool)[:n]


def _xy(b: _Builder, i: int) -> tuple[float, float]:
    """Where actor i starts (its route sample nearest its arclength)."""
    a = b.actors[i]
    r = b.route_list[a.route]
    k = int(np.clip(round(a.s / ROUTE_DS), 0, len(r.xy) - 1))
    return float(r.xy[k, 0]), float(r.xy[k, 1])


def overtaking(rng: np.random.Generator, accident: bool, n_background: int, dt: float):
    layout = world.two_lane_road(rng)
    b = _Builder(layout, rng)
    ego_s = 200.0 + rng.uniform(-5, 5)
    ego = b.add(
        "ego",
        "car",
        "east",
        ego_s,
        20 * KMH * rng.uniform(0.9, 1.1),
        30 * KMH * rng.uniform(0.95, 1.1),
    )
    gap = rng.uniform(7.0, 11.0)
    truck_v = rng.uniform(10, 14) * KMH
    truck = b.add("truck", "truck", "east", 0.0, truck_v, truck_v)
    b.actors[truck].s = (
        ego_s + b.actors[ego].shape.length / 2 + gap + b.actors[truck].shape.length / 2
    )
    plan = OvertakePlan(start_s=ego_s + rng.uniform(7.0, 13.0), truck=truck)
    lead = b.add(
        "witness", "car", "east", b.actors[truck].s + rng.uniform(20, 32), 9.0, rng.uniform(8, 10)
    )
    follower = b.add(
        "witness", "car", "east", ego_s - rng.uniform(11, 18), 5.5, 7.0
    )  # behind the ego
    witnesses = [truck, lead, follower]
    threat = None
    if accident:
        alone = _alone(b, [ego, truck], ego, plan)
        t_in = _arrival(alone, 8.0, dt, lambda x, y, st: st.d[alone.ego] > 1.4)
        t_meet = t_in + rng.uniform(0.3, 1.6)
        st = alone.initial_state()
        for _ in range(int(round(t_meet / dt))):
            st, _ = alone.step(st, dt, ego_brake=False)
        v_h = rng.uniform(30, 40) * KMH
        x_meet = alone.poses(st)[0][alone.ego]
        threat = b.add(
            "threat", "car", "west", b.s_at("west", x_meet + v_h * t_meet, 0.0), v_h, v_h
        )
        # the oncoming cars close behind it see it all the way; the gaps are too short to overtake
        # in, so the ego waits for them too (then the truck: it sees them pass its front)
        witnesses[:0] = b.add_platoon(threat, "west", rng)
    else:  # the same oncoming platoon, far enough off to meet the ego only after the trial
        v_h = rng.uniform(30, 40) * KMH
        lead_car = b.add(
            "background",
            "car",
            "west",
            b.s_at("west", _xy(b, ego)[0] + (v_h + 8.0) * LATE_S, 0.0),
            v_h,
            v_h,
        )
        # It starts ≈ 180 m off, beyond the communication range: listed first, its cars would be
        # chosen as collaborators and leave the ego with one or two agents for half the trial,
        # which a collaborative model could read as "a normal trial". The cars near the ego
        # (truck, lead, follower) come first instead, as an ego picking collaborators in
        # range would.
        witnesses += b.add_platoon(lead_car, "west", rng)
    # Oncoming background keeps clear of the overtaking window; the own lane ahead of the
    # truck is free.
    ego_x = _xy(b, ego)[0]
    b.forbid("west", b.s_at("west", ego_x + 230, 0), b.s_at("west", ego_x - 40, 0))
    b.forbid("east", ego_s - 30, b.actors[lead].s + 15)
    b.background(n_background, ["east", "west"])
    return b, ego, threat, witnesses, plan, None


def left_turn(rng: np.random.Generator, accident: bool, n_background: int, dt: float):
    layout = world.crossroads(rng)
    start_x = rng.uniform(-22, -15)
    b = _Builder(layout, rng, {"ego_left_turn": world.left_turn_route(start_x)})
    ego = b.add("ego", "car", "ego_left_turn", 0.0, rng.uniform(5.5, 7.0), rng.uniform(8.0, 9.5))
    truck = b.add_front("truck", "truck", "west_left", world.STOP_MAIN_X + 0.5, 1.75, 0.0, 0.0)
    north_car = b.add_front("witness", "car", "south", -1.75, world.STOP_CROSS_Y + 0.8, 0.0, 8.0)
    south_car = b.add_front("witness", "car", "north", 1.75, -world.STOP_CROSS_Y - 0.8, 0.0, 8.0)
    b.add(
        "background",
        "car",
        "east_left",
        b.s_at("east_left", start_x - rng.uniform(10, 16), -1.75),
        5.0,
        8.0,
    )
    witnesses = [north_car, south_car]
    threat = None
    if accident:
        alone = _alone(b, [ego], ego)
        t_arr = _arrival(alone, 9.0, dt, lambda x, y, st: y > 3.2)
        x_arr = 1.7
        v_h = rng.uniform(34, 40) * KMH
        x0 = x_arr + v_h * (t_arr + rng.uniform(-0.2, 0.9))
        threat = b.add("threat", "car", "west_through", b.s_at("west_through", x0, 5.25), v_h, v_h)
        platoon = b.add_platoon(threat, "west_through", rng)
    else:  # the same platoon, arriving after the ego has turned
        alone = _alone(b, [ego], ego)
        t_arr = _arrival(alone, 9.0, dt, lambda x, y, st: y > 3.2)
        v_h = rng.uniform(34, 40) * KMH
        x0 = 1.7 + v_h * (t_arr + rng.uniform(3.5, 5.0))
        lead_car = b.add(
            "background", "car", "west_through", b.s_at("west_through", x0, 5.25), v_h, v_h
        )
        platoon = b.add_platoon(lead_car, "west_through", rng)
    # the car waiting on the north side street sees each of them cross in front of it
    witnesses[:] = platoon + [north_car, truck, south_car]
    b.forbid("west_through", b.s_at("west_through", 140, 0), b.s_at("west_through", -60, 0))
    b.forbid("west_left", b.s_at("west_left", 40, 0), b.s_at("west_left", -40, 0))
    b.forbid("east_left", b.s_at("east_left", start_x - 8, 0), b.s_at("east_left", 250, 0))
    b.forbid("north", b.s_at("north", 0, -14), b.s_at("north", 0, 45))
    b.forbid("south", b.s_at("south", 0, 16), b.s_at("south", 0, -30))
    b.forbid("east_through", b.s_at("east_through", -20, 0), b.s_at("east_through", 25, 0))
    b.background(n_background, list(layout.lanes))
    # The truck faces the ego, so the threat is behind it: its LiDAR cannot see it; the cars
    # waiting on the cross street look across the main road.
    # The UAV: the oncoming platoon is 10–37 m out (east of the junction) while the ego brakes
    # for it, longer than a camera looking down the lane covers from 22–30 m up (its 46° side
    # does). Its camera therefore looks across the lane (north), the 60° side along it: ±13–18 m
    # of lane around the station (x = 22.5 ± 3) from that height. The station is 6 m south of
    # the lane: 26 m up, a 77° pitch (the middle of the draws) puts the optical axis on it, and
    # every draw keeps it in view (tests/data/sim/test_sim_uav.py).
    return b, ego, threat, witnesses, None, (22.5, 5.25 - 6.0, np.pi / 2)


def red_light(rng: np.random.Generator, accident: bool, n_background: int, dt: float):
    layout = world.crossroads(rng)
    b = _Builder(layout, rng)
    start_x = rng.uniform(-40, -30)
    v_e = rng.uniform(25, 32) * KMH
    ego = b.add("ego", "car", "east_through", b.s_at("east_through", start_x, 0), v_e, v_e * 1.05)
    front = -world.STOP_MAIN_X - 0.6
    trucks = []
    for _ in range(2):  # trucks queued to turn left, hiding the cross street from the ego
        trucks.append(b.add_front("truck", "truck", "east_left", front, -1.75, 0.0, 0.0))
        front -= b.actors[trucks[-1]].shape.length + rng.uniform(2.0, 3.5)
    south_car = b.add_front("witness", "car", "north", 1.75, -world.STOP_CROSS_Y - 0.8, 0.0, 8.0)
    # Across the intersection a car waits to turn left (yielding to the ego): it faces the cross
    # street from 9–11 m, so it has the red-light runner in view from its approach to its exit.
    turner = b.add_front(
        "witness", "car", "west_left", world.STOP_MAIN_X + rng.uniform(0.3, 2.0), 1.75, 0.0, 0.0
    )
    alone = _alone(b, [ego], ego)
    t_arr = _arrival(alone, 9.0, dt, lambda x, y, st: x > -1.75 - 3.0)
    v_r = rng.uniform(6, 9) * KMH  # slow: it crawls through on red, so the ego waits
    y0 = -5.25 + v_r * (t_arr + rng.uniform(-0.4, 0.7))
    if not accident:  # the same cross car, but it stops for its red light
        y0 = max(y0, world.STOP_CROSS_Y + 14.0)
    threat = b.add(
        "threat" if accident else "witness",
        "car",
        "south",
        b.s_at("south", 0, y0),
        v_r,
        v_r,
        obeys_red=not accident,
    )
    follower = b.add("witness", "car", "south", b.actors[threat].s - rng.uniform(14, 22), v_r, v_r)
    b.add(  # the oncoming car
        "witness",
        "car",
        "west_through",
        b.s_at("west_through", rng.uniform(38, 60), 5.25),
        8.5,
        9.0,
    )
    b.forbid("east_through", b.s_at("east_through", start_x - 14, 0), b.s_at("east_through", 25, 0))
    b.forbid("east_left", b.s_at("east_left", front - 3, 0), b.s_at("east_left", 250, 0))
    b.forbid("west_through", b.s_at("west_through", 100, 0), b.s_at("west_through", -30, 0))
    b.forbid("west_left", b.s_at("west_left", 80, 0), b.s_at("west_left", -30, 0))
    b.forbid("south", b.actors[follower].s - 12, b.s_at("south", 0, -40))
    b.forbid("north", b.s_at("north", 0, -world.STOP_CROSS_Y - 6), b.s_at("north", 0, 20))
    b.background(n_background, list(layout.lanes))
    witnesses = [turner, south_car, follower, trucks[0]]
    return (
        b,
        ego,
        threat if accident else None,
        witnesses,
        None,
        (-1.75, 6.0, -np.pi / 2),
    )  # the cross street's approach


BUILDERS = {"overtaking": overtaking, "left_turn": left_turn, "red_light": red_light}


def build_scene(
    scenario: str,
    rng: np.random.Generator,
    accident: bool,
    n_background: int,
    dt: float,
    n_collaborators: int | None = None,
) -> Scene:
    aerial = scenario.startswith("aerial_")
    ground = scenario.removeprefix("aerial_")
    b, ego, threat, witnesses, plan, approach = BUILDERS[ground](rng, accident, n_background, dt)
    # ground: the three witnesses, in a quarter of the trials with a fourth vehicle nearby (each
    # agent costs ray casting and disk: four in every trial would put the default set near 2 GB)
    n = 1 if aerial else (n_collaborators or 3 + int(rng.random() < FOURTH_SHARE))
    chosen = _witnesses_then_nearby(b, ego, witnesses, n, rng)
    collaborators = {schema.GROUND_COLLABORATORS[k]: i for k, i in enumerate(chosen)}
    hover = None
    if aerial:
        hover = _hover(b, ego, approach, rng)
    routes = b.table()
    return Scene(
        scenario,
        accident,
        b.layout,
        routes,
        b.actors,
        ego,
        threat,
        collaborators,
        hover,
        plan,
        random_lighting(rng),
        () if threat is None else (threat, *b.platoons.get(threat, ())),
    )


def _hover(b: _Builder, ego: int, approach, rng) -> Hover:
    """Above the hazard's approach to the conflict zone, looking steeply down at it.

    `approach` is the station's ground point (x, y) and the heading its camera looks, chosen by
    each scenario so that the stretch of lane where the hazards are while the ego waits for them
    is in view (overtaking: the oncoming lane 20–50 m ahead of the ego; the left turn looks
    across its lane, see `left_turn`). 22–30 m up with a 60° camera, a car below fills
    300–500 px of a 224×168 image: from the 30–50 m of a wide survey view it would be 50.
    """
    if approach is None:
        ex, _ = _xy(b, ego)
        approach = (ex + 35.0, world.LANE_W / 2, 0.0)
    cx, cy, heading = approach
    return Hover(
        cx + rng.uniform(-3, 3),
        cy + rng.uniform(-2, 2),
        rng.uniform(*HOVER_HEIGHT_M),
        float(heading),
        rng.uniform(70, 85),
        Drift.draw(rng),
    )

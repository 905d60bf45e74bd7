"""Lane-following traffic with the Intelligent Driver Model (Treiber, Hennecke, Helbing 2000).

Every actor drives along its route at arclength `s`; its acceleration follows IDM against the
nearest vehicle ahead in its path (found geometrically, so it works across lanes and turns) and
against a red stop line it obeys. The ego is an actor too: it proceeds by IDM unless the expert
brakes, and in the overtaking scenario it also moves laterally by `OvertakePlan`. The same
`step` drives the recorded world and the expert's privileged look-ahead (`expert.py`), so what the
expert predicts is exactly what would happen if the ego went on.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from mmcd_data.sim.meshes import VehicleShape
from mmcd_data.sim.routes import RouteTable

# IDM parameters (Treiber et al., typical urban values); trucks accelerate more slowly.
IDM_DELTA = 4.0
IDM_HEADWAY_S = 1.2
IDM_MIN_GAP = 2.0
IDM_COMFORT_DECEL = 2.0
MAX_DECEL = 9.0  # physical limit of any car's deceleration
EGO_BRAKE_DECEL = 6.0  # the expert's brake: firm, well short of an emergency stop
LEADER_MARGIN = 0.6  # lateral slack (m) beyond the two half-widths to count as "in my path"
LEADER_HEADING = np.deg2rad(60.0)  # a vehicle crossing or oncoming is not a leader
LATERAL_SPEED = 1.0  # m/s of sideways motion in a lane change (≈3.5 s per lane)
LANE_CHANGE_SLOPE = 0.2  # at most 0.2 m sideways per metre forward (≈11° heading)


@dataclass
class Actor:
    role: str  # "ego", "threat", "truck", "witness", "background"
    shape: VehicleShape
    paint: np.ndarray
    route: int  # index into the scene's RouteTable
    s: float
    v: float
    v0: float  # desired speed, m/s
    stop_s: float = np.inf  # arclength of a red stop line on its route that it obeys
    cargo: np.ndarray | None = None
    headway_s: float = (
        IDM_HEADWAY_S  # IDM time headway; a witness following the threat keeps a short one
    )


@dataclass(frozen=True)
class OvertakePlan:
    """Pull out to the left lane once past `start_s` and back in once clear of the truck."""

    start_s: float
    truck: int  # actor index of the vehicle being overtaken (same route as the ego)
    offset: float = 3.5  # metres to the left
    clearance: float = 6.0  # metres between the truck's front and the ego's rear before returning


@dataclass(frozen=True)
class Lane:
    """Per actor, from its route at its arclength: footprint centre (x, y) in the world (lateral
    offset applied), the route's heading there, and the curve speed limit."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    curve_limit: np.ndarray


@dataclass(frozen=True)
class State:
    s: np.ndarray  # (N,) arclength along each route
    v: np.ndarray  # (N,) speed
    d: np.ndarray  # (N,) lateral offset to the left of the route (only the ego moves it)
    d_rate: np.ndarray  # (N,) lateral speed


class Traffic:
    def __init__(
        self,
        routes: RouteTable,
        actors: list[Actor],
        ego: int,
        overtake: OvertakePlan | None = None,
    ):
        self.routes, self.actors, self.ego, self.overtake = routes, actors, ego, overtake
        self.route = np.array([a.route for a in actors])
        self.length = np.array([a.shape.length for a in actors])
        self.width = np.array([a.shape.width for a in actors])
        self.v0 = np.array([a.v0 for a in actors])
        self.stop_s = np.array([a.stop_s for a in actors])
        self.headway = np.array([a.headway_s for a in actors])
        self.a_max = np.where([a.shape.kind == "truck" for a in actors], 1.0, 1.6)
        # Pairwise constants of `leaders` and `idm`, fixed for the trial (the same
        # expressions, once).
        self._path_half_width = (self.width[:, None] + self.width[None, :]) / 2 + LEADER_MARGIN
        self._bumper_offset = (self.length[:, None] + self.length[None, :]) / 2
        self._idm_brake_term = 2 * np.sqrt(self.a_max * IDM_COMFORT_DECEL)

    def initial_state(self) -> State:
        n = len(self.actors)
        return State(
            np.array([a.s for a in self.actors], float),
            np.array([a.v for a in self.actors], float),
            np.zeros(n),
            np.zeros(n),
        )

    def lane(self, st: State) -> Lane:
        """Everything read off the routes at st: one lookup, which `lane_frame`, `poses`, `idm` and
        `step` share when handed it (the expert's look-ahead would otherwise look up each state
        thrice)."""
        x, y, yaw, curve_limit = self.routes.lookup(self.route, st.s)
        return Lane(x - st.d * np.sin(yaw), y + st.d * np.cos(yaw), yaw, curve_limit)

    def lane_frame(
        self, st: State, lane: Lane | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World (x, y) of every footprint centre and the heading of its route there."""
        lane = self.lane(st) if lane is None else lane
        return lane.x, lane.y, lane.yaw

    def poses(
        self, st: State, lane: Lane | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World (x, y, yaw) of every actor's footprint centre; yaw turns with a lane change."""
        x, y, yaw = self.lane_frame(st, lane)
        return x, y, yaw + np.arctan2(st.d_rate, np.maximum(st.v, 0.1))

    def leaders(self, st: State, x, y, yaw) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per actor: bumper gap to the vehicle ahead in its path, that vehicle's speed along it,
        its index.

        Judged in the lane frame (route heading), so a car starting a lane change still sees the
        vehicle it follows until it is clear of it sideways."""
        dx_w, dy_w = x[None, :] - x[:, None], y[None, :] - y[:, None]  # (i, j): j seen from i
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        ahead, side = c * dx_w + s * dy_w, -s * dx_w + c * dy_w
        in_path = (ahead > 0) & (np.abs(side) < self._path_half_width)
        np.fill_diagonal(in_path, False)
        # The relative heading (wrapped by a complex exponential, most of this function's cost) is
        # needed only for the few pairs ahead and alongside, and for each actor's chosen leader;
        # it is an elementwise function, so the same values as over the whole (N, N) grid.
        i_c, j_c = np.nonzero(in_path)
        in_path[i_c, j_c] = np.abs(_relative_heading(yaw[j_c], yaw[i_c])) < LEADER_HEADING
        gap = np.where(in_path, ahead - self._bumper_offset, np.inf)
        j = np.argmin(gap, axis=1)
        rows = np.arange(len(x))
        rel = _relative_heading(yaw[j], yaw)
        return gap[rows, j], st.v[j] * np.cos(rel), np.where(np.isfinite(gap[rows, j]), j, -1)

    def idm(self, st: State, lane: Lane | None = None) -> tuple[np.ndarray, np.ndarray]:
        """IDM acceleration of every actor, and the index of the leader it reacts to (-1: none)."""
        lane = self.lane(st) if lane is None else lane
        gap, v_lead, lead = self.leaders(st, lane.x, lane.y, lane.yaw)
        stop_gap = np.where(st.s < self.stop_s - 0.5, self.stop_s - st.s - self.length / 2, np.inf)
        use_stop = stop_gap < gap  # a red light is a stopped leader at the stop line
        gap = np.where(use_stop, stop_gap, gap)
        v_lead = np.where(use_stop, 0.0, v_lead)
        lead = np.where(use_stop, -1, lead)
        v0 = np.maximum(np.minimum(self.v0, lane.curve_limit), 1e-3)
        v = st.v
        s_star = IDM_MIN_GAP + np.maximum(
            0.0, v * self.headway + v * (v - v_lead) / self._idm_brake_term
        )
        free = 1.0 - (v / v0) ** IDM_DELTA
        interaction = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)
        a = np.clip(self.a_max * (free - interaction), -MAX_DECEL, self.a_max)
        parked = self.v0 <= 0  # waiting vehicles (a truck queued to turn) hold still
        a[parked] = np.where(v[parked] > 0, -MAX_DECEL, 0.0)
        return a, lead

    def step(
        self, st: State, dt: float, ego_brake: bool, lane: Lane | None = None
    ) -> tuple[State, np.ndarray]:
        """Advance every actor by dt; returns the new state and the accelerations applied."""
        a, _ = self.idm(st, lane)
        if ego_brake:
            a[self.ego] = min(a[self.ego], -EGO_BRAKE_DECEL)
        v = np.maximum(st.v + a * dt, 0.0)
        s = st.s + 0.5 * (st.v + v) * dt
        d, d_rate = st.d.copy(), st.d_rate.copy()
        if self.overtake is not None:
            d[self.ego], d_rate[self.ego] = self._lateral(st, ego_brake, dt)
        return replace(st, s=s, v=v, d=d, d_rate=d_rate), a

    def _lateral(self, st: State, braking: bool, dt: float) -> tuple[float, float]:
        plan, e = self.overtake, self.ego
        d = st.d[e]
        target = 0.0
        if st.s[e] >= plan.start_s and not (braking and d < plan.offset / 2):
            target = plan.offset  # pull out, unless braking before the point of no return
        truck_front = st.s[plan.truck] + self.length[plan.truck] / 2
        if st.s[e] - self.length[e] / 2 > truck_front + plan.clearance:
            target = 0.0  # clear of the truck: back into the own lane
        rate = min(LATERAL_SPEED, LANE_CHANGE_SLOPE * st.v[e])  # sideways only while rolling
        step = float(np.clip(target - d, -rate * dt, rate * dt))
        return d + step, step / dt


def _relative_heading(yaw_j: np.ndarray, yaw_i: np.ndarray) -> np.ndarray:
    """yaw_j − yaw_i wrapped to (−π, π]."""
    return np.angle(np.exp(1j * (yaw_j - yaw_i)))


def footprints_overlap(x, y, yaw, half_len, half_wid, i: int, inflate=(0.5, 0.3)) -> np.ndarray:
    """Separating-axis test of actor i's footprint (inflated by a safety margin) against all others.

    The four candidate axes (i's two, then every j's own two) are tested as the rows of one
    (4, N) array: the same products per element as one axis at a time, in far fewer numpy calls."""
    hl = half_len.copy()
    hw = half_wid.copy()
    hl[i] += inflate[0]
    hw[i] += inflate[1]
    dx, dy = x - x[i], y - y[i]
    c, s = np.cos(yaw), np.sin(yaw)
    ci, si = np.cos(yaw[i]), np.sin(yaw[i])
    ux, uy = (
        np.empty((4, len(x))),
        np.empty((4, len(x))),
    )  # filled row by row: np.stack/np.full cost more
    ux[0], ux[1], ux[2], ux[3] = ci, -si, c, -s
    uy[0], uy[1], uy[2], uy[3] = si, ci, s, c

    def radius(k_c, k_s, hl_k, hw_k):
        return np.abs(hl_k * (ux * k_c + uy * k_s)) + np.abs(hw_k * (-ux * k_s + uy * k_c))

    r_i = radius(c[i], s[i], hl[i], hw[i])
    r_j = radius(c, s, hl, hw)
    overlap = ~(np.abs(ux * dx + uy * dy) > r_i + r_j).any(0)
    overlap[i] = False
    return overlap

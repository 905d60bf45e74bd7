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
MEMO_STATES = 512  # states whose derived quantities a Traffic keeps (`Traffic._derived`)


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


class _Derived:
    """What one state determines, each part computed at most once (`Traffic._derived`)."""

    __slots__ = (
        "x",
        "y",
        "yaw",
        "limit",
        "cos",
        "sin",
        "pose_yaw",
        "leaders",
        "idm",
        "hit",
        "next",
    )

    def __init__(self) -> None:
        # lane: footprint centre, route yaw (its cos and sin), curve limit; then the pose yaw
        self.x = self.y = self.yaw = self.limit = self.cos = self.sin = self.pose_yaw = None
        self.leaders = None  # `Traffic.leaders`, plus the ego's row of its offsets dx, dy
        self.idm = None  # `Traffic.idm`
        self.hit = None  # the ego's overlaps and the footprints' x, y (`lookahead`); () if none
        self.next: dict = {}  # (dt, ego_brake) -> (next State, accelerations)


class Traffic:
    """The traffic of one trial.

    Everything it derives from a state (route lookup, leaders, IDM, the next state, the ego's
    footprint test) is a pure function of the state's values, so it is memoised by them
    (`_derived`): a frame asks for the same state's lane and IDM several times (simulate, the
    expert, the ground truth, the step), and while the ego neither brakes nor is sped up by the
    expert, the next frame's look-ahead repeats all but the last step of this frame's. The actors
    and the constants below are fixed for the trial; public methods hand out copies, so a caller
    that modifies what it gets cannot corrupt the memo.
    """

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
        # Per-call overheads paid once instead. The numbers below are the same values the
        # expressions they replace used; an array operand is cheaper than a Python scalar one.
        n = len(actors)
        self._route_first, self._route_length = routes.segments(self.route)
        # -inf on the diagonal: no actor is in its own path (no fill_diagonal per call)
        self._in_path_width = self._path_half_width.copy()
        np.fill_diagonal(self._in_path_width, -np.inf)
        self._pair_i, self._pair_j = np.divmod(np.arange(n * n), max(n, 1))  # flat (i, j) index
        self._row_first = np.arange(n) * n
        self._no_gap = np.full((n, n), np.inf)
        self._half_len = self.length / 2
        self._stop_limit = self.stop_s - 0.5
        # with no finite stop line, every stop gap is inf and never wins: skip that part of IDM
        self._any_stop = bool(np.isfinite(self.stop_s).any())
        self._parked = np.flatnonzero(self.v0 <= 0)
        self._min_gap, self._one = np.full(n, IDM_MIN_GAP), np.ones(n)
        self._tenth, self._v0_floor = np.full(n, 0.1), np.full(n, 1e-3)
        self._max_decel = np.full(n, -MAX_DECEL)
        # the expert's footprint test of the ego (`footprints_overlap` with its default inflation)
        self._ego_footprint = _inflated(self.length / 2, self.width / 2, ego, (0.5, 0.3))
        self._memo: dict[tuple, _Derived] = {}

    def initial_state(self) -> State:
        n = len(self.actors)
        return State(
            np.array([a.s for a in self.actors], float),
            np.array([a.v for a in self.actors], float),
            np.zeros(n),
            np.zeros(n),
        )

    # -- memo -------------------------------------------------------------------------------

    def _derived(self, st: State) -> _Derived:
        """The memo entry of st's values (a fresh, unkept one for arrays other than 1-D float64,
        whose bytes would not identify their values)."""
        s, v, d, d_rate = st.s, st.v, st.d, st.d_rate
        if not (
            s.dtype == _F64
            and v.dtype == _F64
            and d.dtype == _F64
            and d_rate.dtype == _F64
            and s.ndim == v.ndim == d.ndim == d_rate.ndim == 1
        ):
            return _Derived()
        key = (s.tobytes(), v.tobytes(), d.tobytes(), d_rate.tobytes())
        rec = self._memo.get(key)
        if rec is None:
            if len(self._memo) >= MEMO_STATES:
                del self._memo[next(iter(self._memo))]  # the oldest
            rec = self._memo[key] = _Derived()
        return rec

    def _lane_of(self, st: State, rec: _Derived) -> None:
        if rec.x is None:
            x, y, yaw, limit, cos, sin = self.routes.interp(
                self._route_first, self._route_length, st.s
            )
            d = st.d
            if self.routes.no_negative_zero and not np.count_nonzero(d):
                x_d, y_d = x, y  # x − (±0) = x, as x is never -0.0 (RouteTable.no_negative_zero)
            else:
                x_d, y_d = x - d * sin, y + d * cos
            rec.x, rec.y, rec.yaw, rec.limit, rec.cos, rec.sin = x_d, y_d, yaw, limit, cos, sin

    def _pose_yaw_of(self, st: State, rec: _Derived) -> np.ndarray:
        if rec.pose_yaw is None:
            self._lane_of(st, rec)
            rec.pose_yaw = rec.yaw + np.arctan2(st.d_rate, np.maximum(st.v, self._tenth))
        return rec.pose_yaw

    def _idm_of(self, st: State, rec: _Derived) -> tuple[np.ndarray, np.ndarray]:
        if rec.idm is None:
            self._lane_of(st, rec)
            rec.leaders = self._leaders(st.v, rec.x, rec.y, rec.yaw, rec.cos, rec.sin, False)
            rec.idm = self._idm(st, rec.limit, *rec.leaders[:3])
        return rec.idm

    def _next_of(
        self, st: State, rec: _Derived, dt: float, ego_brake: bool
    ) -> tuple[State, np.ndarray]:
        out = rec.next.get((dt, ego_brake))
        if out is None:
            a = self._idm_of(st, rec)[0]
            out = rec.next[dt, ego_brake] = self._advance(st, a, dt, ego_brake)
        return out

    # Shared (memoised) results for the expert and the ground truth: read-only.

    def lane_trig(self, st: State) -> tuple[Lane, np.ndarray, np.ndarray, np.ndarray]:
        """st's lane, the cos and sin of its yaw, and the pose yaw (shared arrays: read-only)."""
        rec = self._derived(st)
        yaw = self._pose_yaw_of(st, rec)
        return Lane(rec.x, rec.y, rec.yaw, rec.limit), rec.cos, rec.sin, yaw

    def leader_gap(self, st: State) -> np.ndarray:
        """`leaders(st, *lane_frame(st))[0]` (a shared array: read-only)."""
        rec = self._derived(st)
        self._idm_of(st, rec)
        return rec.leaders[0]

    def lookahead(self, st: State, dt: float) -> tuple[tuple | None, State | None]:
        """One step of the expert's look-ahead (shared arrays: read-only).

        ((overlap, x, y), None) if the ego's inflated footprint overlaps another's at st: per
        actor whether it does (`footprints_overlap` at `poses(st)`), and where the footprints
        are; otherwise (None, `step(st, dt, ego_brake=False)[0]`)."""
        rec = self._derived(st)
        a = self._idm_of(st, rec)[0]  # first: the leader search's offsets hold the ego's row
        if rec.hit is None:
            hl, hw, far2, e = self._ego_footprint
            dx, dy = rec.leaders[3:]  # = x - x[e], y - y[e]
            near = _near(dx, dy, far2)
            hit = None
            if near is not None:
                yaw = self._pose_yaw_of(st, rec)
                hit = _separating_axes(dx, dy, yaw[e], np.cos(yaw), np.sin(yaw), hl, hw, e, near)
            rec.hit = (hit, rec.x, rec.y) if hit is not None and hit.any() else ()
        if rec.hit:
            return rec.hit, None
        out = rec.next.get((dt, False))
        if out is None:
            out = rec.next[dt, False] = self._advance(st, a, dt, False)
        return None, out[0]

    # -- public ------------------------------------------------------------------------------

    def lane(self, st: State) -> Lane:
        """Everything read off the routes at st: one lookup, which `lane_frame`, `poses`, `idm` and
        `step` share when handed it (the expert's look-ahead would otherwise look up each state
        thrice)."""
        rec = self._derived(st)
        self._lane_of(st, rec)
        return Lane(rec.x.copy(), rec.y.copy(), rec.yaw.copy(), rec.limit.copy())

    def lane_frame(
        self, st: State, lane: Lane | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World (x, y) of every footprint centre and the heading of its route there."""
        if lane is None:
            rec = self._derived(st)
            self._lane_of(st, rec)
            return rec.x.copy(), rec.y.copy(), rec.yaw.copy()
        return lane.x, lane.y, lane.yaw

    def poses(
        self, st: State, lane: Lane | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World (x, y, yaw) of every actor's footprint centre; yaw turns with a lane change."""
        if lane is None:
            rec = self._derived(st)
            yaw = self._pose_yaw_of(st, rec)
            return rec.x.copy(), rec.y.copy(), yaw.copy()
        return lane.x, lane.y, lane.yaw + np.arctan2(st.d_rate, np.maximum(st.v, 0.1))

    def leaders(self, st: State, x, y, yaw) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per actor: bumper gap to the vehicle ahead in its path, that vehicle's speed along it,
        its index.

        Judged in the lane frame (route heading), so a car starting a lane change still sees the
        vehicle it follows until it is clear of it sideways."""
        return self._leaders(st.v, x, y, yaw, np.cos(yaw), np.sin(yaw))[:3]

    def _leaders(self, v, x, y, yaw, cos, sin, every_v_lead=True) -> tuple[np.ndarray, ...]:
        """`leaders`, plus the ego's row of the (i, j) offsets dx, dy. Without every_v_lead, v_lead
        is exact only where there is a leader (which is all IDM reads of it)."""
        dx_w, dy_w = x[None, :] - x[:, None], y[None, :] - y[:, None]  # (i, j): j seen from i
        c, s = cos[:, None], sin[:, None]
        ahead, side = c * dx_w + s * dy_w, -s * dx_w + c * dy_w
        in_path = (ahead > 0) & (np.abs(side) < self._in_path_width)
        # The relative heading (wrapped by a complex exponential, most of this function's cost) is
        # needed only for the few pairs ahead and alongside, and for each actor's chosen leader;
        # it is an elementwise function, so the same values as over the whole (N, N) grid.
        pairs = in_path.ravel().nonzero()[0]
        i_c, j_c = self._pair_i.take(pairs), self._pair_j.take(pairs)
        rel_c = _relative_heading(yaw.take(j_c), yaw.take(i_c))
        led = pairs[np.abs(rel_c) < LEADER_HEADING]  # ahead, alongside and heading my way
        gap = self._no_gap.copy()  # = np.where(led, ahead - bumper offset, inf)
        gap.ravel()[led] = ahead.ravel().take(led) - self._bumper_offset.ravel().take(led)
        j = gap.argmin(1)
        chosen = self._row_first + j
        gap = gap.ravel().take(chosen)  # = gap[rows, j]
        if every_v_lead:
            rel = _relative_heading(yaw.take(j), yaw)
        else:
            # a leader's relative heading is its pair's, already computed (the same values);
            # where there is no leader, v_lead is some finite number, which IDM ignores (its
            # interaction term is 0 where the gap is inf, and a stop line's v_lead is 0)
            rel = np.zeros(len(gap) ** 2)
            rel[pairs] = rel_c
            rel = rel.take(chosen)
        e = self.ego  # the ego's row: its offsets to everyone, for its footprint test
        v_lead, lead = v.take(j) * np.cos(rel), np.where(np.isfinite(gap), j, -1)
        return gap, v_lead, lead, dx_w[e].copy(), dy_w[e].copy()

    def idm(self, st: State, lane: Lane | None = None) -> tuple[np.ndarray, np.ndarray]:
        """IDM acceleration of every actor, and the index of the leader it reacts to (-1: none)."""
        if lane is None:
            a, lead = self._idm_of(st, self._derived(st))
            return a.copy(), lead.copy()
        return self._idm(st, lane.curve_limit, *self.leaders(st, lane.x, lane.y, lane.yaw))

    def _idm(self, st: State, curve_limit, gap, v_lead, lead) -> tuple[np.ndarray, np.ndarray]:
        v = st.v
        if self._any_stop:
            stop_gap = np.where(
                st.s < self._stop_limit, self.stop_s - st.s - self._half_len, np.inf
            )
            use_stop = stop_gap < gap  # a red light is a stopped leader at the stop line
            gap = np.where(use_stop, stop_gap, gap)
            v_lead = np.where(use_stop, 0.0, v_lead)
            lead = np.where(use_stop, -1, lead)
        else:
            lead = lead.copy()  # the result must not share the leaders' array
        v0 = np.maximum(np.minimum(self.v0, curve_limit), self._v0_floor)
        s_star = self._min_gap + np.maximum(
            0.0, v * self.headway + v * (v - v_lead) / self._idm_brake_term
        )
        free = self._one - (v / v0) ** IDM_DELTA
        interaction = np.where(np.isfinite(gap), (s_star / np.maximum(gap, self._tenth)) ** 2, 0.0)
        # = np.clip(·, -MAX_DECEL, a_max): the same for bounds that are not zero, without its
        # Python overhead
        a = np.minimum(np.maximum(self.a_max * (free - interaction), self._max_decel), self.a_max)
        if len(self._parked):  # waiting vehicles (a truck queued to turn) hold still
            parked = self._parked
            a[parked] = np.where(v[parked] > 0, -MAX_DECEL, 0.0)
        return a, lead

    def step(
        self, st: State, dt: float, ego_brake: bool, lane: Lane | None = None
    ) -> tuple[State, np.ndarray]:
        """Advance every actor by dt; returns the new state and the accelerations applied."""
        if lane is not None:
            return self._advance(st, self.idm(st, lane)[0], dt, ego_brake)
        new, a = self._next_of(st, self._derived(st), dt, ego_brake)
        copy = replace(
            new, s=new.s.copy(), v=new.v.copy(), d=new.d.copy(), d_rate=new.d_rate.copy()
        )
        return copy, a.copy()

    def _advance(
        self, st: State, a: np.ndarray, dt: float, ego_brake: bool
    ) -> tuple[State, np.ndarray]:
        if ego_brake:
            a = a.copy()  # a may be the memo's IDM result
            a[self.ego] = min(a[self.ego], -EGO_BRAKE_DECEL)
        v = np.maximum(st.v + a * dt, 0.0)
        s = st.s + 0.5 * (st.v + v) * dt
        d, d_rate = st.d.copy(), st.d_rate.copy()
        if self.overtake is not None:
            d[self.ego], d_rate[self.ego] = self._lateral(st, ego_brake, dt)
        if type(st) is State:  # dataclasses.replace costs more than the rest of the step
            return State(s, v, d, d_rate), a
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
        step = float(clip_scalar(target - d, -rate * dt, rate * dt))
        return d + step, step / dt


_F64 = np.dtype(np.float64)


def clip_scalar(x, lo, hi):
    """np.clip(x, lo, hi) for one number, bit for bit (signed zeros and NaN included), without the
    few microseconds of np.clip's dispatch."""
    y = lo if (lo > x or lo != lo) else x
    return hi if (hi < y or hi != hi) else y


def _relative_heading(yaw_j: np.ndarray, yaw_i: np.ndarray) -> np.ndarray:
    """yaw_j − yaw_i wrapped to (−π, π]."""
    z = np.exp(1j * (yaw_j - yaw_i))
    return np.arctan2(z.imag, z.real)  # what np.angle computes, without its Python overhead


def footprints_overlap(x, y, yaw, half_len, half_wid, i: int, inflate=(0.5, 0.3)) -> np.ndarray:
    """Separating-axis test of actor i's footprint (inflated by a safety margin) against all
    others."""
    hl, hw, far2, i = _inflated(half_len, half_wid, i, inflate)
    dx, dy = x - x[i], y - y[i]
    near = _near(dx, dy, far2)
    if near is None:
        return np.zeros(len(x), bool)
    return _separating_axes(dx, dy, yaw[i], np.cos(yaw), np.sin(yaw), hl, hw, i, near)


def _inflated(half_len, half_wid, i: int, inflate) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Half sizes with i's inflated, the squared centre distance from i beyond which a footprint
    cannot overlap i's (see `_near`), and i."""
    hl = half_len.copy()
    hw = half_wid.copy()
    hl[i] += inflate[0]
    hw[i] += inflate[1]
    reach = np.sqrt(hl * hl + hw * hw)  # circumradius; only a bound, so its rounding is immaterial
    return hl, hw, (1.5 * (reach + reach[i]) + 0.1) ** 2, i


def _near(dx: np.ndarray, dy: np.ndarray, far2: np.ndarray) -> np.ndarray | None:
    """The actors (i among them) whose footprints may overlap i's, from their offsets to i; None
    if only i.

    The others are separated from i by a wide margin on one of the axes the test tries: of i's
    two perpendicular axes one is within 45° of the line of centres, so the centres' projections
    on it lie at least distance/√2 apart, while a footprint's projected half extent is at most
    its circumradius. Beyond 1.5× the sum of the two circumradii (+ 0.1 m) that leaves ≥ 5 cm,
    more than rounding could ever make up: the full test would find them apart too."""
    far = dx * dx + dy * dy >= far2  # NaN stays a candidate
    if np.count_nonzero(far) >= len(dx) - 1:
        return None
    return (~far).nonzero()[0]


def _separating_axes(dx, dy, yaw_i, cos, sin, hl, hw, i: int, near: np.ndarray) -> np.ndarray:
    """The separating-axis test (axes: i's two, then j's two) of the candidates `near`, given
    i's yaw and everyone's cos and sin of it.

    In plain Python floats, with the same operations in the same order as the (4, N) numpy test it
    replaces, so the same bits decide; for the handful of candidates that is far cheaper."""
    overlap = np.zeros(len(dx), bool)
    c, s = cos.tolist(), sin.tolist()
    ci, si = float(np.cos(yaw_i)), float(np.sin(yaw_i))
    dx, dy, hl, hw = dx.tolist(), dy.tolist(), hl.tolist(), hw.tolist()
    c_i, s_i, hl_i, hw_i = c[i], s[i], hl[i], hw[i]

    def radius(ux, uy, k_c, k_s, hl_k, hw_k):
        return abs(hl_k * (ux * k_c + uy * k_s)) + abs(hw_k * (-ux * k_s + uy * k_c))

    own = [(ux, uy, radius(ux, uy, c_i, s_i, hl_i, hw_i)) for ux, uy in ((ci, si), (-si, ci))]
    for j in near.tolist():
        if j == i:
            continue
        c_j, s_j, hl_j, hw_j, dx_j, dy_j = c[j], s[j], hl[j], hw[j], dx[j], dy[j]
        axes = own + [
            (ux, uy, radius(ux, uy, c_i, s_i, hl_i, hw_i)) for ux, uy in ((c_j, s_j), (-s_j, c_j))
        ]
        for ux, uy, r_i in axes:
            if abs(ux * dx_j + uy * dy_j) > r_i + radius(ux, uy, c_j, s_j, hl_j, hw_j):
                break  # a separating axis
        else:
            overlap[j] = True
    return overlap

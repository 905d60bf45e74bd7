"""Routes: lane centrelines as arclength-parametrised polylines, looked up for many actors at once.

A route is sampled every `ROUTE_DS` metres from lines and arcs, so curved turns and straight
lanes share one representation; `RouteTable` stacks routes into one padded array so a traffic
step looks up every actor's pose with a single vectorised interpolation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ROUTE_DS = 0.25  # metres between samples: fine enough that linear interpolation is exact to mm
LATERAL_ACCEL = 2.5  # m/s², comfortable cornering; sets the speed limit of a curve
COMFORT_DECEL = 2.0  # m/s², how early a driver slows for a curve


@dataclass(frozen=True)
class Route:
    xy: np.ndarray  # (K, 2)
    yaw: np.ndarray  # (K,)

    @property
    def length(self) -> float:
        return (len(self.xy) - 1) * ROUTE_DS


def build_route(x: float, y: float, yaw: float, segments: list[tuple]) -> Route:
    """Integrate ("line", length) and ("arc", radius, angle) segments from a start pose.

    `angle` > 0 turns left (counter-clockwise, ISO 8855).
    """
    xs, ys, yaws = [x], [y], [yaw]
    runs = []  # (xs, ys, yaws) pieces before the last: lists of samples and straight-run arrays
    for seg in segments:
        if seg[0] == "line":
            n, turn_per_step = int(round(seg[1] / ROUTE_DS)), 0.0
        else:
            _, radius, angle = seg
            n = int(round(abs(angle) * radius / ROUTE_DS))
            turn_per_step = angle / max(n, 1)
        if n > 0 and turn_per_step == 0 and all(isinstance(a, (int, float)) for a in (x, y, yaw)):
            # A straight run (the long lanes) without a Python loop: every step adds the same
            # (chord cos(mid), chord sin(mid)) and leaves the heading at yaw + 0 (signed zeros
            # included), so `cumsum`, which adds in order like the loop, gives its sums exactly.
            mid = yaw + turn_per_step / 2
            x_run = np.full(n + 1, ROUTE_DS * np.cos(mid))
            y_run = np.full(n + 1, ROUTE_DS * np.sin(mid))
            x_run[0], y_run[0] = x, y
            x_run, y_run = x_run.cumsum()[1:], y_run.cumsum()[1:]
            x, y, yaw = x_run[-1], y_run[-1], yaw + turn_per_step
            runs += [(xs, ys, yaws), (x_run, y_run, np.full(n, yaw))]
            xs, ys, yaws = [], [], []
            continue
        for _ in range(n):
            mid = yaw + turn_per_step / 2  # chord of the arc step: exact for circles
            chord = (
                ROUTE_DS
                if turn_per_step == 0
                else 2 * abs(np.sin(turn_per_step / 2)) * abs(ROUTE_DS / turn_per_step)
            )
            x, y, yaw = x + chord * np.cos(mid), y + chord * np.sin(mid), yaw + turn_per_step
            xs.append(x), ys.append(y), yaws.append(yaw)
    if not runs:
        return Route(np.stack([xs, ys], 1), np.asarray(yaws))
    # with a straight run there are float64 samples, so the whole route is float64, as before
    runs.append((xs, ys, yaws))
    x_all, y_all, yaw = (np.concatenate([np.asarray(r[i], float) for r in runs]) for i in range(3))
    return Route(np.stack([x_all, y_all], 1), yaw)


def _unwrap(yaw: np.ndarray) -> np.ndarray:
    """`np.unwrap(yaw)`; when no step reaches ±π (every route here) its corrections are all +0.0,
    so it is yaw with +0.0 added after the first sample, without unwrap's other passes."""
    if yaw.dtype == np.float64 and yaw.ndim == 1 and len(yaw) > 1:
        if (np.abs(yaw[1:] - yaw[:-1]) < np.pi).all():  # np.diff, and unwrap's discont = π
            out = yaw.copy()
            out[1:] = yaw[1:] + 0.0
            return out
    return np.unwrap(yaw)


def speed_profile(route: Route, cruise: float) -> np.ndarray:
    """Highest comfortable speed at each sample: curvature limit, reached by braking gently."""
    return _speed_profile(_unwrap(route.yaw), cruise)


def _speed_profile(unwrapped_yaw: np.ndarray, cruise: float) -> np.ndarray:
    kappa = np.abs(np.gradient(unwrapped_yaw, ROUTE_DS))
    v = np.minimum(cruise, np.sqrt(LATERAL_ACCEL / np.maximum(kappa, 1e-6)))
    # Backward pass: v[k]² ≤ v[k+1]² + 2 b ds. The bound sqrt(v[k+1]² + 1) is above v[k+1] (v is at
    # most sqrt(2.5e6), far from where + 1 is lost), so it can only lower v[k] where v[k] > v[k+1]:
    # nothing changes after the last such sample, and before it only those samples need the bound
    # (computed there as before, on numpy scalars).
    drops = np.flatnonzero(v[:-1] > v[1:])
    if not len(drops):
        return v
    vl = v.tolist()
    nxt = vl[drops[-1] + 1]
    for k in range(drops[-1], -1, -1):
        cur = vl[k]
        if cur > nxt:
            bound = np.sqrt(v[k + 1] ** 2 + 2 * COMFORT_DECEL * ROUTE_DS)
            if bound < cur:  # min(v[k], bound)
                v[k] = bound
                cur = float(bound)
        nxt = cur
    return v


class RouteTable:
    """All routes of a scene, padded to one array for vectorised lookups."""

    def __init__(self, routes: list[Route], cruise: float = 40.0):
        k = max(len(r.xy) for r in routes)
        self.lengths = np.array([r.length for r in routes])
        self.table = np.zeros((len(routes), k, 4))  # x, y, yaw, curve speed limit
        for i, r in enumerate(routes):
            n = len(r.xy)
            yaw = _unwrap(r.yaw)  # once, for the table and the speed profile
            self.table[i, :n, :2], self.table[i, :n, 2] = r.xy, yaw
            self.table[i, :n, 3] = _speed_profile(yaw, cruise)
            self.table[i, n:] = self.table[i, n - 1]  # beyond the end: extrapolated below
        # No sample's x or y is -0.0, so no interpolated one is either (a sum is -0.0 only if both
        # terms are): adding a ±0 offset to one then leaves it as it is, and `interp` and the
        # traffic's lateral offset skip additions of all-zero offsets.
        xy = self.table[..., :2]
        self.no_negative_zero = not bool((np.signbit(xy) & (xy == 0)).any())
        # Samples k and k + 1 of every route as the columns of one (8, routes × (K - 1)) array:
        # one `take` per lookup gathers both ends of every actor's segment (a 3-D fancy index costs
        # several times more).
        # (filled column by column: transposing the (routes × (K - 1), 8) stack costs more)
        columns = self.table.transpose(2, 0, 1)
        pairs = np.empty((8, len(routes), k - 1))
        pairs[:4], pairs[4:] = columns[:, :, :-1], columns[:, :, 1:]
        self._pairs = pairs.reshape(8, -1)

    def lookup(
        self, route: np.ndarray, s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, yaw, curve speed limit) at arclength s on each route; straight on past the end."""
        return self.interp(*self.segments(np.asarray(route)), np.asarray(s))[:4]

    def segments(self, route: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What `interp` needs of the routes: each one's first column in the pair table, and its
        length (fixed per actor: the traffic computes them once)."""
        return route * (self.table.shape[1] - 1), self.lengths[route]

    def interp(
        self, first: np.ndarray, length: np.ndarray, s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`lookup` for `segments(route)`, plus the cos and sin of the yaw it returns: the traffic
        needs them again for the lateral offset and the leader search, so they are computed once.
        """
        sc = s.clip(0.0, length)  # what np.clip calls, without its dispatch
        f = sc / ROUTE_DS
        # f >= 0 (clipped), so truncation is floor
        i0 = np.minimum(f.astype(int), self.table.shape[1] - 2)
        w = f - i0
        ab = self._pairs.take(first + i0, axis=1)
        p = ab[:4] * (1 - w) + ab[4:] * w
        over = s - sc  # metres past either end
        yaw = p[2]
        cos, sin = np.cos(yaw), np.sin(yaw)
        if self.no_negative_zero and not np.count_nonzero(over):
            return p[0], p[1], yaw, p[3], cos, sin  # p + (±0 · cos) = p, see __init__
        x = p[0] + over * cos
        y = p[1] + over * sin
        return x, y, yaw, p[3], cos, sin

"""Shadow rays toward the sun, answered by binning instead of a BVH (docs/generator.md §4).

Every shadow ray of a frame points the same way, at the sun, so seen along that direction each ray
is a point, and a triangle can block only the rays whose points fall inside its own outline. The
rays are binned by their point on a plane facing the sun; each triangle then tests only the rays
in the bins under its outline, and only those that start below its top (a ray climbs toward the
sun, so nothing lower can block it). The test is the ray-triangle intersection itself
(Möller–Trumbore, float64) with the distance limits of a ray caster's occlusion query, so the
answer is the one a ray caster gives, but for rays that graze a triangle's edge or start right on
one, where rounding decides (about 1 in 10⁶; `tests/data/sim/test_sim_raster.py` holds it to
Open3D's).
"""

from __future__ import annotations

import math

import numba
import numpy as np

# Bins are squares of side BIN_M on the plane facing the sun (larger when the rays spread so far
# that there would be more than MAX_BINS); within a bin the rays are sorted along one axis, so a
# small triangle over a dense bin (the road in front of a camera) reads only the slab under it.
BIN_M = 1.4
MAX_BINS = 1 << 16
# Outlines are widened by this much before binning, so a ray's point on a bin edge is still tested
# (the test decides): float64 outlines, float32 rays.
EDGE_M = 1e-3


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _counting_sort_with_starts(order, key, n_keys):
    """`order` stably sorted by key[order] (keys in [0, n_keys)), and where each key starts."""
    start = np.zeros(n_keys + 1, np.int64)
    for r in order:
        start[key[r] + 1] += 1
    for k in range(n_keys):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    out = np.empty_like(order)
    for r in order:
        out[fill[key[r]]] = r
        fill[key[r]] += 1
    return out, start


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _counting_sort(order, key, n_keys):
    return _counting_sort_with_starts(order, key, n_keys)[0]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _bin(rays):
    """The rays binned by their point (s, t) on a plane facing the sun (rays[0]'s direction),
    each bin sorted by s: the plane's axes, the bins' layout, each bin's range in bin order and
    lowest start, the rays' order, and per ray in that order (s, t, x, y, z)."""
    n = rays.shape[0]
    dx, dy, dz = float(rays[0, 3]), float(rays[0, 4]), float(rays[0, 5])
    # two axes of the plane facing the sun: e1 ⟂ sun, horizontal when the sun is not overhead
    h = math.hypot(dx, dy)
    if h > 1e-9:
        p1x, p1y, p1z = -dy / h, dx / h, 0.0
    else:
        p1x, p1y, p1z = 1.0, 0.0, 0.0
    p2x, p2y, p2z = dy * p1z - dz * p1y, dz * p1x - dx * p1z, dx * p1y - dy * p1x
    s = np.empty(n)
    t = np.empty(n)
    s_lo = t_lo = np.inf
    s_hi = t_hi = -np.inf
    for i in range(n):
        ox, oy, oz = float(rays[i, 0]), float(rays[i, 1]), float(rays[i, 2])
        s[i] = ox * p1x + oy * p1y + oz * p1z
        t[i] = ox * p2x + oy * p2y + oz * p2z
        s_lo, s_hi = min(s_lo, s[i]), max(s_hi, s[i])
        t_lo, t_hi = min(t_lo, t[i]), max(t_hi, t[i])
    side = BIN_M
    while ((s_hi - s_lo) / side + 1) * ((t_hi - t_lo) / side + 1) > MAX_BINS:
        side *= 1.5
    n_s = int((s_hi - s_lo) / side) + 1
    n_t = int((t_hi - t_lo) / side) + 1
    # the rays sorted by bin, and within a bin by s: a radix sort, stable passes of counting sorts
    # on the low and high bytes of s quantised within its bin, then on the bin
    bin_of = np.empty(n, np.int64)
    key = np.empty(n, np.int64)
    bin_z = np.full(n_s * n_t, np.inf)
    for i in range(n):
        col = int((s[i] - s_lo) / side)
        bin_of[i] = col * n_t + int((t[i] - t_lo) / side)
        key[i] = min(65535, int((s[i] - s_lo - col * side) / side * 65536.0))
        bin_z[bin_of[i]] = min(bin_z[bin_of[i]], float(rays[i, 2]))
    order = np.arange(n)
    order = _counting_sort(order, key & 255, 256)
    order = _counting_sort(order, key >> 8, 256)
    order, start = _counting_sort_with_starts(order, bin_of, n_s * n_t)
    rows = np.empty((n, 5))
    for k in range(n):
        r = order[k]
        rows[k, 0], rows[k, 1] = s[r], t[r]
        rows[k, 2], rows[k, 3], rows[k, 4] = rays[r, 0], rays[r, 1], rays[r, 2]
    axes = np.array([p1x, p1y, p1z, p2x, p2y, p2z])
    layout = np.array([s_lo, t_lo, side])
    return axes, layout, n_s, n_t, start, bin_z, order, rows


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _first_at_least(rows, k0, k1, x):
    """The first k in [k0, k1) with rows[k, 0] ≥ x (rows sorted by column 0 there), else k1."""
    while k0 < k1:
        m = (k0 + k1) // 2
        if rows[m, 0] < x:
            k0 = m + 1
        else:
            k1 = m
    return k0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _block(vertices, triangles, d, max_dist, axes, layout, n_s, n_t, start, bin_z, rows, blocked):
    """Mark the rays (in bin order) that some triangle blocks within max_dist."""
    dx, dy, dz = d[0], d[1], d[2]
    p1x, p1y, p1z, p2x, p2y, p2z = axes[0], axes[1], axes[2], axes[3], axes[4], axes[5]
    s_lo, t_lo, side = layout[0], layout[1], layout[2]
    quantum = side / 65536.0
    climbs = dz > 0.0  # then a ray cannot meet a triangle whose top is below its start
    ps, pt = np.empty(3), np.empty(3)
    for tri in range(triangles.shape[0]):
        a, b, c = triangles[tri, 0], triangles[tri, 1], triangles[tri, 2]
        z_top = max(vertices[a, 2], vertices[b, 2], vertices[c, 2]) if climbs else np.inf
        for k, v in enumerate((a, b, c)):  # the outline on the plane facing the sun
            ps[k] = vertices[v, 0] * p1x + vertices[v, 1] * p1y + vertices[v, 2] * p1z
            pt[k] = vertices[v, 0] * p2x + vertices[v, 1] * p2y + vertices[v, 2] * p2z
        lo_s, hi_s = min(ps[0], ps[1], ps[2]) - EDGE_M, max(ps[0], ps[1], ps[2]) + EDGE_M
        i0 = max(0, int(math.floor((lo_s - s_lo) / side)))
        i1 = min(n_s - 1, int(math.floor((hi_s - s_lo) / side)))
        if i0 > i1:
            continue
        # Möller–Trumbore with one shared direction d: p = d × e2 and det = e1·p per triangle
        v0x, v0y, v0z = vertices[a, 0], vertices[a, 1], vertices[a, 2]
        e1x, e1y, e1z = vertices[b, 0] - v0x, vertices[b, 1] - v0y, vertices[b, 2] - v0z
        e2x, e2y, e2z = vertices[c, 0] - v0x, vertices[c, 1] - v0y, vertices[c, 2] - v0z
        px, py, pz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
        det = e1x * px + e1y * py + e1z * pz
        if det == 0.0:
            continue  # seen edge-on from the sun
        inv = 1.0 / det
        for i in range(i0, i1 + 1):
            # the bins of this column that the outline crosses: its t-extent over the column's
            # s-interval (at the interval's ends along the edges, and at corners inside it)
            c0 = max(s_lo + i * side, lo_s)
            c1 = min(s_lo + (i + 1) * side, hi_s)
            lo_t, hi_t = np.inf, -np.inf
            for k in range(3):
                sa, ta, sb, tb = ps[k], pt[k], ps[(k + 1) % 3], pt[(k + 1) % 3]
                if c0 <= sa <= c1:
                    lo_t, hi_t = min(lo_t, ta), max(hi_t, ta)
                if sa != sb:
                    for sc in (c0, c1):
                        f = (sc - sa) / (sb - sa)
                        if 0.0 <= f <= 1.0:
                            tc = ta + f * (tb - ta)
                            lo_t, hi_t = min(lo_t, tc), max(hi_t, tc)
            if lo_t > hi_t:
                continue
            lo_t, hi_t = lo_t - EDGE_M, hi_t + EDGE_M
            j0 = max(0, int(math.floor((lo_t - t_lo) / side)))
            j1 = min(n_t - 1, int(math.floor((hi_t - t_lo) / side)))
            for j in range(j0, j1 + 1):
                bb = i * n_t + j
                if start[bb] == start[bb + 1] or bin_z[bb] >= z_top:
                    continue
                # the bin is sorted by s to within a quantum (side / 65536): search and stop a
                # quantum wide of the outline, and check each ray's own s
                k = _first_at_least(rows, start[bb], start[bb + 1], lo_s - quantum)
                while k < start[bb + 1] and rows[k, 0] <= hi_s + quantum:
                    if (
                        blocked[k]
                        or rows[k, 4] >= z_top
                        or not lo_t <= rows[k, 1] <= hi_t
                        or not lo_s <= rows[k, 0] <= hi_s
                    ):
                        k += 1
                        continue
                    sx, sy, sz = rows[k, 2] - v0x, rows[k, 3] - v0y, rows[k, 4] - v0z
                    bu = (sx * px + sy * py + sz * pz) * inv
                    if 0.0 <= bu <= 1.0:
                        qx = sy * e1z - sz * e1y
                        qy = sz * e1x - sx * e1z
                        qz = sx * e1y - sy * e1x
                        bv = (dx * qx + dy * qy + dz * qz) * inv
                        if bv >= 0.0 and bu + bv <= 1.0:
                            dist = (e2x * qx + e2y * qy + e2z * qz) * inv
                            if 0.0 <= dist <= max_dist:
                                blocked[k] = True
                    k += 1


def occluded(
    vertices: np.ndarray, triangles: np.ndarray, rays: np.ndarray, max_dist: float
) -> np.ndarray:
    """Whether a triangle lies within max_dist along each ray, for (N, 6) float32 rays of one
    shared unit direction (origin, direction rows): the answer of a ray caster's occlusion test
    with tnear 0 and tfar max_dist. `vertices` (V, 3) float32, `triangles` (T, 3) int64."""
    out = np.zeros(len(rays), np.bool_)
    if len(rays) and not _occluded(vertices, triangles, rays, float(max_dist), out):
        raise ValueError("shadow rays must share one direction")
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _occluded(vertices, triangles, rays, max_dist, out):
    """`occluded` into out; False (and nothing done) if the rays do not share a direction."""
    for i in range(rays.shape[0]):
        for k in range(3, 6):
            if rays[i, k] != rays[0, k]:
                return False
    d = np.array([float(rays[0, 3]), float(rays[0, 4]), float(rays[0, 5])])
    axes, layout, n_s, n_t, start, bin_z, order, rows = _bin(rays)
    blocked = np.zeros(rays.shape[0], np.bool_)
    _block(vertices, triangles, d, max_dist, axes, layout, n_s, n_t, start, bin_z, rows, blocked)
    for k in range(rays.shape[0]):
        out[order[k]] = blocked[k]
    return True

"""Rays from one point, found by rasterising the frame's triangles (docs/generator.md §4).

Every ray of a camera, and of a LiDAR, starts at one point. So instead of sending each ray through
a BVH, each triangle is projected onto an image plane and only the rays under its projection are
tested. The test is the ray-triangle intersection itself (Möller–Trumbore, float64) on the very
rays a ray caster would be given, so each ray gets the nearest triangle it hits and the distance
along it, as a ray cast does; only which of two triangles a ray grazing their shared edge gets can
differ (`tests/data/sim/test_sim_raster.py` holds it to Open3D's cast).

A `RayGrid` says where each ray meets the image plane of its view: rays form columns at image
abscissa u[q] (ascending), and the ray of row r in column q meets it at ordinate w[r]·c[q]
(w ascending, c > 0). A pinhole camera is the case c = 1, u and w the pixel centres. A spinning
LiDAR is four such views, each a 90° sector of azimuths seen through a plane facing its middle:
an azimuth is a column, a channel's elevation a row. Pixel work is compiled with numba.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

# Hits nearer than this to the view's centre are not found: the clip plane that keeps projection
# finite. No sensor has geometry within a millimetre of its centre.
NEAR_M = 1e-3
# A triangle's projected outline is computed in float64 from the pose while the rays are float32,
# so the rays just outside it are tested too (the test decides): those within BAND image units
# (about a twentieth of the spacing of rays) in either direction.
BAND = 0.05
LIDAR_SECTORS = 4  # 90° views of a spinning LiDAR (any number from 3 up serves; 4 measured fastest)


@dataclass(frozen=True)
class RayGrid:
    """Where a view's rays meet its image plane (see the module docstring). Image coordinates
    of a view-frame point (x, y, z), z forward: (fx·x/z + cx, fy·y/z + cy)."""

    u: np.ndarray  # (Q,) float64, ascending: each column's abscissa
    c: np.ndarray  # (Q,) float64 > 0: each column's scale of w
    w: np.ndarray  # (R,) float64, ascending
    # (Q, R) int64: index of the ray at column q, row r in the sensor's rays (column-major, as
    # the rasteriser walks a column's rows)
    ray_at: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    rotation: np.ndarray  # (3, 3) view frame → sensor frame

    def __post_init__(self) -> None:
        object.__setattr__(self, "u_index", Index.of(self.u))
        object.__setattr__(self, "w_index", Index.of(self.w))
        ends = (self.w[0] * self.c, self.w[-1] * self.c)  # v is linear in w at each column
        bounds = (float(min(e.min() for e in ends)), float(max(e.max() for e in ends)))
        object.__setattr__(self, "v_bounds", bounds)  # the range of ordinates its rays take


@dataclass(frozen=True)
class Index:
    """A lookup table for np.searchsorted(a, x) on an ascending array: `first[b]` is the first
    index whose value is at least the start of bin b (bins of half the smallest step of `a`,
    from `lo`), so from there at most one step is left to walk."""

    first: np.ndarray  # (B,) int64
    lo: float
    inv_width: float

    @staticmethod
    def of(a: np.ndarray) -> Index:
        width = (np.diff(a).min() if len(a) > 1 else 1.0) / 2
        lo = float(a[0] - width)
        edges = lo + width * np.arange(int(np.ceil((a[-1] - lo) / width)) + 2)
        return Index(np.searchsorted(a, edges).astype(np.int64), lo, 1.0 / width)


def camera_grid(intrinsics) -> RayGrid:
    """A pinhole camera's pixels (row-major, centres at (q + 0.5, r + 0.5) in the optical
    frame), as a grid whose columns are the image rows, so the innermost loop walks along an
    image row, through consecutive rays in memory: its view frame is the optical frame with x and
    y swapped."""
    w, h = int(intrinsics.width), int(intrinsics.height)
    return RayGrid(
        np.arange(h) + 0.5,
        np.ones(h),
        np.arange(w) + 0.5,
        np.arange(w * h, dtype=np.int64).reshape(h, w),  # column (image row) q, row r: q·w + r
        float(intrinsics.fy),
        float(intrinsics.fx),
        float(intrinsics.cy),
        float(intrinsics.cx),
        np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
    )


def lidar_grids(elevations_rad: np.ndarray, azimuths_rad: np.ndarray) -> list[RayGrid]:
    """A spinning LiDAR (rays channel-major: channel × azimuth, x forward, z up) as four views,
    each the azimuths within 45° of 0°, 90°, 180° or 270° seen through a plane facing that way.
    Image units are about one azimuth step at a sector's middle."""
    n_az = len(azimuths_rad)
    f = n_az / (2 * np.pi)
    tan_el = np.tan(elevations_rad)
    if np.any(np.diff(-tan_el) <= 0):
        raise ValueError("LiDAR channels must run from the top down")
    grids = []
    width = 2 * np.pi / LIDAR_SECTORS
    sector = np.round(azimuths_rad / width).astype(np.int64) % LIDAR_SECTORS  # each azimuth once
    for k in range(LIDAR_SECTORS):
        mid = k * width
        off = np.angle(np.exp(1j * (azimuths_rad - mid)))  # in (−π, π]
        cols = np.flatnonzero(sector == k)
        # view frame: x right, y down, z toward the sector's middle, in sensor axes
        forward = np.array([np.cos(mid), np.sin(mid), 0.0])
        right = np.array([np.sin(mid), -np.cos(mid), 0.0])
        rotation = np.stack([right, [0.0, 0.0, -1.0], forward], 1)
        u = -f * np.tan(off[cols])  # x/z of a ray of azimuth offset δ is −tan δ
        order = np.argsort(u, kind="stable")
        cols, u = cols[order], u[order]
        grids.append(
            RayGrid(
                u,
                f / np.cos(off[cols]),  # y/z of a ray is −tan(el)/cos δ
                -tan_el,
                (cols[:, None] + n_az * np.arange(len(tan_el))[None, :]).astype(np.int64),
                f,
                f,
                0.0,
                0.0,
                rotation,
            )
        )
    return grids


@dataclass(frozen=True)
class Chunks:
    """The meshes as chunks a view can skip whole: chunk k is vertices[k]:vertices[k+1] and
    triangles[k]:triangles[k+1], whose corners are among its own vertices, all within the sphere
    spheres[k] = (x, y, z, radius) of the frame."""

    vertices: np.ndarray  # (K + 1,) int64
    triangles: np.ndarray  # (K + 1,) int64
    spheres: np.ndarray  # (K, 4) float64


def split_by_place(vertices: np.ndarray, triangles: np.ndarray, cell_m: float):
    """A static mesh cut into chunks a view can cull: the triangles grouped by the square of side
    cell_m their centroid lies in, those longer than a cell in a chunk of their own, each chunk
    given its own copy of the vertices it uses. Returns (order of the triangles, the new
    vertices, the new triangles, chunk boundaries in each, spheres)."""
    corners = vertices[triangles].astype(np.float64)  # (T, 3, 3)
    centroid = corners.mean(1)
    extent = (corners.max(1) - corners.min(1))[:, :2].max(1)
    cell = np.floor(centroid[:, :2] / cell_m).astype(np.int64)
    key = np.where(
        extent > cell_m,
        -1,
        (cell[:, 0] - cell[:, 0].min()) * (1 << 20) + cell[:, 1] - cell[:, 1].min(),
    )
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.r_[True, key[order][1:] != key[order][:-1], True])
    new_vertices, new_triangles, v_bounds, spheres = [], [], [0], []
    for a, b in zip(bounds[:-1], bounds[1:]):
        used, local = np.unique(triangles[order[a:b]], return_inverse=True)
        v = vertices[used]
        new_vertices.append(v)
        new_triangles.append(local.reshape(-1, 3) + v_bounds[-1])
        v_bounds.append(v_bounds[-1] + len(used))
        spheres.append(bounding_sphere(v))
    return (
        order,
        np.concatenate(new_vertices),
        np.concatenate(new_triangles).astype(triangles.dtype),
        np.array(v_bounds),
        bounds,
        np.array(spheres),
    )


def bounding_sphere(vertices: np.ndarray) -> tuple[float, float, float, float]:
    """A sphere around the points: centred on their bounding box, radius a hair over the farthest
    (float32 points)."""
    v = vertices.astype(np.float64)
    centre = (v.min(0) + v.max(0)) / 2
    radius = np.linalg.norm(v - centre, axis=1).max() * (1 + 1e-6) + 1e-3
    return (*centre, radius)


def whole(n_vertices: int, n_triangles: int) -> Chunks:
    """All the meshes as one chunk, never culled."""
    return Chunks(
        np.array([0, n_vertices]), np.array([0, n_triangles]), np.array([[0.0, 0.0, 0.0, np.inf]])
    )


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _clip_and_project(cam, image, a, b, c, fx, fy, cx, cy, pu, pv):
    """The triangle (view-frame vertices a, b, c; `image` holds the projections of those with
    z ≥ NEAR_M) clipped to z ≥ NEAR_M and projected: its convex outline (≤ 4 image points) in
    pu, pv; returns the number of points."""
    if cam[a, 2] >= NEAR_M and cam[b, 2] >= NEAR_M and cam[c, 2] >= NEAR_M:
        for k, i in enumerate((a, b, c)):  # wholly in front: the corners, projected already
            pu[k], pv[k] = image[i, 0], image[i, 1]
        return 3
    corners = (a, b, c)
    n = 0
    for e in range(3):
        i, j = corners[e], corners[(e + 1) % 3]
        zi, zj = cam[i, 2], cam[j, 2]
        if zi >= NEAR_M:
            pu[n] = fx * cam[i, 0] / zi + cx
            pv[n] = fy * cam[i, 1] / zi + cy
            n += 1
        if (zi >= NEAR_M) != (zj >= NEAR_M):
            s = (NEAR_M - zi) / (zj - zi)
            pu[n] = fx * (cam[i, 0] + s * (cam[j, 0] - cam[i, 0])) / NEAR_M + cx
            pv[n] = fy * (cam[i, 1] + s * (cam[j, 1] - cam[i, 1])) / NEAR_M + cy
            n += 1
    return n


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _edges(pu, pv, n, e_u, e_v, e_du, e_slope):
    """The outline's edges, each from its left end: (u, v) there, its width in u and dv/du (a
    vertical edge has width 0 and keeps its height in the slope's place)."""
    for k in range(n):
        u0, v0, u1, v1 = pu[k], pv[k], pu[(k + 1) % n], pv[(k + 1) % n]
        if u1 < u0:
            u0, v0, u1, v1 = u1, v1, u0, v0
        e_u[k], e_v[k], e_du[k] = u0, v0, u1 - u0
        e_slope[k] = (v1 - v0) / (u1 - u0) if u1 > u0 else v1 - v0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _span(n, e_u, e_v, e_du, e_slope, uc):
    """(v_min, v_max) where the vertical line u = uc crosses the outline; v_min > v_max when it
    misses."""
    lo, hi = np.inf, -np.inf
    for k in range(n):
        du = uc - e_u[k]
        if du < 0.0 or du > e_du[k]:
            continue
        if e_du[k] == 0.0:  # a vertical edge on the line: both its ends
            v_a, v_b = e_v[k], e_v[k] + e_slope[k]
            lo, hi = min(lo, v_a, v_b), max(hi, v_a, v_b)
        else:
            v = e_v[k] + du * e_slope[k]
            lo, hi = min(lo, v), max(hi, v)
    return lo, hi


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _lower_bound(a, x, first, lo, inv_width):
    """np.searchsorted(a, x) through the table of `Index`."""
    g = (x - lo) * inv_width
    if not g >= 0.0:
        return 0
    if g >= len(first):
        return len(a)
    i = first[int(g)]
    while i < len(a) and a[i] < x:
        i += 1
    return i


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _cast_grid(
    vertices,
    triangles,
    chunk_v,
    chunk_t,
    spheres,
    origin,
    rotation,
    fx,
    fy,
    cx,
    cy,
    u,
    u_first,
    u_lo,
    u_inv,
    c,
    w,
    w_first,
    w_lo,
    w_inv,
    ray_at,
    v_min,
    v_max,
    dirs,
    t_out,
    prim_out,
):
    """Nearest hit of every ray of the grid into t_out, prim_out (indexed by ray_at), where it
    is nearer than what they hold. rotation: view frame → world. The meshes come in chunks:
    chunk k is vertices chunk_v[k]:chunk_v[k+1] and triangles chunk_t[k]:chunk_t[k+1] (which use
    only its own vertices), inside the sphere spheres[k] = (centre, radius)."""
    n_v = vertices.shape[0]
    n_q = len(u)
    cam = np.empty((n_v, 3))
    image = np.empty((n_v, 2))
    outside = np.empty(n_v, np.int64)
    u_min, u_max = u[0] - 2.0 * BAND, u[n_q - 1] + 2.0 * BAND
    v_lo_b, v_hi_b = v_min - 2.0 * BAND, v_max + 2.0 * BAND
    pu, pv = np.empty(4), np.empty(4)
    e_u, e_v, e_du, e_slope = np.empty(4), np.empty(4), np.empty(4), np.empty(4)
    # the view's bounding planes as unit normals pointing inward (left, right, top, bottom)
    planes = np.array(
        [
            [fx, 0.0, cx - u_min],
            [-fx, 0.0, u_max - cx],
            [0.0, fy, cy - v_lo_b],
            [0.0, -fy, v_hi_b - cy],
        ]
    )
    for k in range(4):
        planes[k] /= math.sqrt(planes[k, 0] ** 2 + planes[k, 1] ** 2 + planes[k, 2] ** 2)
    for ch in range(len(chunk_v) - 1):
        # a chunk (a vehicle, the static world) whose bounding sphere lies beyond one of the
        # view's planes is out of view: none of its vertices or triangles is looked at
        radius = spheres[ch, 3]
        centre = np.empty(3)
        for k in range(3):
            centre[k] = (
                rotation[0, k] * (spheres[ch, 0] - origin[0])
                + rotation[1, k] * (spheres[ch, 1] - origin[1])
                + rotation[2, k] * (spheres[ch, 2] - origin[2])
            )
        seen = centre[2] + radius >= NEAR_M
        for k in range(4):
            if (
                planes[k, 0] * centre[0] + planes[k, 1] * centre[1] + planes[k, 2] * centre[2]
                < -radius
            ):
                seen = False
        if not seen:
            continue
        for i in range(chunk_v[ch], chunk_v[ch + 1]):  # view frame: rotationᵀ (v − origin)
            dx = vertices[i, 0] - origin[0]
            dy = vertices[i, 1] - origin[1]
            dz = vertices[i, 2] - origin[2]
            for k in range(3):
                cam[i, k] = rotation[0, k] * dx + rotation[1, k] * dy + rotation[2, k] * dz
            x, y, z = cam[i, 0], cam[i, 1], cam[i, 2]
            # which of the view's five bounding half-spaces (near; the widened image's left, right,
            # top and bottom, planes through the view's centre) the vertex lies outside of
            outside[i] = (
                (z < NEAR_M)
                | ((fx * x + (cx - u_min) * z < 0.0) << 1)
                | ((fx * x + (cx - u_max) * z > 0.0) << 2)
                | ((fy * y + (cy - v_lo_b) * z < 0.0) << 3)
                | ((fy * y + (cy - v_hi_b) * z > 0.0) << 4)
            )
            if z >= NEAR_M:
                inv_z = 1.0 / z
                image[i, 0], image[i, 1] = fx * x * inv_z + cx, fy * y * inv_z + cy
        for tri in range(chunk_t[ch], chunk_t[ch + 1]):
            a, b, cc = triangles[tri, 0], triangles[tri, 1], triangles[tri, 2]
            if outside[a] & outside[b] & outside[cc]:
                continue  # all three corners beyond one bounding plane: the triangle is out of view
            n = _clip_and_project(cam, image, a, b, cc, fx, fy, cx, cy, pu, pv)
            tu_lo, tu_hi = pu[0], pu[0]
            for k in range(1, n):
                tu_lo, tu_hi = min(tu_lo, pu[k]), max(tu_hi, pu[k])
            # the columns within BAND of the outline
            q0 = _lower_bound(u, tu_lo - BAND, u_first, u_lo, u_inv)
            q1 = _lower_bound(u, tu_hi + BAND, u_first, u_lo, u_inv) - 1
            if q0 > q1:
                continue
            # a triangle over one or two columns: its rows from the outline's extent, without
            # tracing its edges (most of what a LiDAR sees at its resolution)
            narrow = q1 - q0 < 2
            if narrow:
                tv_lo, tv_hi = pv[0], pv[0]
                for k in range(1, n):
                    tv_lo, tv_hi = min(tv_lo, pv[k]), max(tv_hi, pv[k])
            else:
                _edges(pu, pv, n, e_u, e_v, e_du, e_slope)
            # Möller–Trumbore with one shared origin: everything but the ray direction d is per
            # triangle. det = −d·(e1 × e2), u = d·(e2 × s), v = d·(s × e1), t = e2·(s × e1) / det.
            v0x, v0y, v0z = float(vertices[a, 0]), float(vertices[a, 1]), float(vertices[a, 2])
            e1x, e1y, e1z = vertices[b, 0] - v0x, vertices[b, 1] - v0y, vertices[b, 2] - v0z
            e2x, e2y, e2z = vertices[cc, 0] - v0x, vertices[cc, 1] - v0y, vertices[cc, 2] - v0z
            sx, sy, sz = origin[0] - v0x, origin[1] - v0y, origin[2] - v0z
            nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
            ax, ay, az = e2y * sz - e2z * sy, e2z * sx - e2x * sz, e2x * sy - e2y * sx
            bx, by, bz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
            t_num = e2x * bx + e2y * by + e2z * bz
            for q in range(q0, q1 + 1):
                # the rows this column can hit: where the outline crosses the column's line (taken
                # within the outline's extent, for the columns within BAND of it), ± BAND
                if narrow:
                    lo, hi = tv_lo, tv_hi
                else:
                    lo, hi = _span(n, e_u, e_v, e_du, e_slope, min(max(u[q], tu_lo), tu_hi))
                if lo > hi:
                    continue
                r0 = _lower_bound(w, (lo - BAND) / c[q], w_first, w_lo, w_inv)
                r1 = _lower_bound(w, (hi + BAND) / c[q], w_first, w_lo, w_inv) - 1
                for r in range(r0, r1 + 1):
                    ray = ray_at[q, r]
                    dx, dy, dz = float(dirs[ray, 0]), float(dirs[ray, 1]), float(dirs[ray, 2])
                    # det, u, v, t as above with det's sign folded in: no division until a hit
                    det = -(dx * nx + dy * ny + dz * nz)
                    sign = 1.0 if det > 0.0 else -1.0
                    det *= sign
                    bu = (dx * ax + dy * ay + dz * az) * sign
                    if bu < 0.0 or bu > det or det == 0.0:
                        continue
                    bv = (dx * bx + dy * by + dz * bz) * sign
                    if bv < 0.0 or bu + bv > det:
                        continue
                    t = t_num * sign / det
                    if t > 0.0 and t < t_out[ray]:
                        t_out[ray] = t
                        prim_out[ray] = tri


def cast(
    vertices: np.ndarray,
    triangles: np.ndarray,
    chunks: Chunks,
    origin: np.ndarray,
    rotation: np.ndarray,
    grids: list[RayGrid],
    dirs: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(t_hit float32, inf on a miss; primitive id int64, −1 on a miss) per ray of a sensor.

    `vertices` (V, 3) float32 and `triangles` (T, 3) int64 are the frame's posed meshes, in
    `chunks` that the views cull whole; `origin` is the sensor's centre and `rotation` its
    sensor-to-world rotation; `grids` are its views (`camera_grid`, `lidar_grids`), which
    together hold every ray once; `dirs` (N, 3) are the rays' unit directions in the world
    frame, the rays a ray caster would be given."""
    t = np.full(len(dirs), np.inf)
    prim = np.full(len(dirs), -1, np.int64)
    origin = np.asarray(origin, np.float64)
    rotation = np.asarray(rotation, np.float64)
    for g in grids:
        v_min, v_max = g.v_bounds
        _cast_grid(
            vertices,
            triangles,
            chunks.vertices,
            chunks.triangles,
            chunks.spheres,
            origin,
            rotation @ g.rotation,
            g.fx,
            g.fy,
            g.cx,
            g.cy,
            g.u,
            g.u_index.first,
            g.u_index.lo,
            g.u_index.inv_width,
            g.c,
            g.w,
            g.w_index.first,
            g.w_index.lo,
            g.w_index.inv_width,
            g.ray_at,
            v_min,
            v_max,
            dirs,
            t,
            prim,
        )
    return t.astype(np.float32), prim

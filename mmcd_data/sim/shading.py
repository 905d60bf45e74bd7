"""Camera shading: sky gradient, Lambert sun light with a shadow ray, ambient sky light, haze.

Per hit pixel: albedo of the triangle (with procedural detail by surface class: asphalt grain,
paving seams, facade windows), lit by ambient + sun·cos(normal, sun) where a shadow ray toward
the sun is free, lamps emissive, glass reflecting the sky; distance fades toward the horizon
colour; the tone curve and sensor noise are applied last (docs/generator.md §4: shaded by
surface class, normal and distance). The per-pixel work is compiled (numba): one pass finds the
shadow rays, one colours each pixel, tones it and adds its noise.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from mmcd_data.sim.meshes import SURFACE
from mmcd_data.sim.sensors import FrameGeometry, ray_buffer

HAZE_M = 450.0  # distance at which 63 % of a surface's colour is replaced by haze
SHADOW_RANGE_M = 150.0  # beyond this, haze hides shadows: no shadow ray is cast
WINDOW = (0.16, 0.20, 0.26)  # facade window glass, RGB
SHADOW_RAY_M = 120.0  # the tallest building (28 m) at the lowest sun (22°) casts ≈70 m


@dataclass(frozen=True)
class Lighting:
    sun: np.ndarray  # unit vector toward the sun (world)
    sun_intensity: float
    ambient: float
    zenith: np.ndarray  # sky colour straight up
    horizon: np.ndarray  # sky colour at the horizon, also the haze colour


def random_lighting(rng: np.random.Generator) -> Lighting:
    az, el = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(22, 68))
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    warmth = 1.0 - (el - np.deg2rad(22)) / np.deg2rad(46)  # low sun: warmer light, paler sky
    zenith = np.array([0.30, 0.50, 0.85]) + rng.uniform(-0.05, 0.05, 3)
    horizon = np.array([0.80, 0.85, 0.92]) + warmth * np.array([0.08, 0.02, -0.06])
    return Lighting(
        sun,
        rng.uniform(0.75, 1.05),
        rng.uniform(0.30, 0.42),
        np.clip(zenith, 0, 1),
        np.clip(horizon, 0, 1),
    )


# Surface classes the shading treats apart, as plain ints for the compiled kernels.
_ROAD, _GROUND, _SIDEWALK = SURFACE["road"], SURFACE["ground"], SURFACE["sidewalk"]
_BUILDING, _GLASS = SURFACE["building"], SURFACE["glass"]
_GAMMA = (np.linspace(0, 1, 256) ** (1 / 1.15) * 255).round().astype(np.uint8)  # mild tone curve

# Sensor noise: standard normal values by inverse CDF at the midpoints of 65 536 equal-probability
# bins, drawn by a 16-bit uniform index. Four times cheaper than numpy's normal sampler for an
# image's 113 000 values; the difference from an exact normal (bins 1/65 536 of probability wide,
# tails beyond 4.3 σ folded to ±4.3 σ) is far below the one level to which each pixel is rounded.
NORMAL_LEVELS = 1 << 16
_normal_table: np.ndarray | None = None


def normal_table() -> np.ndarray:
    """(65 536,) float32 standard normal quantiles at (k + ½) / 65 536, ascending."""
    global _normal_table
    if _normal_table is None:
        inv_cdf = statistics.NormalDist().inv_cdf
        p = (np.arange(NORMAL_LEVELS) + 0.5) / NORMAL_LEVELS
        _normal_table = np.array([inv_cdf(x) for x in p], np.float32)
    return _normal_table


@dataclass(frozen=True)
class Noise:
    """Sensor noise for a batch of pixels: a 16-bit draw per pixel and channel into
    `normal_table`, times σ (8-bit levels)."""

    draws: np.ndarray  # (N, 3) uint16
    sigma: float

    @staticmethod
    def draw(n: int, sigma: float, rng: np.random.Generator) -> Noise:
        return Noise(rng.integers(0, NORMAL_LEVELS, (n, 3), dtype=np.uint16), sigma)


TILE = 4096  # pixels coloured at a time before they are toned: a tile stays in the cache
_INLINE = {"cache": True, "nogil": True, "error_model": "numpy", "inline": "always"}
_KERNEL = {"cache": True, "nogil": True, "error_model": "numpy"}


@numba.njit(**_INLINE)
def _sky(dx, dy, dz, zenith, horizon, sun):
    """Sky colour seen along unit direction d: a horizon-to-zenith gradient and the sun's halo
    (cos^64 of the angle to the sun)."""
    up = math.sqrt(min(max(dz, 0.0), 1.0))
    glow = min(max(dx * sun[0] + dy * sun[1] + dz * sun[2], 0.0), 1.0)
    for _ in range(6):  # glow**64 by squaring
        glow = glow * glow
    r = min(max(horizon[0] + (zenith[0] - horizon[0]) * up + glow * 0.6, 0.0), 1.0)
    g = min(max(horizon[1] + (zenith[1] - horizon[1]) * up + glow * 0.6, 0.0), 1.0)
    b = min(max(horizon[2] + (zenith[2] - horizon[2]) * up + glow * 0.6, 0.0), 1.0)
    return r, g, b


@numba.njit(**_INLINE)
def _grain(a, b):
    """Deterministic value noise in [-1, 1] on integer lattice points (an integer hash)."""
    h = (np.int64(a) * 73856093) ^ (np.int64(b) * 19349663)
    return (h & 1023) / 511.5 - 1.0


@numba.njit(**_INLINE)
def _wrap(x, period):
    """x modulo period, in [0, period]: x − period·⌊x / period⌋ (compiled `%` on floats costs a
    library call per pixel)."""
    return x - period * math.floor(x / period)


@numba.njit(**_INLINE)
def _hit(rays, t, face_normals, i, p):
    """Ray i's hit on triangle p: the point, and the face's normal turned toward the viewer."""
    dx, dy, dz = rays[i, 3], rays[i, 4], rays[i, 5]
    nx, ny, nz = face_normals[p, 0], face_normals[p, 1], face_normals[p, 2]
    if nx * dx + ny * dy + nz * dz > 0.0:
        nx, ny, nz = -nx, -ny, -nz
    x = rays[i, 0] + dx * t[i]
    y = rays[i, 1] + dy * t[i]
    z = rays[i, 2] + dz * t[i]
    return x, y, z, nx, ny, nz


@numba.njit(**_INLINE)
def _unpack(packed):
    """The lighting as tuples of floats (sun, zenith, horizon, sun intensity, ambient), packed
    as one array of 11 for the kernels' arguments: tuples, not slices, in the per-pixel code."""
    p = packed
    return (p[0], p[1], p[2]), (p[3], p[4], p[5]), (p[6], p[7], p[8]), p[9], p[10]


@numba.njit(**_KERNEL)
def _sun_rays(rays, t, prim, face_normals, sun, out, lit):
    """A shadow ray toward the sun from each sunlit hit within SHADOW_RANGE_M, nudged 3 cm off
    the surface, into out; lit[k] is the ray shadow ray k belongs to. Returns their number."""
    m = 0
    for i in range(len(prim)):
        p = prim[i]
        if p < 0 or t[i] >= SHADOW_RANGE_M:
            continue
        x, y, z, nx, ny, nz = _hit(rays, t, face_normals, i, p)
        if nx * sun[0] + ny * sun[1] + nz * sun[2] > 0.0:
            out[m, 0], out[m, 1], out[m, 2] = x + nx * 0.03, y + ny * 0.03, z + nz * 0.03
            out[m, 3], out[m, 4], out[m, 5] = sun[0], sun[1], sun[2]
            lit[m] = i
            m += 1
    return m


@numba.njit(**_KERNEL)
def _colour_rows(
    rays, t, prim, face_normals, surface, albedo, emissive, in_shadow, packed, i0, i1, out
):
    """The colour of rays i0:i1 into out[0:i1 - i0]: the sky where a ray misses; else the albedo
    with procedural detail by surface class (asphalt grain, ground patches, paving seams, facade
    windows), lit by ambient sky light (more on upward faces) plus the sun where its shadow ray
    is free, glass reflecting the sky, lamps emissive; distance fades toward the horizon colour
    (haze)."""
    sun, zenith, horizon, sun_intensity, ambient = _unpack(packed)
    for i in range(i0, i1):
        o = i - i0
        dx, dy, dz = rays[i, 3], rays[i, 4], rays[i, 5]
        p = prim[i]
        if p < 0:
            out[o, 0], out[o, 1], out[o, 2] = _sky(dx, dy, dz, zenith, horizon, sun)
            continue
        x, y, z, nx, ny, nz = _hit(rays, t, face_normals, i, p)
        s = surface[p]
        gain = 1.0
        if s == _ROAD:
            gain += 0.05 * _grain(math.floor(x * 4), math.floor(y * 4))
        elif s == _GROUND:
            gain += 0.12 * _grain(math.floor(x / 2), math.floor(y / 2))
        elif s == _SIDEWALK and (_wrap(x, 1.5) < 0.06 or _wrap(y, 1.5) < 0.06):
            gain = 0.78
        r, g, b = albedo[p, 0] * gain, albedo[p, 1] * gain, albedo[p, 2] * gain
        glazed = s == _GLASS
        if s == _BUILDING and abs(nz) < 0.5:  # a facade: windows above the ground floor
            u = x if abs(ny) > abs(nx) else y
            zf, uf = _wrap(z, 3.3), _wrap(u, 3.2)
            if 0.8 < uf < 2.4 and 1.0 < zf < 2.6 and z > 2.0:
                r, g, b = WINDOW
                glazed = True
        if emissive[p]:
            r, g, b = r * 1.05, g * 1.05, b * 1.05
        else:
            cos_sun = min(max(nx * sun[0] + ny * sun[1] + nz * sun[2], 0.0), 1.0)
            sun_term = 0.0 if in_shadow[i] else sun_intensity * cos_sun
            light = ambient * (0.75 + 0.25 * min(max(nz, 0.0), 1.0)) + sun_term
            r, g, b = r * light, g * light, b * light
            if glazed:
                dn = 2.0 * (dx * nx + dy * ny + dz * nz)
                sr, sg, sb = _sky(dx - dn * nx, dy - dn * ny, dz - dn * nz, zenith, horizon, sun)
                r, g, b = r + 0.35 * sr, g + 0.35 * sg, b + 0.35 * sb
        fog = 1.0 - math.exp(-t[i] / HAZE_M)
        out[o, 0] = r * (1.0 - fog) + horizon[0] * fog
        out[o, 1] = g * (1.0 - fog) + horizon[1] * fog
        out[o, 2] = b * (1.0 - fog) + horizon[2] * fog


@numba.njit(**_KERNEL)
def _image_pass(
    rays,
    t,
    prim,
    face_normals,
    surface,
    albedo,
    emissive,
    in_shadow,
    packed,
    draws,
    normal,
    sigma,
    gamma,
    bgr,
):
    """`_colour_rows` a tile at a time, then the sensor, per pixel and channel in float32:
    level = clip(colour·255 + 0.5, 0, 255) truncated to 8 bits, through the tone curve,
    + normal[draw]·σ + 0.5, clipped and truncated again; written BGR, the order OpenCV
    encodes."""
    zero, top, half = np.float32(0.0), np.float32(255.0), np.float32(0.5)
    tile = np.empty((TILE, 3), np.float32)
    for i0 in range(0, len(prim), TILE):
        i1 = min(i0 + TILE, len(prim))
        _colour_rows(
            rays, t, prim, face_normals, surface, albedo, emissive, in_shadow, packed, i0, i1, tile
        )
        for i in range(i0, i1):
            for k in range(3):
                level = min(max(tile[i - i0, k] * top + half, zero), top)
                toned = np.float32(gamma[np.uint8(level)])
                grain = normal[draws[i, k]] * sigma
                bgr[i, 2 - k] = np.uint8(min(max(grain + toned + half, zero), top))


def shade(
    geometry: FrameGeometry,
    origins: np.ndarray,
    directions: np.ndarray,
    t: np.ndarray,
    prim: np.ndarray,
    light: Lighting,
) -> np.ndarray:
    """Linear-ish RGB in [0, 1] (the sun may push it past 1) for every camera ray (origins and
    directions taken as float32, the precision rays are cast at)."""
    return shade_rays(geometry, ray_buffer(origins, directions), t, prim, light)


def shade_rays(
    geometry: FrameGeometry,
    rays: np.ndarray,
    t: np.ndarray,
    prim: np.ndarray,
    light: Lighting,
    noise: Noise | None = None,
) -> np.ndarray:
    """`shade` for rays packed as (N, 6) float32 origin, direction rows, as they were cast; with
    `noise`, the sensor's 8-bit image instead: (N, 3) uint8 BGR, toned and noisy.

    Compiled passes around one batch of shadow rays: the first finds every sunlit hit's shadow
    ray, the second colours each ray with the answer."""
    n = len(prim)
    t = np.ascontiguousarray(t, np.float32)
    prim = np.ascontiguousarray(prim, np.int64)
    sun = light.sun.astype(np.float64)
    sun_rays = np.empty((n, 6), np.float32)
    lit = np.empty(n, np.int64)
    m = _sun_rays(rays, t, prim, geometry.face_normals, sun, sun_rays, lit)
    in_shadow = np.zeros(n, np.bool_)
    in_shadow[lit[:m]] = geometry.occluded_parallel(sun_rays[:m], SHADOW_RAY_M)
    scene = (rays, t, prim, geometry.face_normals, geometry.surface, geometry.albedo)
    packed = np.r_[sun, light.zenith, light.horizon, light.sun_intensity, light.ambient]
    if noise is None:
        colour = np.empty((n, 3), np.float32)
        _colour_rows(*scene, geometry.emissive, in_shadow, packed, 0, n, colour)
        return colour
    bgr = np.empty((n, 3), np.uint8)
    _image_pass(
        *scene,
        geometry.emissive,
        in_shadow,
        packed,
        noise.draws,
        normal_table(),
        np.float32(noise.sigma),
        _GAMMA,
        bgr,
    )
    return bgr


def encode_jpeg(bgr: np.ndarray, quality: int) -> bytes:
    """An (H, W, 3) uint8 BGR image as JPEG at a fixed quality."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()

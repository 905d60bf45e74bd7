"""Camera shading: sky gradient, Lambert sun light with a shadow ray, ambient sky light, haze.

Per hit pixel: albedo of the triangle (with procedural detail by surface class: asphalt grain,
paving seams, facade windows), lit by ambient + sun·cos(normal, sun) where a shadow ray toward
the sun is free, lamps emissive, glass reflecting the sky; distance fades toward the horizon
colour; sensor noise is added last (docs/generator.md §4: shaded by surface class, normal and
distance).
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _sky(dx, dy, dz, zenith, horizon, sun, out, row):
    """Sky colour seen along unit direction d, into out[row]: a horizon-to-zenith gradient and the
    sun's halo (cos^64 of the angle to the sun)."""
    up = math.sqrt(min(max(dz, 0.0), 1.0))
    glow = min(max(dx * sun[0] + dy * sun[1] + dz * sun[2], 0.0), 1.0)
    for _ in range(6):  # glow**64 by squaring
        glow = glow * glow
    for k in range(3):
        out[row, k] = min(max(horizon[k] + (zenith[k] - horizon[k]) * up + glow * 0.6, 0.0), 1.0)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _grain(a, b):
    """Deterministic value noise in [-1, 1] on integer lattice points (an integer hash)."""
    h = (np.int64(a) * 73856093) ^ (np.int64(b) * 19349663)
    return (h & 1023) / 511.5 - 1.0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _surface_pass(
    rays, t, prim, face_normals, surface, albedo, sun, base, normal, glazed, shadow_rays, lit
):
    """Per hit ray: the albedo with procedural detail by surface class (asphalt grain, ground
    patches, paving seams, facade windows) into base, the normal facing the viewer into normal,
    glazed (vehicle glass, windows); and a shadow ray toward the sun from each sunlit hit within
    SHADOW_RANGE_M (nudged 3 cm off the surface). Returns the number of shadow rays; lit[k] is the
    ray each belongs to."""
    m = 0
    for i in range(len(prim)):
        p = prim[i]
        if p < 0:
            continue
        dx, dy, dz = rays[i, 3], rays[i, 4], rays[i, 5]
        nx, ny, nz = face_normals[p, 0], face_normals[p, 1], face_normals[p, 2]
        if nx * dx + ny * dy + nz * dz > 0.0:  # face the viewer
            nx, ny, nz = -nx, -ny, -nz
        normal[i, 0], normal[i, 1], normal[i, 2] = nx, ny, nz
        x = rays[i, 0] + dx * t[i]
        y = rays[i, 1] + dy * t[i]
        z = rays[i, 2] + dz * t[i]
        s = surface[p]
        gain = 1.0
        if s == _ROAD:
            gain += 0.05 * _grain(math.floor(x * 4), math.floor(y * 4))
        elif s == _GROUND:
            gain += 0.12 * _grain(math.floor(x / 2), math.floor(y / 2))
        elif s == _SIDEWALK and (x % 1.5 < 0.06 or y % 1.5 < 0.06):
            gain = 0.78
        for k in range(3):
            base[i, k] = albedo[p, k] * gain
        glazed[i] = s == _GLASS
        if s == _BUILDING and abs(nz) < 0.5:  # a facade: a grid of windows above the ground floor
            u = x if abs(ny) > abs(nx) else y
            zf, uf = z % 3.3, u % 3.2
            if 0.8 < uf < 2.4 and 1.0 < zf < 2.6 and z > 2.0:
                for k in range(3):
                    base[i, k] = WINDOW[k]
                glazed[i] = True
        cos_sun = nx * sun[0] + ny * sun[1] + nz * sun[2]
        if cos_sun > 0.0 and t[i] < SHADOW_RANGE_M:
            shadow_rays[m, 0] = x + nx * 0.03
            shadow_rays[m, 1] = y + ny * 0.03
            shadow_rays[m, 2] = z + nz * 0.03
            shadow_rays[m, 3], shadow_rays[m, 4], shadow_rays[m, 5] = sun[0], sun[1], sun[2]
            lit[m] = i
            m += 1
    return m


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _light_pass(
    rays,
    t,
    prim,
    emissive,
    base,
    normal,
    glazed,
    in_shadow,
    sun,
    sun_intensity,
    ambient,
    zenith,
    horizon,
    colour,
):
    """Colour per ray: the sky where it misses; else the detailed albedo lit by ambient sky light
    (more on upward faces) plus the sun where its shadow ray is free, glass reflecting the sky,
    lamps emissive; distance fades toward the horizon colour (haze)."""
    reflected = np.empty((1, 3))
    for i in range(len(prim)):
        p = prim[i]
        dx, dy, dz = rays[i, 3], rays[i, 4], rays[i, 5]
        if p < 0:
            _sky(dx, dy, dz, zenith, horizon, sun, colour, i)
            continue
        nx, ny, nz = normal[i, 0], normal[i, 1], normal[i, 2]
        cos_sun = min(max(nx * sun[0] + ny * sun[1] + nz * sun[2], 0.0), 1.0)
        sun_term = 0.0 if in_shadow[i] else sun_intensity * cos_sun
        sky_term = ambient * (0.75 + 0.25 * min(max(nz, 0.0), 1.0))
        fog = 1.0 - math.exp(-t[i] / HAZE_M)
        if emissive[p]:
            for k in range(3):
                colour[i, k] = (base[i, k] * 1.05) * (1.0 - fog) + horizon[k] * fog
            continue
        if glazed[i]:
            dn = 2.0 * (dx * nx + dy * ny + dz * nz)
            _sky(dx - dn * nx, dy - dn * ny, dz - dn * nz, zenith, horizon, sun, reflected, 0)
        for k in range(3):
            c = base[i, k] * (sky_term + sun_term)
            if glazed[i]:
                c += 0.35 * reflected[0, k]
            colour[i, k] = c * (1.0 - fog) + horizon[k] * fog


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
    geometry: FrameGeometry, rays: np.ndarray, t: np.ndarray, prim: np.ndarray, light: Lighting
) -> np.ndarray:
    """`shade` for rays packed as (N, 6) float32 origin, direction rows, as they were cast.

    Two compiled passes around one batch of shadow rays: the surface pass finds every sunlit
    hit's shadow ray, the light pass colours with the answer."""
    n = len(prim)
    t = np.ascontiguousarray(t, np.float32)
    prim = np.ascontiguousarray(prim, np.int64)
    base = np.empty((n, 3), np.float32)
    normal = np.empty((n, 3), np.float32)
    glazed = np.zeros(n, np.bool_)
    sun_rays = np.empty((n, 6), np.float32)
    lit = np.empty(n, np.int64)
    sun = light.sun.astype(np.float64)
    m = _surface_pass(
        rays,
        t,
        prim,
        geometry.face_normals,
        geometry.surface,
        geometry.albedo,
        sun,
        base,
        normal,
        glazed,
        sun_rays,
        lit,
    )
    in_shadow = np.zeros(n, np.bool_)
    in_shadow[lit[:m]] = geometry.occluded_parallel(sun_rays[:m], SHADOW_RAY_M)
    colour = np.empty((n, 3), np.float32)
    _light_pass(
        rays,
        t,
        prim,
        geometry.emissive,
        base,
        normal,
        glazed,
        in_shadow,
        sun,
        float(light.sun_intensity),
        float(light.ambient),
        light.zenith.astype(np.float64),
        light.horizon.astype(np.float64),
        colour,
    )
    return colour


_GAMMA = (np.linspace(0, 1, 256) ** (1 / 1.15) * 255).round().astype(np.uint8)  # mild tone curve


# Sensor noise: standard normal values by inverse CDF at the midpoints of 65 536 equal-probability
# bins, drawn by a 16-bit uniform index. Four times cheaper than numpy's normal sampler for an
# image's 113 000 values; the difference from an exact normal (bins 1/65 536 of probability wide,
# tails beyond 4.3 σ folded to ±4.3 σ) is far below the one level to which each pixel is rounded.
_NORMAL_LEVELS = 1 << 16
_normal_table: np.ndarray | None = None


def normal_table() -> np.ndarray:
    """(65 536,) float32 standard normal quantiles at (k + ½) / 65 536, ascending."""
    global _normal_table
    if _normal_table is None:
        inv_cdf = statistics.NormalDist().inv_cdf
        p = (np.arange(_NORMAL_LEVELS) + 0.5) / _NORMAL_LEVELS
        _normal_table = np.array([inv_cdf(x) for x in p], np.float32)
    return _normal_table


def encode_jpeg(
    rgb: np.ndarray, width: int, height: int, quality: int, noise: float, rng: np.random.Generator
) -> bytes:
    """Tone-map, add sensor noise (normal, σ = `noise` levels), JPEG at a fixed quality: tone
    curve → + noise → round, clip, in one compiled pass that writes the BGR image OpenCV encodes."""
    draws = rng.integers(0, _NORMAL_LEVELS, (height * width, 3), dtype=np.uint16)
    bgr = np.empty((height, width, 3), np.uint8)
    _tone_and_grain(rgb, draws, normal_table(), np.float32(noise), _GAMMA, bgr.reshape(-1, 3))
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _tone_and_grain(rgb, draws, normal, sigma, gamma, bgr):
    """Per pixel and channel, in float32: level = clip(rgb·255 + 0.5, 0, 255) truncated to 8 bits,
    through the tone curve, + normal[draw]·σ + 0.5, clipped and truncated again; channels
    reversed."""
    zero, top, half = np.float32(0.0), np.float32(255.0), np.float32(0.5)
    for i in range(rgb.shape[0]):
        for k in range(3):
            level = min(max(rgb[i, k] * top + half, zero), top)
            toned = np.float32(gamma[np.uint8(level)])
            grain = normal[draws[i, k]] * sigma
            bgr[i, 2 - k] = np.uint8(min(max(grain + toned + half, zero), top))

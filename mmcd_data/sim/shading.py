"""Camera shading: sky gradient, Lambert sun light with a shadow ray, ambient sky light, haze.

Per hit pixel: albedo of the triangle (with procedural detail by surface class: asphalt grain,
paving seams, facade windows), lit by ambient + sun·cos(normal, sun) where a shadow ray toward
the sun is free, lamps emissive, glass reflecting the sky; distance fades toward the horizon
colour; sensor noise is added last (docs/generator.md §4: shaded by surface class, normal and
distance).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mmcd_data.sim.meshes import SURFACE
from mmcd_data.sim.sensors import FrameGeometry, dot, ray_buffer, row_dot

HAZE_M = 450.0  # distance at which 63 % of a surface's colour is replaced by haze
SHADOW_RANGE_M = 150.0  # beyond this, haze hides shadows: no shadow ray is cast
WINDOW = np.array([0.16, 0.20, 0.26], np.float32)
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


def sky(directions: np.ndarray, light: Lighting) -> np.ndarray:
    up = np.sqrt(np.clip(directions[:, 2], 0.0, 1.0))
    horizon, zenith = light.horizon.astype(np.float32), light.zenith.astype(np.float32)
    c = horizon[None] + (zenith - horizon)[None] * up[:, None]
    glow = np.clip(dot(directions, light.sun), 0.0, 1.0)
    for _ in range(6):  # glow**64 by squaring: the sun's halo
        glow = glow * glow
    return np.clip(c + glow[:, None] * 0.6, 0, 1)


def _grain(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Deterministic value noise in [-1, 1] on integer lattice points (an integer hash)."""
    h = (a.astype(np.int64) * 73856093) ^ (b.astype(np.int64) * 19349663)
    return (h & 1023).astype(np.float32) / 511.5 - 1.0


def _detail(albedo, surface, points, normals) -> tuple[np.ndarray, np.ndarray]:
    """Procedural texture by surface class, so surfaces are not flat single colours.

    Returns the albedo and which hits are glazed (vehicle glass, facade windows)."""
    x, y = points[:, 0], points[:, 1]
    gain = np.ones(len(surface), np.float32)  # one brightness factor per hit, applied once
    road = surface == SURFACE["road"]
    gain[road] += 0.05 * _grain(np.floor(x[road] * 4), np.floor(y[road] * 4))
    ground = surface == SURFACE["ground"]
    gain[ground] += 0.12 * _grain(np.floor(x[ground] / 2), np.floor(y[ground] / 2))
    walk = np.flatnonzero(surface == SURFACE["sidewalk"])
    seam = (np.mod(x[walk], 1.5) < 0.06) | (np.mod(y[walk], 1.5) < 0.06)
    gain[walk[seam]] = 0.78
    out = albedo * gain[:, None]
    facade = np.flatnonzero((surface == SURFACE["building"]) & (np.abs(normals[:, 2]) < 0.5))
    n_f, p_f = normals.take(facade, 0), points.take(facade, 0)  # one row gather each, not six
    u = np.where(np.abs(n_f[:, 1]) > np.abs(n_f[:, 0]), p_f[:, 0], p_f[:, 1])
    zf, uf = np.mod(p_f[:, 2], 3.3), np.mod(u, 3.2)
    window = facade[(uf > 0.8) & (uf < 2.4) & (zf > 1.0) & (zf < 2.6) & (p_f[:, 2] > 2.0)]
    out[window] = WINDOW
    glazed = surface == SURFACE["glass"]
    glazed[window] = True
    return out, glazed


def shade(
    geometry: FrameGeometry,
    origins: np.ndarray,
    directions: np.ndarray,
    t: np.ndarray,
    prim: np.ndarray,
    normals: np.ndarray,
    light: Lighting,
) -> np.ndarray:
    """Linear-ish RGB in [0, 1] for every camera ray (origins and directions taken as float32, the
    precision Open3D casts them at)."""
    return shade_rays(geometry, ray_buffer(origins, directions), t, prim, normals, light)


def shade_rays(
    geometry: FrameGeometry,
    rays: np.ndarray,
    t: np.ndarray,
    prim: np.ndarray,
    normals: np.ndarray,
    light: Lighting,
) -> np.ndarray:
    """`shade` for rays packed as (N, 6) float32 origin, direction rows, as they were cast.

    Rows are gathered by index (`take`) into contiguous arrays and scattered with `_put_rows`:
    numpy moves (N, 3) rows by boolean mask several times slower, and computes on the strided
    halves of the ray buffer several times slower; the values are the same either way."""
    hit = prim >= 0
    hits, misses = np.flatnonzero(hit), np.flatnonzero(~hit)
    colour = np.empty((len(prim), 3), np.float32)
    _put_rows(colour, misses, sky(_ray_halves(rays, misses)[1], light))
    if not len(hits):
        return colour
    origins, d = _ray_halves(rays, hits)
    p, t_hit = prim[hits], t[hits]
    n = normals.take(hits, 0)
    np.negative(n, out=n, where=(row_dot(n, d) > 0)[:, None])  # face the viewer
    points = origins + d * t_hit[:, None]
    surface = geometry.surface[p]
    albedo, glass = _detail(geometry.albedo.take(p, 0), surface, points, n)
    sun = light.sun.astype(np.float32)
    cos_sun = np.clip(dot(n, sun), 0.0, 1.0)
    lit = np.flatnonzero((cos_sun > 0) & (t_hit < SHADOW_RANGE_M))
    shadow_origin = points.take(lit, 0) + n.take(lit, 0) * 0.03
    in_shadow = np.zeros(len(p), bool)
    in_shadow[lit] = geometry.occluded(shadow_origin, sun, SHADOW_RAY_M)
    sun_term = light.sun_intensity * cos_sun * ~in_shadow
    sky_term = light.ambient * (
        0.75 + 0.25 * np.clip(n[:, 2], 0, 1)
    )  # more skylight on upward faces
    c = albedo * (sky_term + sun_term)[:, None]
    glazed = np.flatnonzero(glass)
    dg, ng = d.take(glazed, 0), n.take(glazed, 0)
    c[glazed] += 0.35 * sky(dg - 2 * np.sum(dg * ng, 1, keepdims=True) * ng, light)
    emissive = np.flatnonzero(geometry.emissive[p])
    c[emissive] = albedo.take(emissive, 0) * 1.05
    fog = 1 - np.exp(-t_hit / HAZE_M)
    c *= 1 - fog[:, None]  # then + haze·fog: the order of the sum as written out in full
    c += light.horizon.astype(np.float32)[None] * fog[:, None]
    _put_rows(colour, hits, c)
    return colour


def _ray_halves(rays: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Origins and directions of the rays at `index`, each a contiguous (len(index), 3) array: the
    (N, 6) buffer seen as (2N, 3) rows (origin, direction, origin, ...), so both are row gathers."""
    halves = rays.reshape(-1, 3)
    return halves.take(2 * index, 0), halves.take(2 * index + 1, 0)


def _put_rows(out: np.ndarray, index: np.ndarray, rows: np.ndarray) -> None:
    """out[index] = rows for a C-contiguous (N, K) `out`, each row moved as one K·itemsize-byte
    record: numpy assigns whole records several times faster than it scatters K-wide rows."""
    record = np.dtype((np.void, out.shape[1] * out.itemsize))
    rows = np.ascontiguousarray(rows, out.dtype)
    out.view(record).reshape(len(out))[index] = rows.view(record).reshape(len(rows))


_GAMMA = (np.linspace(0, 1, 256) ** (1 / 1.15) * 255).round().astype(np.uint8)  # mild tone curve


def encode_jpeg(
    rgb: np.ndarray, width: int, height: int, quality: int, noise: float, rng: np.random.Generator
) -> tuple[bytes, np.ndarray]:
    """Tone-map, add sensor noise, JPEG at a fixed quality; returns the bytes and the 8-bit image.

    Worked in place, in the same operations as tone-map → + noise·σ → round, clip; the tone curve by
    cv2.LUT (a numpy gather first widens every uint8 index to intp) and RGB → BGR by cvtColor
    (OpenCV would otherwise copy a reversed-channel view element by element)."""
    level = rgb * 255.0
    level += 0.5
    np.clip(level, 0, 255, out=level)
    img = cv2.LUT(level.astype(np.uint8), _GAMMA).reshape(height, width, 3)
    grain = rng.standard_normal((height, width, 3), dtype=np.float32)
    grain *= np.float32(noise)
    grain += img  # img + noise·σ (addition commutes exactly)
    grain += 0.5
    np.clip(grain, 0, 255, out=grain)
    img8 = grain.astype(np.uint8)
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(img8, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes(), img8

"""Camera shading: sky gradient, Lambert sun light with a shadow ray, ambient sky light, haze.

Per hit pixel: albedo of the triangle (with procedural detail by surface class: asphalt grain,
paving seams, facade windows), lit by ambient + sun·cos(normal, sun) where a shadow ray toward
the sun is free, lamps emissive, glass reflecting the sky; distance fades toward the horizon
colour; sensor noise is added last (docs/generator.md §4: shaded by surface class, normal and distance).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mmcd_data.sim.meshes import SURFACE
from mmcd_data.sim.sensors import FrameGeometry, dot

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
    return Lighting(sun, rng.uniform(0.75, 1.05), rng.uniform(0.30, 0.42), np.clip(zenith, 0, 1), np.clip(horizon, 0, 1))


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
    return ((h & 1023).astype(np.float32) / 511.5 - 1.0)


def _detail(albedo, surface, points, normals) -> tuple[np.ndarray, np.ndarray]:
    """Procedural texture by surface class, so surfaces are not flat single colours.

    Returns the albedo and which hits are glazed (vehicle glass, facade windows)."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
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
    u = np.where(np.abs(normals[facade, 1]) > np.abs(normals[facade, 0]), x[facade], y[facade])
    zf, uf = np.mod(z[facade], 3.3), np.mod(u, 3.2)
    window = facade[(uf > 0.8) & (uf < 2.4) & (zf > 1.0) & (zf < 2.6) & (z[facade] > 2.0)]
    out[window] = WINDOW
    glazed = surface == SURFACE["glass"]
    glazed[window] = True
    return out, glazed


def shade(geometry: FrameGeometry, origins: np.ndarray, directions: np.ndarray, t: np.ndarray,
          prim: np.ndarray, normals: np.ndarray, light: Lighting) -> np.ndarray:
    """Linear-ish RGB in [0, 1] for every camera ray."""
    hit = prim >= 0
    colour = np.empty((len(prim), 3), np.float32)
    colour[~hit] = sky(directions[~hit], light)
    if not hit.any():
        return colour
    p, d = prim[hit], directions[hit]
    n = normals[hit]
    n *= np.where(np.sum(n * d, 1) > 0, -1.0, 1.0).astype(np.float32)[:, None]  # face the viewer
    points = origins[hit] + d * t[hit, None]
    surface = geometry.surface[p]
    albedo, glass = _detail(geometry.albedo[p], surface, points, n)
    sun = light.sun.astype(np.float32)
    cos_sun = np.clip(dot(n, sun), 0.0, 1.0)
    lit = (cos_sun > 0) & (t[hit] < SHADOW_RANGE_M)
    shadow_origin = points[lit] + n[lit] * 0.03
    in_shadow = np.zeros(len(p), bool)
    in_shadow[lit] = geometry.occluded(shadow_origin, np.broadcast_to(sun, shadow_origin.shape), SHADOW_RAY_M)
    sun_term = light.sun_intensity * cos_sun * ~in_shadow
    sky_term = light.ambient * (0.75 + 0.25 * np.clip(n[:, 2], 0, 1))  # more skylight on upward faces
    c = albedo * (sky_term + sun_term)[:, None]
    dg, ng = d[glass], n[glass]
    c[glass] += 0.35 * sky(dg - 2 * np.sum(dg * ng, 1, keepdims=True) * ng, light)
    emissive = geometry.emissive[p]
    c[emissive] = albedo[emissive] * 1.05
    fog = 1 - np.exp(-t[hit] / HAZE_M)
    colour[hit] = c * (1 - fog[:, None]) + light.horizon.astype(np.float32)[None] * fog[:, None]
    return colour


_GAMMA = (np.linspace(0, 1, 256) ** (1 / 1.15) * 255).round().astype(np.uint8)  # mild tone curve


def encode_jpeg(rgb: np.ndarray, width: int, height: int, quality: int, noise: float,
                rng: np.random.Generator) -> tuple[bytes, np.ndarray]:
    """Tone-map, add sensor noise, JPEG at a fixed quality; returns the bytes and the 8-bit image."""
    img = _GAMMA[np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)].reshape(height, width, 3)
    img = img + rng.standard_normal((height, width, 3), dtype=np.float32) * np.float32(noise)
    img8 = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img8[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes(), img8

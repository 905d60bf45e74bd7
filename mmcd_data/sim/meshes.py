"""Triangle meshes the sensors are ray cast against: primitives, and vehicles built from parts.

Every triangle carries a surface class (what the camera shades and the LiDAR reflects, see
`SURFACES`) and an RGB albedo, so a hit's primitive id is enough to shade it. Vehicles are a
body, a cabin (glass sides, painted roof), four wheels and lamps (docs/generator.md §2: "vehicles of
several sizes and colours"); trucks are a cab plus a cargo box tall enough to hide a car.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# --- Surface classes: (name, LiDAR reflectivity, emissive) ---------------------------------
# Reflectivities are rough Lambertian values at 905 nm (asphalt dark, paint mid, retroreflective
# markings and lamps bright, glass and tyres nearly black), so intensity separates materials.
SURFACES = (
    ("ground", 0.12, False),
    ("road", 0.10, False),
    ("marking", 0.70, False),
    ("kerb", 0.30, False),
    ("sidewalk", 0.25, False),
    ("building", 0.35, False),
    ("pole", 0.40, False),
    ("body", 0.45, False),
    ("glass", 0.05, False),
    ("wheel", 0.04, False),
    ("headlight", 0.90, True),
    ("taillight", 0.90, True),
    ("lamp", 0.90, True),
    ("sign", 0.85, False),
)
SURFACE = {name: i for i, (name, _, _) in enumerate(SURFACES)}
REFLECTIVITY = np.array([r for _, r, _ in SURFACES], dtype=np.float32)
EMISSIVE = np.array([e for _, _, e in SURFACES], dtype=bool)


@dataclass
class Mesh:
    vertices: np.ndarray  # (V, 3) float32
    triangles: np.ndarray  # (T, 3) uint32
    surface: np.ndarray  # (T,) uint8, index into SURFACES
    albedo: np.ndarray  # (T, 3) float32 RGB in [0, 1]

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)


# Scenes are built from thousands of tiny parts (a box is 6 faces of 2 triangles), so the builders
# below avoid per-part numpy helpers (`np.tile`, `np.full`, nested concatenations): the arrays are
# the same, bit for bit, as concatenating one `_uniform` mesh per face.
def concat(meshes: list[Mesh]) -> Mesh:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    triangles = np.concatenate([m.triangles for m in meshes])
    # each mesh's indices shifted by the vertices before it (one add instead of one per mesh)
    shift = np.repeat(offsets, [len(m.triangles) for m in meshes])
    triangles = triangles + shift.reshape((-1,) + (1,) * (triangles.ndim - 1))
    return Mesh(
        np.concatenate([m.vertices for m in meshes]).astype(np.float32, copy=False),
        triangles.astype(np.uint32, copy=False),
        np.concatenate([m.surface for m in meshes]).astype(np.uint8, copy=False),
        np.concatenate([m.albedo for m in meshes]).astype(np.float32, copy=False),
    )


def _rows(colour, n: int) -> np.ndarray:
    """`np.tile(np.asarray(colour, np.float32), (n, 1))`: n rows of one colour."""
    c = np.asarray(colour, np.float32)
    if c.ndim != 1:
        return np.tile(c, (n, 1))
    out = np.empty((n, len(c)), np.float32)
    out[:] = c
    return out


def _uniform(vertices, triangles, surface: str, colour) -> Mesh:
    n = len(triangles)
    codes = np.empty(n, np.uint8)
    codes.fill(SURFACE[surface])
    return Mesh(
        np.asarray(vertices, np.float32),
        np.asarray(triangles, np.uint32),
        codes,
        _rows(colour, n),
    )


# Box faces as quads over the 8 corners (bit 0: x, bit 1: y, bit 2: z), outward winding.
_BOX_FACES = {
    "-x": (0, 4, 6, 2),
    "+x": (1, 3, 7, 5),
    "-y": (0, 1, 5, 4),
    "+y": (2, 6, 7, 3),
    "-z": (0, 2, 3, 1),
    "+z": (4, 5, 7, 6),
}
_CORNER_HI = np.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], bool)
_BOX_TRIANGLES: dict[tuple[str, ...], np.ndarray] = {}  # kept faces → their triangles


def _box_triangles(kept: tuple[str, ...]) -> np.ndarray:
    """Two triangles per kept face, face i indexing its own copy of the corners (8 i + corner)."""
    tris = _BOX_TRIANGLES.get(kept)
    if tris is None:
        rows = []
        for i, name in enumerate(kept):
            a, b, c, d = (8 * i + k for k in _BOX_FACES[name])
            rows += [(a, b, c), (a, c, d)]
        tris = _BOX_TRIANGLES[kept] = np.array(rows, np.uint32).reshape(-1, 3)
    return tris


def kept_faces(skip) -> tuple[str, ...]:
    return tuple(name for name in _BOX_FACES if name not in skip)


def boxes(lo, hi, codes, colours, kept: tuple[str, ...]) -> Mesh:
    """B boxes with the same faces in one go: the mesh `concat` of one `box` per box gives.

    lo, hi: B corners each; codes: surface class per face, broadcast to (B, faces); colours:
    RGB per face, broadcast to (B, faces, 3). As in `box`, each face has its own copy of the
    box's 8 corners and two triangles.
    """
    if not kept:
        return concat([])  # what concatenating no faces does: raises
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    n, nf = len(lo), len(kept)
    corners = np.where(_CORNER_HI, hi[:, None], lo[:, None])  # corner i: hi[k] where bit k is set
    vertices = np.empty((n, nf, 8, 3), np.float32)
    vertices[:] = corners[:, None]
    triangles = _box_triangles(kept) + (8 * nf * np.arange(n, dtype=np.uint32))[:, None, None]
    surface = np.empty((n, nf, 2), np.uint8)
    surface[:] = np.asarray(codes, np.uint8)[..., None]
    colours = np.asarray(colours, np.float32)
    albedo = np.empty((n, nf, 2, colours.shape[-1]), np.float32)
    albedo[:] = colours[..., None, :]
    return Mesh(
        vertices.reshape(-1, 3),
        triangles.reshape(-1, 3),
        surface.reshape(-1),
        albedo.reshape(-1, albedo.shape[-1]),
    )


def box(
    lo,
    hi,
    surface: str,
    colour,
    faces: dict[str, tuple[str, tuple]] | None = None,
    skip: tuple[str, ...] = (),
) -> Mesh:
    """Axis-aligned box from corner `lo` to `hi`; `faces` overrides (surface, colour) per face."""
    # `boxes` for one box, with fewer numpy calls (the world has hundreds of single boxes)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.where(_CORNER_HI, hi, lo)
    kept = kept_faces(skip)
    if not kept:
        return concat([])
    vertices = np.empty((len(kept), 8, 3), np.float32)
    vertices[:] = corners
    n = 2 * len(kept)
    if not faces:
        surf = np.empty(n, np.uint8)
        surf.fill(SURFACE[surface])
        albedo = _rows(colour, n)
    else:
        looks = [faces.get(name, (surface, colour)) for name in kept]
        surf = np.array([SURFACE[s] for s, _ in looks], np.uint8).repeat(2)
        albedo = np.asarray([c for _, c in looks], np.float32).repeat(2, axis=0)
        if albedo.ndim != 2:  # not RGB triples: as `_uniform` tiles them
            albedo = np.concatenate([_rows(c, 2) for _, c in looks])
    return Mesh(vertices.reshape(-1, 3), _box_triangles(kept).copy(), surf, albedo)


def quad_z(x0, x1, y0, y1, z, surface: str, colour) -> Mesh:
    """Horizontal rectangle (road, marking) at height z, facing up."""
    v = [(x0, y0, z), (x1, y0, z), (x1, y1, z), (x0, y1, z)]
    return _uniform(v, _QUAD_TRIANGLES.copy(), surface, colour)


_QUAD_TRIANGLES = np.array([(0, 1, 2), (0, 2, 3)], np.uint32)


def quads_z(x0, x1, y0, y1, z, surface: str, colour) -> Mesh:
    """Q horizontal rectangles (x0..y1: Q values each) in one go: `concat` of their `quad_z`s."""
    x0, x1, y0, y1 = (np.asarray(c, float) for c in (x0, x1, y0, y1))
    v = np.empty((len(x0), 4, 3))
    v[:, 0, 0], v[:, 1, 0], v[:, 2, 0], v[:, 3, 0] = x0, x1, x1, x0
    v[:, 0, 1], v[:, 1, 1], v[:, 2, 1], v[:, 3, 1] = y0, y0, y1, y1
    v[:, :, 2] = z
    tris = _QUAD_TRIANGLES + (4 * np.arange(len(x0), dtype=np.uint32))[:, None, None]
    return _uniform(v.reshape(-1, 3), tris.reshape(-1, 3), surface, colour)


_CYLINDERS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}  # (radius, width, sides) → parts


def _cylinder_parts(radius, width, sides: int) -> tuple[np.ndarray, np.ndarray]:
    """A cylinder's vertices about the origin and its triangles; the same radius, width and sides
    (type and sign of zero included) give the same arrays, so wheels reuse them."""
    key = (type(radius), radius, math.copysign(1, radius), type(width), width)
    key += (math.copysign(1, width), sides)
    parts = _CYLINDERS.get(key)
    if parts is None:
        a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
        ring = np.stack([radius * np.cos(a), np.zeros(sides), radius * np.sin(a)], 1)
        left, right = ring + [0, width / 2, 0], ring - [0, width / 2, 0]
        v = np.concatenate([left, right, [[0, width / 2, 0], [0, -width / 2, 0]]])
        tris = []
        for i in range(sides):
            j = (i + 1) % sides
            tris += [(i, j, sides + j), (i, sides + j, sides + i)]
            tris += [(2 * sides, j, i), (2 * sides + 1, sides + i, sides + j)]
        parts = (v, np.asarray(tris, np.uint32))
        if len(_CYLINDERS) > 256:  # NaN keys never match: keep the memo bounded
            _CYLINDERS.clear()
        _CYLINDERS[key] = parts
    return parts


def _cylinders(radius, width, centres, surface: str, colour, sides: int = 10) -> Mesh:
    """Equal cylinders at several centres in one go: `concat` of their `cylinder_y`s."""
    v, tris = _cylinder_parts(radius, width, sides)
    centres = np.asarray(centres, float)
    vertices = (v + centres[:, None]).reshape(-1, 3)
    if len(centres) == 1:
        tris = tris.copy()  # the memo's arrays are never handed out
    else:
        tris = tris + (len(v) * np.arange(len(centres), dtype=np.uint32))[:, None, None]
    return _uniform(vertices, tris.reshape(-1, 3), surface, colour)


def cylinder_y(radius: float, width: float, centre, surface: str, colour, sides: int = 10) -> Mesh:
    """Cylinder with its axis along y (a wheel), closed at both ends."""
    return _cylinders(radius, width, [centre], surface, colour, sides)


def transform(mesh: Mesh, matrix: np.ndarray) -> Mesh:
    v = mesh.vertices @ matrix[:3, :3].T.astype(np.float32) + matrix[:3, 3].astype(np.float32)
    return Mesh(v.astype(np.float32), mesh.triangles, mesh.surface, mesh.albedo)


# --- Vehicles ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class VehicleShape:
    kind: str  # "car", "van", "truck"
    length: float
    width: float
    height: float


# Sizes (m) ranges per kind: a sedan/hatchback, a delivery van, a box truck taller than a car.
_KIND_SIZES = {
    "car": ((4.2, 4.9), (1.75, 1.9), (1.42, 1.55)),
    "van": ((4.9, 5.6), (1.95, 2.1), (2.0, 2.4)),
    "truck": ((8.5, 11.0), (2.45, 2.55), (3.4, 3.9)),
}

# Car paints: common colours (white, silver, black, grey dominate real fleets) plus vivid ones.
PAINTS = np.array(
    [
        (0.92, 0.92, 0.90),
        (0.70, 0.72, 0.74),
        (0.10, 0.10, 0.11),
        (0.42, 0.43, 0.45),
        (0.75, 0.08, 0.08),
        (0.10, 0.22, 0.62),
        (0.05, 0.45, 0.75),
        (0.10, 0.45, 0.18),
        (0.92, 0.72, 0.05),
        (0.90, 0.40, 0.05),
        (0.45, 0.10, 0.45),
        (0.55, 0.35, 0.20),
    ],
    dtype=np.float32,
)
GLASS = (0.10, 0.13, 0.17)
TYRE = (0.05, 0.05, 0.05)
HEADLAMP = (1.0, 0.95, 0.80)
TAILLAMP = (0.85, 0.05, 0.05)


def random_shape(kind: str, rng: np.random.Generator) -> VehicleShape:
    (l0, l1), (w0, w1), (h0, h1) = _KIND_SIZES[kind]
    return VehicleShape(kind, rng.uniform(l0, l1), rng.uniform(w0, w1), rng.uniform(h0, h1))


def random_paint(rng: np.random.Generator) -> np.ndarray:
    base = PAINTS[rng.integers(len(PAINTS))]
    return np.clip(base * rng.uniform(0.9, 1.1, 3), 0.0, 1.0).astype(np.float32)


# A vehicle is meshed in a few batches (`boxes`, `_cylinders`) rather than part by part: the
# arrays are those of concatenating the parts' `box` and `cylinder_y` meshes in the same order.
def _wheels(shape: VehicleShape, radius: float, axles: list[float]) -> Mesh:
    y = shape.width / 2 - 0.14
    centres = [(x, side * y, radius) for x in axles for side in (1, -1)]
    return _cylinders(radius, 0.26, centres, "wheel", TYRE)


_ALL_FACES = kept_faces(())
_HEAD_TAIL = [[SURFACE["headlight"]], [SURFACE["taillight"]]] * 2
_HEAD_TAIL_COLOURS = [[HEADLAMP], [TAILLAMP]] * 2


def _lamps(shape: VehicleShape, z: float) -> Mesh:
    hl, hw = shape.length / 2, shape.width / 2
    lo, hi = [], []
    for side in (1, -1):  # a headlight and a taillight per side
        y0, y1 = sorted((side * (hw - 0.15), side * (hw - 0.45)))
        lo += [(hl - 0.02, y0, z), (-hl - 0.03, y0, z)]
        hi += [(hl + 0.03, y1, z + 0.14), (-hl + 0.02, y1, z + 0.16)]
    return boxes(lo, hi, _HEAD_TAIL, _HEAD_TAIL_COLOURS, _ALL_FACES)


def _car_like(shape: VehicleShape, paint) -> Mesh:
    """Body box, cabin box set back (glass sides, painted roof), wheels, lamps."""
    L, W, H = shape.length, shape.width, shape.height
    wheel_r = 0.32 if shape.kind == "car" else 0.36
    belt = 0.62 * H if shape.kind == "car" else 0.5 * H
    body = box((-L / 2, -W / 2, wheel_r * 0.9), (L / 2, W / 2, belt), "body", paint)
    cab_front = 0.18 * L if shape.kind == "car" else 0.36 * L
    cab_rear = -0.33 * L if shape.kind == "car" else -L / 2
    inset = 0.08
    glass = ("glass", GLASS)
    if shape.kind == "van":  # a van's rear and sides are panels, only the front is glazed
        cabin = box(
            (cab_rear, -W / 2 + inset, belt),
            (cab_front, W / 2 - inset, H),
            "body",
            paint,
            faces={"+x": glass},
            skip=("-z",),
        )
    else:
        cabin = box(
            (cab_rear, -W / 2 + inset, belt),
            (cab_front, W / 2 - inset, H),
            *glass,
            faces={"+z": ("body", paint)},
            skip=("-z",),
        )
    axles = [0.33 * L, -0.33 * L]
    return concat([body, cabin, _wheels(shape, wheel_r, axles), _lamps(shape, belt - 0.22)])


_TRUCK_SURFACES = [[SURFACE[s]] for s in ("body", "glass", "body", "wheel")]


def _truck(shape: VehicleShape, paint, cargo_colour) -> Mesh:
    """Cab (painted, glazed front) and a cargo box from just behind it to the rear."""
    L, W, H = shape.length, shape.width, shape.height
    cab_len, wheel_r = 2.1, 0.5
    # cab, windscreen, cargo box, chassis
    lo = [
        (L / 2 - cab_len, -W / 2, 0.55),
        (L / 2, -W / 2 + 0.15, 1.75),
        (-L / 2, -W / 2, 0.9),
        (-L / 2 + 0.3, -W / 2 + 0.3, 0.5),
    ]
    hi = [
        (L / 2, W / 2, 2.9),
        (L / 2 + 0.02, W / 2 - 0.15, 2.7),
        (L / 2 - cab_len - 0.15, W / 2, H),
        (L / 2 - 0.3, W / 2 - 0.3, 0.9),
    ]
    colours = [[np.asarray(c, np.float32)] for c in (paint, GLASS, cargo_colour, TYRE)]
    body = boxes(lo, hi, _TRUCK_SURFACES, colours, _ALL_FACES)
    axles = [L / 2 - 1.3, -L / 2 + 1.4, -L / 2 + 2.6]
    return concat([body, _wheels(shape, wheel_r, axles), _lamps(shape, 0.7)])


def vehicle_mesh(shape: VehicleShape, paint, cargo_colour=None) -> Mesh:
    """Mesh in base_link: origin at the footprint centre on the ground, x forward, z up."""
    if shape.kind == "truck":
        return _truck(shape, paint, paint if cargo_colour is None else cargo_colour)
    return _car_like(shape, paint)


def cargo_colour(rng: np.random.Generator) -> np.ndarray:
    """Cargo boxes are mostly white or light grey, sometimes a fleet colour."""
    if rng.random() < 0.7:
        return np.full(3, rng.uniform(0.78, 0.95), np.float32)
    return random_paint(rng)

"""Triangle meshes the sensors are ray cast against: primitives, and vehicles built from parts.

Every triangle carries a surface class (what the camera shades and the LiDAR reflects, see
`SURFACES`) and an RGB albedo, so a hit's primitive id is enough to shade it. Vehicles are a
body, a cabin (glass sides, painted roof), four wheels and lamps (docs/generator.md §2: "vehicles of
several sizes and colours"); trucks are a cab plus a cargo box tall enough to hide a car.
"""

from __future__ import annotations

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


def concat(meshes: list[Mesh]) -> Mesh:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]).astype(np.float32),
        np.concatenate([m.triangles + o for m, o in zip(meshes, offsets)]).astype(np.uint32),
        np.concatenate([m.surface for m in meshes]).astype(np.uint8),
        np.concatenate([m.albedo for m in meshes]).astype(np.float32),
    )


def _uniform(vertices, triangles, surface: str, colour) -> Mesh:
    n = len(triangles)
    return Mesh(
        np.asarray(vertices, np.float32),
        np.asarray(triangles, np.uint32),
        np.full(n, SURFACE[surface], np.uint8),
        np.tile(np.asarray(colour, np.float32), (n, 1)),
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


def box(
    lo,
    hi,
    surface: str,
    colour,
    faces: dict[str, tuple[str, tuple]] | None = None,
    skip: tuple[str, ...] = (),
) -> Mesh:
    """Axis-aligned box from corner `lo` to `hi`; `faces` overrides (surface, colour) per face."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[(hi if (i >> k) & 1 else lo)[k] for k in range(3)] for i in range(8)])
    parts = []
    for name, (a, b, c, d) in _BOX_FACES.items():
        if name in skip:
            continue
        surf, col = (faces or {}).get(name, (surface, colour))
        parts.append(_uniform(corners, [(a, b, c), (a, c, d)], surf, col))
    return concat(parts)


def quad_z(x0, x1, y0, y1, z, surface: str, colour) -> Mesh:
    """Horizontal rectangle (road, marking) at height z, facing up."""
    v = [(x0, y0, z), (x1, y0, z), (x1, y1, z), (x0, y1, z)]
    return _uniform(v, [(0, 1, 2), (0, 2, 3)], surface, colour)


def cylinder_y(radius: float, width: float, centre, surface: str, colour, sides: int = 10) -> Mesh:
    """Cylinder with its axis along y (a wheel), closed at both ends."""
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.stack([radius * np.cos(a), np.zeros(sides), radius * np.sin(a)], 1)
    left, right = ring + [0, width / 2, 0], ring - [0, width / 2, 0]
    v = np.concatenate([left, right, [[0, width / 2, 0], [0, -width / 2, 0]]]) + np.asarray(
        centre, float
    )
    tris = []
    for i in range(sides):
        j = (i + 1) % sides
        tris += [(i, j, sides + j), (i, sides + j, sides + i)]
        tris += [(2 * sides, j, i), (2 * sides + 1, sides + i, sides + j)]
    return _uniform(v, tris, surface, colour)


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


def _wheels(shape: VehicleShape, radius: float, axles: list[float]) -> list[Mesh]:
    y = shape.width / 2 - 0.14
    return [
        cylinder_y(radius, 0.26, (x, side * y, radius), "wheel", TYRE)
        for x in axles
        for side in (1, -1)
    ]


def _lamps(shape: VehicleShape, z: float) -> list[Mesh]:
    hl, hw = shape.length / 2, shape.width / 2
    out = []
    for side in (1, -1):
        y0, y1 = sorted((side * (hw - 0.15), side * (hw - 0.45)))
        out.append(box((hl - 0.02, y0, z), (hl + 0.03, y1, z + 0.14), "headlight", HEADLAMP))
        out.append(box((-hl - 0.03, y0, z), (-hl + 0.02, y1, z + 0.16), "taillight", TAILLAMP))
    return out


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
    cabin = box(
        (cab_rear, -W / 2 + inset, belt),
        (cab_front, W / 2 - inset, H),
        *glass,
        faces={"+z": ("body", paint)},
        skip=("-z",),
    )
    if shape.kind == "van":  # a van's rear and sides are panels, only the front is glazed
        cabin = box(
            (cab_rear, -W / 2 + inset, belt),
            (cab_front, W / 2 - inset, H),
            "body",
            paint,
            faces={"+x": glass},
            skip=("-z",),
        )
    axles = [0.33 * L, -0.33 * L]
    return concat([body, cabin, *_wheels(shape, wheel_r, axles), *_lamps(shape, belt - 0.22)])


def _truck(shape: VehicleShape, paint, cargo_colour) -> Mesh:
    """Cab (painted, glazed front) and a cargo box from just behind it to the rear."""
    L, W, H = shape.length, shape.width, shape.height
    cab_len, wheel_r = 2.1, 0.5
    cab = box((L / 2 - cab_len, -W / 2, 0.55), (L / 2, W / 2, 2.9), "body", paint)
    windscreen = box(
        (L / 2, -W / 2 + 0.15, 1.75), (L / 2 + 0.02, W / 2 - 0.15, 2.7), "glass", GLASS
    )
    cargo = box((-L / 2, -W / 2, 0.9), (L / 2 - cab_len - 0.15, W / 2, H), "body", cargo_colour)
    chassis = box((-L / 2 + 0.3, -W / 2 + 0.3, 0.5), (L / 2 - 0.3, W / 2 - 0.3, 0.9), "wheel", TYRE)
    axles = [L / 2 - 1.3, -L / 2 + 1.4, -L / 2 + 2.6]
    return concat(
        [cab, windscreen, cargo, chassis, *_wheels(shape, wheel_r, axles), *_lamps(shape, 0.7)]
    )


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

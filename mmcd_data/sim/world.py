"""Static scenes: roads, kerbs, sidewalks, lane markings, buildings, poles, signs, traffic lights.

Two layouts cover the scenarios of docs/generator.md §1 (after AutoCast scenes 6, 8, 10):
- `two_lane_road`: a straight two-way single-lane road with a dashed centre line (overtaking);
- `crossroads`: a four-lane main road (a left-turn and a through lane per direction) crossing a
  two-lane street at a signalised intersection; main road green, cross street red (left turn,
  red light).
Right-hand traffic, ISO 8855 world frame: x east, y north, z up; the ground is z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmcd_data.sim.meshes import SURFACE, Mesh, box, boxes, concat, kept_faces, quad_z, quads_z
from mmcd_data.sim.routes import Route, build_route

LANE_W = 3.5
KERB_H = 0.15
SIDEWALK_W = 3.0
MARK_Z = 0.012  # markings float just above the asphalt so rays hit them, not the road
ROAD_GREY = (0.30, 0.30, 0.31)
MARK_WHITE = (0.92, 0.92, 0.88)
MARK_YELLOW = (0.90, 0.72, 0.12)
SIDEWALK = (0.62, 0.60, 0.56)
KERB = (0.72, 0.72, 0.70)
GROUND = (0.36, 0.42, 0.26)  # verges and lots: dry grass
POLE = (0.40, 0.41, 0.43)
FACADES = np.array(
    [
        (0.80, 0.72, 0.60),
        (0.62, 0.33, 0.25),
        (0.70, 0.70, 0.68),
        (0.88, 0.86, 0.80),
        (0.55, 0.57, 0.60),
        (0.76, 0.60, 0.45),
        (0.45, 0.50, 0.55),
        (0.85, 0.80, 0.68),
    ],
    dtype=np.float32,
)
LIGHT_ON = {"red": (1.0, 0.12, 0.08), "amber": (1.0, 0.65, 0.05), "green": (0.15, 1.0, 0.35)}
LIGHT_OFF = (0.12, 0.12, 0.12)


@dataclass
class Layout:
    name: str
    mesh: Mesh
    lanes: dict[str, Route]
    red_stop_s: dict[str, float]  # lane → arclength of its stop line, for lanes facing red


def _ground(extent: float) -> Mesh:
    return quad_z(-extent, extent, -extent, extent, -0.02, "ground", GROUND)


def _dashes(
    axis: int,
    offset: float,
    lo: float,
    hi: float,
    colour,
    dash=3.0,
    gap=6.0,
    width=0.15,
    skip: tuple[float, float] | None = None,
) -> list[Mesh]:
    """Dashed line along `axis` (0: x, 1: y) at `offset`; `dash=None` draws it solid."""
    # All dashes as one mesh (`concat` of their quads, the same arrays): hundreds per layout.
    along, step = [], (hi - lo) if dash is None else dash + gap
    for a in np.arange(lo, hi, step):
        b = min(a + (step if dash is None else dash), hi)
        if skip and not (b <= skip[0] or a >= skip[1]):
            continue
        along.append((a, b))
    if not along:
        return []
    a, b = zip(*along)
    n = len(along)
    y0, y1 = (offset - width / 2,) * n, (offset + width / 2,) * n
    quads = (a, b, y0, y1) if axis == 0 else (y0, y1, a, b)
    return [quads_z(*quads, MARK_Z, "marking", colour)]


def _solid(axis, offset, lo, hi, colour, width=0.15, skip=None) -> list[Mesh]:
    if skip:  # two pieces either side of the intersection box
        return _dashes(axis, offset, lo, skip[0], colour, None, width=width) + _dashes(
            axis, offset, skip[1], hi, colour, None, width=width
        )
    return _dashes(axis, offset, lo, hi, colour, None, width=width)


def _sidewalk(x0, x1, y0, y1) -> Mesh:
    """A raised slab: walkable top, kerb-coloured sides."""
    side = ("kerb", KERB)
    return box(
        (x0, y0, 0.0),
        (x1, y1, KERB_H),
        "sidewalk",
        SIDEWALK,
        faces={f: side for f in ("-x", "+x", "-y", "+y")},
        skip=("-z",),
    )


def _building(x0, x1, y0, y1, rng) -> tuple[tuple, tuple, list]:
    """A building's box (lo, hi) and its face colours (walls, then the darker roof)."""
    height = rng.uniform(6.0, 28.0)
    colour = np.clip(FACADES[rng.integers(len(FACADES))] * rng.uniform(0.9, 1.08), 0, 1)
    return (x0, y0, 0.0), (x1, y1, height), [colour] * 4 + [colour * 0.7]


_BUILDING_FACES = kept_faces(("-z",))


def _building_row(axis: int, side: float, lo: float, hi: float, setback: float, rng) -> list[Mesh]:
    """Buildings of random width, depth and height along one side of a road."""
    buildings, a = [], lo + rng.uniform(0, 4)
    while a < hi:
        width, depth = rng.uniform(10, 28), rng.uniform(9, 20)
        b = min(a + width, hi)
        near, far = sorted((side * setback, side * (setback + depth)))
        buildings.append(
            _building(a, b, near, far, rng) if axis == 0 else _building(near, far, a, b, rng)
        )
        a = b + rng.uniform(1.5, 8.0)
    if not buildings:
        return []
    # one mesh for the row: `concat` of the buildings' boxes (roofs "building" too), bit for bit
    lo_, hi_, colours = zip(*buildings)
    return [boxes(lo_, hi_, SURFACE["building"], colours, _BUILDING_FACES)]


# Poles, signs and traffic lights are a few boxes each, meshed together (`boxes`: the arrays of
# `concat` of one `box` per part).
_ALL_FACES = kept_faces(())


def _parts(lo, hi, surfaces, colours) -> list[Mesh]:
    """Boxes with all faces, one surface and colour each."""
    codes = [[SURFACE[s]] for s in surfaces]
    return [boxes(lo, hi, codes, [[np.asarray(c, np.float32)] for c in colours], _ALL_FACES)]


def _street_lamp(x, y, arm_dir: tuple[float, float]) -> list[Mesh]:
    ax, ay = arm_dir
    tip = (x + 1.6 * ax, y + 1.6 * ay)
    lo = [  # post, arm, head
        (x - 0.1, y - 0.1, KERB_H),
        (min(x, tip[0]) - 0.06, min(y, tip[1]) - 0.06, 6.85),
        (tip[0] - 0.3, tip[1] - 0.3, 6.7),
    ]
    hi = [
        (x + 0.1, y + 0.1, 7.0),
        (max(x, tip[0]) + 0.06, max(y, tip[1]) + 0.06, 7.0),
        (tip[0] + 0.3, tip[1] + 0.3, 6.85),
    ]
    return _parts(lo, hi, ("pole",) * 3, (POLE, POLE, (0.25, 0.25, 0.27)))


def _sign(x, y, facing_x: bool) -> list[Mesh]:
    """A speed-limit style panel: red rim, white face, on a post."""
    dx, dy = (0.04, 0.35) if facing_x else (0.35, 0.04)
    lo = [(x - 0.05, y - 0.05, KERB_H), (x - dx, y - dy, 2.2)]  # post, rim, then the face
    hi = [(x + 0.05, y + 0.05, 2.4), (x + dx, y + dy, 2.9)]
    if facing_x:
        lo.append((x - dx - 0.01, y - dy + 0.08, 2.28))
        hi.append((x + dx + 0.01, y + dy - 0.08, 2.82))
    else:
        lo.append((x - dx + 0.08, y - dy - 0.01, 2.28))
        hi.append((x + dx - 0.08, y + dy + 0.01, 2.82))
    return _parts(lo, hi, ("pole", "sign", "sign"), (POLE, (0.80, 0.08, 0.08), (0.95, 0.95, 0.95)))


def _traffic_light(x, y, facing: tuple[float, float], state: str) -> list[Mesh]:
    """Post with a three-lamp head facing the approach (unit vector `facing`)."""
    lo = [(x - 0.09, y - 0.09, KERB_H), (x - 0.22, y - 0.22, 3.0)]  # post, head
    hi = [(x + 0.09, y + 0.09, 3.0), (x + 0.22, y + 0.22, 4.05)]
    surfaces, colours = ["pole", "pole"], [POLE, (0.08, 0.08, 0.09)]
    fx, fy = facing
    for k, colour in enumerate(("green", "amber", "red")):
        z = 3.18 + 0.32 * k
        cx, cy = x + 0.23 * fx, y + 0.23 * fy
        half = (0.02 if fx else 0.12, 0.02 if fy else 0.12)
        lo.append((cx - half[0], cy - half[1], z - 0.12))
        hi.append((cx + half[0], cy + half[1], z + 0.12))
        colours.append(LIGHT_ON[colour] if colour == state else LIGHT_OFF)
        surfaces.append("lamp" if colour == state else "pole")
    return _parts(lo, hi, surfaces, colours)


def two_lane_road(rng: np.random.Generator, x0: float = -200.0, x1: float = 400.0) -> Layout:
    half = LANE_W
    parts = [_ground(700.0), quad_z(x0, x1, -half, half, 0.0, "road", ROAD_GREY)]
    parts += _dashes(0, 0.0, x0, x1, MARK_WHITE)
    parts += _solid(0, half - 0.25, x0, x1, MARK_WHITE) + _solid(
        0, -half + 0.25, x0, x1, MARK_WHITE
    )
    for side in (1, -1):
        inner = side * half
        parts.append(_sidewalk(x0, x1, *sorted((inner, inner + side * SIDEWALK_W))))
        parts += _building_row(0, side, x0, x1, half + SIDEWALK_W + rng.uniform(1.5, 4.0), rng)
        for x in np.arange(x0 + rng.uniform(0, 30), x1, 32.0):
            parts += _street_lamp(x, side * (half + 0.6), (0.0, -side))
        for x in np.arange(x0 + rng.uniform(0, 80), x1, 90.0):
            parts += _sign(x, side * (half + 1.2), facing_x=True)
    lanes = {
        "east": build_route(x0, -half / 2, 0.0, [("line", x1 - x0)]),
        "west": build_route(x1, half / 2, np.pi, [("line", x1 - x0)]),
    }
    return Layout("two_lane_road", concat(parts), lanes, {})


# Crossroads geometry: main road |y| ≤ 7 (two lanes each way), cross street |x| ≤ 3.5.
MAIN_HALF, CROSS_HALF = 2 * LANE_W, LANE_W
STOP_MAIN_X = CROSS_HALF + 2.5  # stop lines on the main road, |x|
STOP_CROSS_Y = MAIN_HALF + 2.5  # stop lines on the cross street, |y|
EXTENT = 250.0


def _crossroads_markings() -> list[Mesh]:
    box_x, box_y = (-STOP_MAIN_X, STOP_MAIN_X), (-STOP_CROSS_Y, STOP_CROSS_Y)
    e = EXTENT
    out = []
    out += _solid(0, 0.12, -e, e, MARK_YELLOW, skip=box_x) + _solid(
        0, -0.12, -e, e, MARK_YELLOW, skip=box_x
    )
    for y in (LANE_W, -LANE_W):
        out += _dashes(0, y, -e, e, MARK_WHITE, skip=box_x)
    for y in (MAIN_HALF - 0.25, -MAIN_HALF + 0.25):
        out += _solid(0, y, -e, e, MARK_WHITE, skip=(-CROSS_HALF - 3, CROSS_HALF + 3))
    out += _dashes(1, 0.0, -e, e, MARK_YELLOW, skip=box_y)
    for x in (CROSS_HALF - 0.25, -CROSS_HALF + 0.25):
        out += _solid(1, x, -e, e, MARK_WHITE, skip=(-MAIN_HALF - 3, MAIN_HALF + 3))
    w = 0.4  # stop lines across the approach lanes
    out.append(quad_z(-STOP_MAIN_X - w, -STOP_MAIN_X, -MAIN_HALF, 0, MARK_Z, "marking", MARK_WHITE))
    out.append(quad_z(STOP_MAIN_X, STOP_MAIN_X + w, 0, MAIN_HALF, MARK_Z, "marking", MARK_WHITE))
    out.append(
        quad_z(0, CROSS_HALF, -STOP_CROSS_Y - w, -STOP_CROSS_Y, MARK_Z, "marking", MARK_WHITE)
    )
    out.append(
        quad_z(-CROSS_HALF, 0, STOP_CROSS_Y, STOP_CROSS_Y + w, MARK_Z, "marking", MARK_WHITE)
    )
    for sy in (1, -1):  # zebra crossings over the cross street, stripes along its traffic
        y0, y1 = sorted((sy * (MAIN_HALF + 0.4), sy * (STOP_CROSS_Y - 0.5)))
        xs = np.arange(-3.1, 3.0, 1.0)
        y0s, y1s = [y0] * len(xs), [y1] * len(xs)
        out.append(quads_z(xs, xs + 0.5, y0s, y1s, MARK_Z, "marking", MARK_WHITE))
    for sx in (1, -1):  # and over the main road
        x0, x1 = sorted((sx * (CROSS_HALF + 0.4), sx * (STOP_MAIN_X - 0.5)))
        ys = np.arange(-6.6, 6.5, 1.0)
        x0s, x1s = [x0] * len(ys), [x1] * len(ys)
        out.append(quads_z(x0s, x1s, ys, ys + 0.5, MARK_Z, "marking", MARK_WHITE))
    return out


def _crossroads_corners(rng) -> list[Mesh]:
    out = []
    for sx in (1, -1):
        for sy in (1, -1):
            xs = sorted((sx * CROSS_HALF, sx * EXTENT))
            ys = sorted((sy * MAIN_HALF, sy * (MAIN_HALF + SIDEWALK_W)))
            out.append(_sidewalk(*xs, *ys))
            xs = sorted((sx * CROSS_HALF, sx * (CROSS_HALF + SIDEWALK_W)))
            ys = sorted((sy * (MAIN_HALF + SIDEWALK_W), sy * EXTENT))
            out.append(_sidewalk(*xs, *ys))
            setback = MAIN_HALF + SIDEWALK_W + rng.uniform(1.5, 3.0)
            row = _building_row(0, sy, CROSS_HALF + SIDEWALK_W + 1.5, EXTENT, setback, rng)
            out += [_mirror(b, sx, 1) for b in row]
            start = setback + 22.0  # the cross-street row begins behind the main-road corner block
            row = _building_row(
                0, sx, start, EXTENT, CROSS_HALF + SIDEWALK_W + rng.uniform(1.5, 3.0), rng
            )
            out += [_mirror(_swap_xy(b), 1, sy) for b in row]
            for d in np.arange(20 + rng.uniform(0, 10), EXTENT, 32.0):
                out += _street_lamp(sx * d, sy * (MAIN_HALF + 0.6), (0.0, -sy))
    return out


def _mirror(mesh: Mesh, sx: float, sy: float) -> Mesh:
    v = mesh.vertices * np.array([sx, sy, 1.0], np.float32)
    return Mesh(v, mesh.triangles, mesh.surface, mesh.albedo)


def _swap_xy(mesh: Mesh) -> Mesh:
    return Mesh(mesh.vertices[:, [1, 0, 2]].copy(), mesh.triangles, mesh.surface, mesh.albedo)


def crossroads(rng: np.random.Generator) -> Layout:
    e = EXTENT
    parts = [_ground(700.0), quad_z(-e, e, -MAIN_HALF, MAIN_HALF, 0.0, "road", ROAD_GREY)]
    parts += [
        quad_z(-CROSS_HALF, CROSS_HALF, MAIN_HALF, e, 0.0, "road", ROAD_GREY),
        quad_z(-CROSS_HALF, CROSS_HALF, -e, -MAIN_HALF, 0.0, "road", ROAD_GREY),
    ]
    parts += _crossroads_markings() + _crossroads_corners(rng)
    # Main road green, cross street red; each head stands at the near-right corner of its approach.
    parts += _traffic_light(-STOP_MAIN_X - 0.5, -MAIN_HALF - 1.0, (-1, 0), "green")
    parts += _traffic_light(STOP_MAIN_X + 0.5, MAIN_HALF + 1.0, (1, 0), "green")
    parts += _traffic_light(CROSS_HALF + 1.0, -STOP_CROSS_Y - 0.5, (0, -1), "red")
    parts += _traffic_light(-CROSS_HALF - 1.0, STOP_CROSS_Y + 0.5, (0, 1), "red")
    parts += _sign(-STOP_MAIN_X - 4.0, -MAIN_HALF - 1.2, facing_x=True)
    parts += _sign(STOP_MAIN_X + 4.0, MAIN_HALF + 1.2, facing_x=True)
    lw = LANE_W
    lanes = {
        "east_left": build_route(-e, -lw / 2, 0.0, [("line", 2 * e)]),
        "east_through": build_route(-e, -1.5 * lw, 0.0, [("line", 2 * e)]),
        "west_left": build_route(e, lw / 2, np.pi, [("line", 2 * e)]),
        "west_through": build_route(e, 1.5 * lw, np.pi, [("line", 2 * e)]),
        "north": build_route(lw / 2, -e, np.pi / 2, [("line", 2 * e)]),
        "south": build_route(-lw / 2, e, -np.pi / 2, [("line", 2 * e)]),
    }
    red = {"north": e - STOP_CROSS_Y, "south": e - STOP_CROSS_Y}
    return Layout("crossroads", concat(parts), lanes, red)


def left_turn_route(start_x: float, radius: float = 8.0) -> Route:
    """From the eastbound left-turn lane into the northbound lane of the cross street."""
    lw = LANE_W
    arc_start_x = lw / 2 - radius  # the arc ends heading north at x = +lw/2
    return build_route(
        start_x,
        -lw / 2,
        0.0,
        [
            ("line", arc_start_x - start_x),
            ("arc", radius, np.pi / 2),
            ("line", EXTENT),
        ],
    )

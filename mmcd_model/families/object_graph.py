"""Per-vehicle spatio-temporal object graphs from RGB-D, the input of the STG baseline (Gao et al.,
ICRA 2024; the MMCD paper's Table II row "STG", docs/model.md "Baselines: STG").

Each vehicle turns its own depth images into object nodes and sends its graph; the ego merges the
graphs it receives with its own in its base_link frame.

- **Detection uses the simulator's ground truth**, as a perfect detector: each depth pixel is
  back-projected with the camera's intrinsics and mount (`view_targets.intrinsics_matrix`, the
  one camera model) into the world, and the pixels whose 3D point falls inside an actor's
  ground-truth box (`/ground_truth/actors`) belong to that actor. An actor is detected when at
  least `GraphSpec.min_pixels` of the (strided) pixels agree with its box, so an occluded actor is
  not: depth decides, not the box alone. The observer's own box is skipped.
- **Node**: the actor's track id (its ground-truth id, standing in for a tracker), the frame
  offset in the window (0 = now, -1 the frame before, …), its class, 3D position (centroid of its
  agreeing depth points: the visible surface, not the box centre), size and heading (of the
  ground-truth box), and ground velocity from its positions over the window (0 at its first
  frame). Positions, sizes and headings get seeded Gaussian measurement noise
  (`GraphSpec.position_noise_m`, `size_noise_m`, `yaw_noise_rad`), drawn from (trial, frame,
  agent) so the same sample always gets the same graph.
- **Edges**: spatial within a frame (two nodes of the same frame within `spatial_radius_m`) and
  temporal along a track (a track's node at one frame to its node at the next).
- **Message**: positions, velocities and headings in the sender's base_link at the current frame,
  with the sender's pose; `serialize` packs it in a fixed little-endian layout (float16 fields,
  int16 ids, no pickle): PS is `len(serialize(graph))`.
- **Merge**: `merge` moves every received graph into the ego's base_link and adds spatial edges
  between nodes of different vehicles in the same frame.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from mmcd_data import schema
from mmcd_data.dataset.view_targets import in_boxes, intrinsics_matrix
from mmcd_data.io.text_seed import seed_from_text

CLASS_CODES = {name: i for i, name in enumerate(schema.ACTOR_CLASSES)}  # uint8 in the message
SPATIAL, TEMPORAL = 0, 1  # edge types; `merge` adds cross-vehicle edges as SPATIAL
MAGIC = b"STG1"
HEADER = struct.Struct(
    "<4sBBHHffff"
)  # magic, sender, window, nodes, edges, x, y, z, yaw of the sender
NODE_DTYPE = np.dtype(
    [
        ("track", "<i2"),
        ("frame", "i1"),
        ("cls", "u1"),
        ("position", "<f2", 3),
        ("size", "<f2", 3),
        ("yaw", "<f2"),
        ("velocity", "<f2", 2),
    ]
)
EDGE_DTYPE = np.dtype([("src", "<u2"), ("dst", "<u2"), ("type", "u1")])
AGENT_CODES = {
    name: i
    for i, name in enumerate(
        (schema.EGO, *schema.GROUND_COLLABORATORS, *schema.AERIAL_COLLABORATORS)
    )
}


@dataclass(frozen=True)
class GraphSpec:
    window: int = 4  # frames per graph (0.4 s at 10 Hz)
    min_pixels: int = 8  # strided depth pixels inside an actor's box to detect it
    pixel_stride: int = 2  # every k-th pixel in each direction (a detector's resolution)
    ground_clearance_m: float = 0.25  # points below this height (world z) are road, not objects
    spatial_radius_m: float = 30.0
    max_objects: int = 32  # per frame, nearest first: bounds the message
    position_noise_m: float = 0.15  # σ per axis
    size_noise_m: float = 0.05
    yaw_noise_rad: float = 0.03


@dataclass(frozen=True)
class View:
    """One vehicle's RGB-D observation at one frame, as a sample's meta.json and depth member give
    it."""

    pose: np.ndarray  # (4, 4) base_link → world
    camera_mount: np.ndarray  # (4, 4) optical camera → base_link
    camera: Mapping  # intrinsics {width, height, fx, fy, cx, cy}
    depth_mm: np.ndarray  # (H, W) uint16


@dataclass(frozen=True)
class Detection:
    track: int
    cls: int
    position: np.ndarray  # (3,) world
    size: np.ndarray  # (3,)
    yaw: float  # world


@dataclass(eq=False)
class ObjectGraph:
    """A graph as it travels: quantised to the message's types, so
    `deserialize(serialize(g)) == g`."""

    sender: int  # AGENT_CODES
    window: int
    sender_pose: np.ndarray  # (4,) float32 x, y, z, yaw of the sender's base_link in the world
    nodes: np.ndarray  # (N,) NODE_DTYPE, positions / velocities / yaw in the sender's base_link
    edges: np.ndarray  # (E,) EDGE_DTYPE

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, ObjectGraph)
            and (self.sender, self.window) == (other.sender, other.window)
            and np.array_equal(self.sender_pose, other.sender_pose)
            and self.nodes.tobytes() == other.nodes.tobytes()
            and self.edges.tobytes() == other.edges.tobytes()
        )


# --- detection -----------------------------------------------------------------------------------
def back_project(view: View, stride: int) -> np.ndarray:
    """(N, 3) world points of the view's valid depth pixels (every `stride`-th in each
    direction)."""
    depth = view.depth_mm[::stride, ::stride].astype(np.float64) / schema.DEPTH_MM_PER_M
    v, u = np.mgrid[0 : view.depth_mm.shape[0] : stride, 0 : view.depth_mm.shape[1] : stride]
    k = intrinsics_matrix(view.camera)
    ok = depth > 0
    z = depth[ok]
    # pixel centres, as the camera's rays are cast (mmcd_data/sim/sensors.py CameraSpec.directions)
    x = (u[ok] + 0.5 - k[0, 2]) / k[0, 0] * z
    y = (v[ok] + 0.5 - k[1, 2]) / k[1, 1] * z
    world_from_camera = np.asarray(view.pose, np.float64) @ np.asarray(
        view.camera_mount, np.float64
    )
    return np.column_stack([x, y, z]) @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]


def detect(
    view: View, actors: Sequence[Mapping], spec: GraphSpec, rng: np.random.Generator
) -> list[Detection]:
    """The actors this view's depth pixels agree with, nearest first, at most `spec.max_objects`."""
    if not actors:
        return []
    points = back_project(view, spec.pixel_stride)
    points = points[points[:, 2] >= spec.ground_clearance_m]
    origin = np.asarray(view.pose, np.float64)[:3, 3]
    own = in_boxes(origin[None], actors)[0]  # the observer's own body (its hood in its camera)
    inside = in_boxes(points, actors) & ~own[None]
    counts = inside.sum(0)
    found = []
    for m in np.flatnonzero(counts >= spec.min_pixels):
        centroid = points[inside[:, m]].mean(0)
        found.append(
            (float(np.linalg.norm(centroid - origin)), int(actors[m]["id"]), actors[m], centroid)
        )
    found.sort(key=lambda f: f[:2])
    out = []
    for _, _, box, centroid in found[: spec.max_objects]:
        out.append(
            Detection(
                int(box["id"]),
                CLASS_CODES.get(box["class"], len(CLASS_CODES)),
                centroid + rng.normal(0.0, spec.position_noise_m, 3),
                np.asarray(box["size"], np.float64) + rng.normal(0.0, spec.size_noise_m, 3),
                float(box["yaw"]) + float(rng.normal(0.0, spec.yaw_noise_rad)),
            )
        )
    return out


def noise_rng(trial_id: str, frame: int, agent: str) -> np.random.Generator:
    return np.random.default_rng(seed_from_text("stg", trial_id, frame, agent))


# --- one vehicle's graph -------------------------------------------------------------------------
def pose_xyz_yaw(pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, np.float64)
    return np.array([*pose[:3, 3], np.arctan2(pose[1, 0], pose[0, 0])], np.float32)


def planar_pose(xyz_yaw: np.ndarray) -> np.ndarray:
    """4×4 base_link → world from (x, y, z, yaw): vehicles and the UAV fly level
    (docs/generator.md §6)."""
    x, y, z, yaw = (float(v) for v in xyz_yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, z], [0, 0, 0, 1]], np.float64)


def vehicle_graph(
    agent: str,
    detections: Sequence[Sequence[Detection] | None],
    pose: np.ndarray,
    rate_hz: float,
    spec: GraphSpec,
) -> ObjectGraph:
    """The graph one vehicle sends at a frame: `detections` per frame of the window, oldest first
    (None where it has no view), `pose` its base_link → world now."""
    sender_pose = pose_xyz_yaw(pose)
    to_local = np.linalg.inv(
        planar_pose(sender_pose)
    )  # the pose as it travels, so a receiver agrees
    heading = float(sender_pose[3])
    rows, last = [], {}  # last: track → (frame offset, world position) of its previous node
    window = len(detections)
    for k, dets in enumerate(detections):
        offset = k - (window - 1)
        for d in dets or ():
            local = to_local[:3, :3] @ d.position + to_local[:3, 3]
            velocity = np.zeros(2)
            if d.track in last and last[d.track][0] == offset - 1:
                velocity = (to_local[:3, :3] @ (d.position - last[d.track][1]))[:2] * rate_hz
            last[d.track] = (offset, d.position)
            rows.append((d.track, offset, d.cls, local, d.size, _wrap(d.yaw - heading), velocity))
    nodes = np.zeros(len(rows), NODE_DTYPE)
    for i, (track, offset, cls, local, size, yaw, velocity) in enumerate(rows):
        nodes[i] = (track, offset, cls, local, size, yaw, velocity)
    return ObjectGraph(
        AGENT_CODES[agent], window, sender_pose, nodes, graph_edges(nodes, spec.spatial_radius_m)
    )


def graph_edges(nodes: np.ndarray, radius: float) -> np.ndarray:
    """Spatial edges (same frame, within `radius`, i < j) and temporal ones (a track's consecutive
    frames)."""
    pos = nodes["position"].astype(np.float64)
    edges = []
    for i in range(len(nodes)):
        for j in range(i + 1, len(nodes)):
            if nodes["frame"][i] == nodes["frame"][j]:
                if np.linalg.norm(pos[i] - pos[j]) <= radius:
                    edges.append((i, j, SPATIAL))
            elif (
                nodes["track"][i] == nodes["track"][j]
                and nodes["frame"][j] == nodes["frame"][i] + 1
            ):
                edges.append((i, j, TEMPORAL))
    return np.array(edges, EDGE_DTYPE) if edges else np.zeros(0, EDGE_DTYPE)


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


# --- the message ---------------------------------------------------------------------------------
def serialize(g: ObjectGraph) -> bytes:
    """The bytes a collaborator sends: a 26-byte header, 22 bytes per node, 5 per edge."""
    head = HEADER.pack(
        MAGIC, g.sender, g.window, len(g.nodes), len(g.edges), *(float(v) for v in g.sender_pose)
    )
    return head + g.nodes.astype(NODE_DTYPE).tobytes() + g.edges.astype(EDGE_DTYPE).tobytes()


def deserialize(data: bytes) -> ObjectGraph:
    """Inverse of `serialize`; ValueError on a message that does not fit its header."""
    if len(data) < HEADER.size:
        raise ValueError(
            f"graph message of {len(data)} bytes is shorter than its {HEADER.size}-byte header"
        )
    magic, sender, window, n, e, *pose = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ValueError(f"graph message starts with {magic!r}, not {MAGIC!r}")
    need = HEADER.size + n * NODE_DTYPE.itemsize + e * EDGE_DTYPE.itemsize
    if len(data) != need:
        raise ValueError(f"graph message of {len(data)} bytes; its header says {need}")
    nodes = np.frombuffer(data, NODE_DTYPE, n, HEADER.size).copy()
    edges = np.frombuffer(data, EDGE_DTYPE, e, HEADER.size + n * NODE_DTYPE.itemsize).copy()
    if e and (edges["src"].max() >= n or edges["dst"].max() >= n):
        raise ValueError("graph message has an edge to a node it does not hold")
    return ObjectGraph(sender, window, np.array(pose, np.float32), nodes, edges)


# --- merge in the ego frame ----------------------------------------------------------------------
@dataclass(frozen=True)
class MergedGraph:
    """Every vehicle's nodes in the ego's base_link; `owner` 0 for the ego's own nodes."""

    owner: np.ndarray  # (N,) int64 AGENT_CODES of the vehicle that saw the node
    frame: np.ndarray  # (N,) int64 offset in the window
    cls: np.ndarray  # (N,) int64
    position: np.ndarray  # (N, 3) float32, ego base_link
    size: np.ndarray  # (N, 3) float32
    yaw: np.ndarray  # (N,) float32, relative to the ego's heading
    velocity: np.ndarray  # (N, 2) float32, ego base_link axes
    edges: np.ndarray  # (E, 2) int64
    edge_type: np.ndarray  # (E,) int64 SPATIAL / TEMPORAL


def merge(graphs: Sequence[ObjectGraph], ego_pose: np.ndarray, radius: float) -> MergedGraph:
    """The ego's graph and the received ones (any order) in the ego's base_link, with spatial edges
    added between nodes of different vehicles in the same frame within `radius`."""
    ego = np.linalg.inv(planar_pose(pose_xyz_yaw(ego_pose)))
    ego_heading = float(pose_xyz_yaw(ego_pose)[3])
    parts, edges, types, base = [], [], [], 0
    for g in graphs:
        to_ego = ego @ planar_pose(g.sender_pose)
        pos = g.nodes["position"].astype(np.float64) @ to_ego[:3, :3].T + to_ego[:3, 3]
        vel = (
            np.column_stack([g.nodes["velocity"].astype(np.float64), np.zeros(len(g.nodes))])
            @ to_ego[:3, :3].T
        )
        yaw = np.array(
            [_wrap(float(y) + float(g.sender_pose[3]) - ego_heading) for y in g.nodes["yaw"]]
        )
        parts.append(
            (
                np.full(len(g.nodes), g.sender),
                g.nodes["frame"],
                g.nodes["cls"],
                pos,
                g.nodes["size"],
                yaw,
                vel[:, :2],
            )
        )
        edges.append(np.column_stack([g.edges["src"], g.edges["dst"]]).astype(np.int64) + base)
        types.append(g.edges["type"].astype(np.int64))
        base += len(g.nodes)
    if not parts:
        return _empty_merged()
    owner, frame, cls, pos, size, yaw, vel = (np.concatenate(p) for p in zip(*parts))
    cross = [
        (i, j)
        for i in range(len(owner))
        for j in range(i + 1, len(owner))
        if owner[i] != owner[j]
        and frame[i] == frame[j]
        and np.linalg.norm(pos[i] - pos[j]) <= radius
    ]
    edges.append(np.array(cross, np.int64).reshape(-1, 2))
    types.append(np.full(len(cross), SPATIAL, np.int64))
    return MergedGraph(
        owner.astype(np.int64),
        frame.astype(np.int64),
        cls.astype(np.int64),
        pos.astype(np.float32),
        size.astype(np.float32),
        yaw.astype(np.float32),
        vel.astype(np.float32),
        np.concatenate(edges),
        np.concatenate(types),
    )


def _empty_merged() -> MergedGraph:
    z = np.zeros(0, np.int64)
    return MergedGraph(
        z,
        z,
        z,
        np.zeros((0, 3), np.float32),
        np.zeros((0, 3), np.float32),
        np.zeros(0, np.float32),
        np.zeros((0, 2), np.float32),
        np.zeros((0, 2), np.int64),
        z,
    )


def actors_by_time(trial_path) -> dict[int, list[dict]]:
    """Frame time → every actor's ground-truth box, from a canonical trial (schema.TOPIC_ACTORS);
    empty for a source without the ground truth."""
    from mmcd_data.mcap.trial_io import read_recording  # the MCAP reader only where trials are read

    return {s.t_ns: list(s.value.get("actors", [])) for s in read_recording(trial_path).actors}

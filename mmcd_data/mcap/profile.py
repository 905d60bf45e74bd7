"""The bottom of our MCAP trial profile (docs/data-contract.md §2), shared by the writer, the
reader, the check and the in-memory read-back: schemas, channel layout, message encoders and
decoders, and `SourceChunks` (what the reader saw of a source, for the writer to reuse).

Camera, calibration, LiDAR and transforms use the Foxglove protobuf schemas so Foxglove Studio
opens a trial as is; the action, per-agent state and hazard ground truth are JSON with a JSON
schema (encoding `jsonschema`), which Studio also plots.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.records import Chunk
from mcap_protobuf.schema import build_file_descriptor_set

from mmcd_data import __version__, schema
from mmcd_data.geometry.quaternion import pose_from, remember, split_pose
from mmcd_data.io.strict_json import encode_json  # noqa: F401 (the profile's JSON messages)
from mmcd_data.recording.validate import unit_quaternion
from mmcd_data.trial import CameraIntrinsics

# A fixed library string (no per-machine or per-run text) keeps files byte-identical.
LIBRARY = f"mmcd-data/{__version__}"

# Channel kinds, in the order they are registered and written within a frame.
CAMERA, CALIBRATION, LIDAR, STATE, TF, ACTION, HAZARD, ACTORS, SCENE = (
    "camera",
    "calibration",
    "lidar",
    "state",
    "tf",
    "action",
    "hazard",
    "actors",
    "scene",
)
# Optional, written after an agent's LiDAR only when the trial has depth, so a trial without it
# keeps the channel ids and bytes it had before depth existed.
DEPTH = "depth"
AGENT_TOPICS = {
    CAMERA: schema.TOPIC_CAMERA,
    CALIBRATION: schema.TOPIC_CALIBRATION,
    LIDAR: schema.TOPIC_LIDAR,
    STATE: schema.TOPIC_STATE,
    DEPTH: schema.TOPIC_DEPTH,
}
GLOBAL_TOPICS = {
    TF: schema.TOPIC_TF,
    ACTION: schema.TOPIC_ACTION,
    HAZARD: schema.TOPIC_HAZARD,
    ACTORS: schema.TOPIC_ACTORS,
    SCENE: schema.TOPIC_SCENE,
}
PROTOBUF_CLASSES = {
    CAMERA: CompressedImage,
    CALIBRATION: CameraCalibration,
    LIDAR: PointCloud,
    TF: FrameTransforms,
    SCENE: SceneUpdate,
    DEPTH: RawImage,
}

_NUMBER = {"type": "number"}
_NULLABLE_NUMBER = {"type": ["number", "null"]}
JSON_SCHEMAS: dict[str, tuple[str, dict]] = {
    ACTION: (
        "mmcd.Action",
        {
            "title": "mmcd.Action",
            "type": "object",
            "description": "The ego's action at a frame; brake is the 0/1 label, brake_raw the "
            "continuous value it came from; ttc_s and cause are the expert's inputs.",
            "properties": {
                "brake": {"type": "integer"},
                "throttle": _NUMBER,
                "steer": _NUMBER,
                "speed": _NUMBER,
                "brake_raw": _NULLABLE_NUMBER,
                "ttc_s": _NULLABLE_NUMBER,
                "cause": {"type": ["string", "integer", "null"]},
            },
            "required": list(schema.ACTION_KEYS),
            "additionalProperties": True,
        },
    ),
    STATE: (
        "mmcd.AgentState",
        {
            "title": "mmcd.AgentState",
            "type": "object",
            "properties": {"speed": _NUMBER},
            "required": ["speed"],
        },
    ),
    HAZARD: (
        "mmcd.HazardVisibility",
        {
            "title": "mmcd.HazardVisibility",
            "type": "object",
            "description": "Per agent, LiDAR returns and camera pixels on the hazard actor.",
            "properties": {"actor": {}, "agents": {"type": "object"}},
            "additionalProperties": True,
        },
    ),
    ACTORS: (
        "mmcd.GroundTruthActors",
        {
            "title": "mmcd.GroundTruthActors",
            "type": "object",
            "description": "Every actor's box in the world frame (centre, size l/w/h, "
            "yaw about +z) and velocity; hazard is the id of the hazard actor or null.",
            "properties": {
                "hazard": {"type": ["integer", "null"]},
                "actors": {
                    "type": "array",
                    "items": {
                        "type": "object",
                        "required": ["id", "class", "center", "size", "yaw", "velocity"],
                        "properties": {
                            "id": {"type": "integer"},
                            "class": {"type": "string"},
                            "center": {"type": "array", "items": _NUMBER},
                            "size": {"type": "array", "items": _NUMBER},
                            "yaw": _NUMBER,
                            "velocity": {"type": "array", "items": _NUMBER},
                        },
                    },
                },
            },
            "required": ["hazard", "actors"],
        },
    ),
}
LIDAR_FIELDS = tuple(
    (name, 4 * i, PackedElementField.FLOAT32) for i, name in enumerate(schema.LIDAR_COLUMNS)
)
LIDAR_STRIDE = 4 * len(schema.LIDAR_COLUMNS)


def schema_record(kind: str) -> tuple[str, str, bytes]:
    """(name, encoding, data) of the MCAP Schema record for a channel kind."""
    if kind in PROTOBUF_CLASSES:
        cls = PROTOBUF_CLASSES[kind]
        fds = build_file_descriptor_set(cls).SerializeToString(deterministic=True)
        return cls.DESCRIPTOR.full_name, "protobuf", fds
    name, body = JSON_SCHEMAS[kind]
    return name, "jsonschema", json.dumps(body, sort_keys=True).encode()


def message_encoding(kind: str) -> str:
    return "protobuf" if kind in PROTOBUF_CLASSES else "json"


def parse_topic(topic: str) -> tuple[str | None, str | None]:
    """'/cav1/lidar' → ('cav1', 'lidar'); '/tf' → (None, 'tf'); unknown → (None, None)."""
    for kind, template in GLOBAL_TOPICS.items():
        if topic == template:
            return None, kind
    head, _, _ = topic.strip("/").partition("/")
    if schema.is_agent(head):
        for kind, template in AGENT_TOPICS.items():
            if topic == schema.topic(template, head):
                return head, kind
    return None, None


# --- JSON ----------------------------------------------------------------------------------------
# --- protobuf encoders ---------------------------------------------------------------------------
def _stamp(msg, t_ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(t_ns), 1_000_000_000)


def encode_image(agent: str, t_ns: int, jpeg: bytes) -> bytes:
    msg = CompressedImage(
        frame_id=schema.topic(schema.FRAME_CAMERA, agent), data=bytes(jpeg), format="jpeg"
    )
    _stamp(msg, t_ns)
    return msg.SerializeToString(deterministic=True)


def encode_calibration(agent: str, t_ns: int, cam: CameraIntrinsics) -> bytes:
    msg = CameraCalibration(
        frame_id=schema.topic(schema.FRAME_CAMERA, agent),
        width=cam.width,
        height=cam.height,
        distortion_model="plumb_bob",
        D=[0.0] * 5,
        K=[cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1],
        R=[1, 0, 0, 0, 1, 0, 0, 0, 1],
        P=[cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0],
    )
    _stamp(msg, t_ns)
    return msg.SerializeToString(deterministic=True)


def encode_lidar(agent: str, t_ns: int, points: np.ndarray) -> bytes:
    points = np.asarray(points)
    if (
        points.ndim != 2
        or points.shape[1] != LIDAR_STRIDE // 4
        or points.dtype != schema.LIDAR_DTYPE
    ):
        raise ValueError(f"{agent} LiDAR must be (N, 4) float32, got {points.shape} {points.dtype}")
    msg = PointCloud(
        frame_id=schema.topic(schema.FRAME_LIDAR, agent),
        point_stride=LIDAR_STRIDE,
        data=np.ascontiguousarray(points, dtype=schema.LIDAR_DTYPE).tobytes(),
    )
    msg.pose.orientation.w = 1.0
    msg.fields.extend(PackedElementField(name=n, offset=o, type=t) for n, o, t in LIDAR_FIELDS)
    _stamp(msg, t_ns)
    return msg.SerializeToString(deterministic=True)


def encode_depth(agent: str, t_ns: int, depth_mm: np.ndarray) -> bytes:
    """(H, W) uint16 mm → foxglove.RawImage 16UC1, little-endian rows (step = 2·W), in the camera's
    optical frame (the depth is registered to the front camera)."""
    depth_mm = np.asarray(depth_mm)
    if depth_mm.ndim != 2 or depth_mm.dtype.kind != "u" or depth_mm.dtype.itemsize != 2:
        raise ValueError(
            f"{agent} depth must be (H, W) uint16, got {depth_mm.shape} {depth_mm.dtype}"
        )
    h, w = depth_mm.shape
    msg = RawImage(
        frame_id=schema.topic(schema.FRAME_CAMERA, agent),
        width=w,
        height=h,
        encoding=schema.DEPTH_ENCODING,
        step=2 * w,
        data=np.ascontiguousarray(depth_mm, dtype=schema.DEPTH_DTYPE).tobytes(),
    )
    _stamp(msg, t_ns)
    return msg.SerializeToString(deterministic=True)


def decode_depth(data: bytes) -> np.ndarray:
    """foxglove.RawImage 16UC1 → (H, W) uint16 mm (read-only view of the message's bytes)."""
    msg = RawImage.FromString(data)
    if msg.encoding != schema.DEPTH_ENCODING:
        raise ValueError(f"depth RawImage encoding {msg.encoding!r} is not {schema.DEPTH_ENCODING}")
    h, w, pixels = int(msg.height), int(msg.width), msg.data
    if h == 0 or w == 0 or msg.step != 2 * w or len(pixels) != h * msg.step:
        raise ValueError(
            f"depth RawImage {w}x{h} step {msg.step} does not fit its {len(pixels)} data bytes"
        )
    return np.frombuffer(pixels, dtype=schema.DEPTH_DTYPE).reshape(h, w)


def add_transform(
    msg: FrameTransforms,
    t_ns: int,
    parent: str,
    child: str,
    pose: np.ndarray,
    known: dict[bytes, np.ndarray] | None = None,
) -> None:
    translation, quat = split_pose(pose, known)
    tf = msg.transforms.add(parent_frame_id=parent, child_frame_id=child)
    _stamp(tf, t_ns)
    tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in translation)
    tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = (float(v) for v in quat)


# --- decoders (raise ValueError; the reader turns it into DataError naming the file) -------------
HAZARD_RGBA = (1.0, 0.1, 0.1, 0.6)
ACTOR_RGBA = (0.6, 0.6, 0.65, 0.25)


def encode_scene(t_ns: int, actors: dict) -> bytes:
    """The ground-truth actors as a foxglove.SceneUpdate in `world`: one cube per actor, the
    hazard's red and labelled, so Foxglove's 3D panel draws the boxes (a view of TOPIC_ACTORS;
    readers take the boxes from that topic, not from this one)."""
    msg = SceneUpdate()
    entity = msg.entities.add(frame_id=schema.FRAME_WORLD, id="actors")
    _stamp(entity, t_ns)
    for a in actors.get("actors", []):
        hazard = a["id"] == actors.get("hazard")
        cube = entity.cubes.add()
        _box_pose(cube.pose, a)
        cube.size.x, cube.size.y, cube.size.z = (float(v) for v in a["size"])
        cube.color.r, cube.color.g, cube.color.b, cube.color.a = (
            HAZARD_RGBA if hazard else ACTOR_RGBA
        )
        if hazard:
            text = entity.texts.add(
                billboard=True,
                font_size=14.0,
                scale_invariant=True,
                text=f"hazard {a['id']} ({a['class']})",
            )
            _box_pose(text.pose, a)
            text.pose.position.z += float(a["size"][2]) / 2 + 0.5
            text.color.r, text.color.g, text.color.b, text.color.a = 1.0, 0.1, 0.1, 1.0
    return msg.SerializeToString(deterministic=True)


def _box_pose(pose, box: dict) -> None:
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in box["center"])
    half = float(box["yaw"]) / 2
    pose.orientation.z, pose.orientation.w = math.sin(half), math.cos(half)


def decode_lidar(data: bytes) -> np.ndarray:
    msg = PointCloud.FromString(data)
    layout = tuple((f.name, f.offset, f.type) for f in msg.fields)
    if layout != LIDAR_FIELDS or msg.point_stride != LIDAR_STRIDE:
        raise ValueError(
            f"PointCloud layout {layout} stride {msg.point_stride} "
            "is not x,y,z,intensity float32 stride 16"
        )
    points = msg.data  # each attribute read copies the payload out of the message: read it once
    if len(points) % LIDAR_STRIDE:
        raise ValueError(f"PointCloud data of {len(points)} bytes is not a multiple of the stride")
    # a read-only view of those bytes, no further copy: a stage that changes points makes
    # a new array
    return np.frombuffer(points, dtype=schema.LIDAR_DTYPE).reshape(-1, 4)


def decode_image(data: bytes) -> bytes:
    msg = CompressedImage.FromString(data)
    if msg.format.lower() not in ("jpeg", "jpg"):
        raise ValueError(f"CompressedImage format {msg.format!r} is not jpeg")
    return bytes(msg.data)


def decode_calibration(data: bytes) -> CameraIntrinsics:
    msg = CameraCalibration.FromString(data)
    if len(msg.K) != 9:
        raise ValueError(f"CameraCalibration K has {len(msg.K)} values, expected 9")
    k = msg.K
    return CameraIntrinsics(int(msg.width), int(msg.height), k[0], k[4], k[2], k[5])


def decode_transforms(
    data: bytes, known: dict[bytes, np.ndarray] | None = None, normalised: list[float] | None = None
) -> list[tuple[str, str, np.ndarray]]:
    """(parent, child, pose) of each transform; `known` collects pose bytes → quaternion. A
    quaternion far from unit norm raises ValueError; one a little off is normalised and its offset
    appended to `normalised` (mmcd_data/recording/validate.py `unit_quaternion`)."""
    out = []
    for tf in FrameTransforms.FromString(data).transforms:
        t, q = tf.translation, tf.rotation
        quat = (q.x, q.y, q.z, q.w)
        try:
            off = unit_quaternion(quat)[1]
        except ValueError as e:
            raise ValueError(f"transform {tf.parent_frame_id} → {tf.child_frame_id}: {e}") from None
        if off and normalised is not None:
            normalised.append(off)
        pose = pose_from((t.x, t.y, t.z), quat)
        if known is not None:
            remember(known, pose, quat)
        out.append((tf.parent_frame_id, tf.child_frame_id, pose))
    return out


def decode_json(data: bytes) -> Any:
    return json.loads(data)


class SourceChunks:
    """What a reader saw of a source MCAP in our profile, for writing its trial again: each chunk's
    uncompressed content → the chunk (compressed bytes, CRC), and each decoded pose's matrix
    bytes → the quaternion it came from (mmcd_data/geometry/quaternion.py)."""

    def __init__(self) -> None:
        self._by_size: dict[int, list[tuple[bytes, Chunk]]] = {}
        self.quaternions: dict[bytes, np.ndarray] = {}

    def add(self, chunk: Chunk, content: bytes) -> None:
        self._by_size.setdefault(len(content), []).append((content, chunk))

    def find(self, content: bytes) -> Chunk | None:
        for known, chunk in self._by_size.get(len(content), ()):
            if known == content:
                return chunk
        return None

    def __len__(self) -> int:
        return sum(len(v) for v in self._by_size.values())

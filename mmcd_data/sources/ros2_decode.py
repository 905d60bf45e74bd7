"""Decoded ROS 2 messages (mcap-ros2-support objects) → our values.

Fields read, per type:
- sensor_msgs/Image: height, width, step, encoding (bgra8, bgr8, rgba8, rgb8, mono8), is_bigendian
  (irrelevant for 8-bit), data → re-encoded as JPEG (sources/jpeg.py);
- sensor_msgs/Image of a depth camera: encoding 32FC1 (metres) or 16UC1 (mm), is_bigendian,
  step, data → (H, W) uint16 mm;
- sensor_msgs/CompressedImage: format, data → kept as is when JPEG, else decoded and re-encoded;
- sensor_msgs/PointCloud2: fields (name, offset, datatype, count), is_bigendian, point_step,
  row_step, height, width, data, is_dense → (N, 4) float32 x, y, z, intensity; when is_dense is
  false the message declares invalid points may be present, and non-finite points are dropped;
  a cloud of CARLA's semantic LiDAR (SEMANTIC_LIDAR_FIELDS, no intensity) is told apart
  (`is_semantic_cloud`) so the adapter can ignore it;
- sensor_msgs/CameraInfo: width, height, k → CameraIntrinsics;
- nav_msgs/Odometry: pose.pose (position, orientation) → pose; twist.twist.linear → speed;
  (every position and quaternion through `checked_pose`: finite, quaternion of unit norm);
- tf2_msgs/TFMessage: transforms[].header.frame_id, child_frame_id, header.stamp, transform;
- carla_msgs/CarlaEgoVehicleStatus: velocity, control.{brake, throttle, steer};
- carla_msgs/CarlaEgoVehicleControl: brake, throttle, steer;
- derived_object_msgs/ObjectArray: header.frame_id (map or world), objects[].{header.frame_id,
  id, classification, pose, twist.linear, shape.type, shape.dimensions} → `ObjectBox` per car or
  truck (OBJECT_CLASSES; other classes are skipped unread), then `actors_message`: the
  schema.TOPIC_ACTORS dict (box centre, size l/w/h, yaw about +z, velocity, in the world frame).
Each decoder raises ValueError with the reason; the adapter turns it into DataError naming file
and topic, or, for an optional topic (a depth camera, the objects), into a note leaving that topic
out of the trial (sources/ros2_optional.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from mmcd_data import schema
from mmcd_data.geometry.quaternion import pose_from
from mmcd_data.recording.validate import MAX_SPEED_MS, decode_image, unit_quaternion
from mmcd_data.sources.jpeg import encode_jpeg
from mmcd_data.sources.topic_map import WORLD_FRAMES
from mmcd_data.trial import CameraIntrinsics

NS_PER_S = 1_000_000_000
# sensor_msgs/PointField datatype → numpy type
POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_CHANNELS = {"bgra8": 4, "rgba8": 4, "bgr8": 3, "rgb8": 3, "mono8": 1}
# derived_object_msgs/Object.classification (astuff_sensor_msgs) → schema.ACTOR_CLASSES. The
# contract's actors are vehicles of those classes: CAR (6) is a car, TRUCK (7) a truck, and
# OTHER_VEHICLE (9), a vehicle of no listed type, a car. PEDESTRIAN (4), BIKE (5), MOTORCYCLE (8),
# the UNKNOWN codes (0–3), BARRIER (10) and SIGN (11) have no class there and are skipped.
OBJECT_CLASSES = {6: "car", 7: "truck", 9: "car"}
SOLID_PRIMITIVE_BOX = 1  # shape_msgs/SolidPrimitive.BOX: dimensions are the x, y, z sides
# No road vehicle's side is longer: a box beyond it is a unit mix-up (centimetres), not a vehicle.
MAX_BOX_SIDE_M = 50.0
_TO_BGR = {
    "bgra8": cv2.COLOR_BGRA2BGR,
    "rgba8": cv2.COLOR_RGBA2BGR,
    "rgb8": cv2.COLOR_RGB2BGR,
    "mono8": cv2.COLOR_GRAY2BGR,
}


def stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * NS_PER_S + int(header.stamp.nanosec)


def image_to_jpeg(msg: Any) -> bytes:
    """sensor_msgs/Image (carla-ros-bridge publishes bgra8) → JPEG bytes."""
    enc = msg.encoding.lower()
    if enc not in _CHANNELS:
        raise ValueError(
            f"image encoding {msg.encoding!r} not supported (expected one of "
            f"{', '.join(_CHANNELS)})"
        )
    h, w, step, ch = int(msg.height), int(msg.width), int(msg.step), _CHANNELS[enc]
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if h == 0 or w == 0 or step < w * ch or len(data) < h * step:
        raise ValueError(f"image {w}x{h} step {step} {enc} does not fit its {len(data)} data bytes")
    pixels = data[: h * step].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    bgr = pixels if enc == "bgr8" else cv2.cvtColor(pixels, _TO_BGR[enc])
    return encode_jpeg(np.ascontiguousarray(bgr))


def depth_image_mm(msg: Any) -> np.ndarray:
    """sensor_msgs/Image of a depth camera → (H, W) uint16 mm (schema.DEPTH_ENCODING), by REP 118:
    32FC1 is metres (carla-ros-bridge's depth camera), 16UC1 millimetres; a NaN, infinite,
    non-positive or out-of-range (> 65.535 m) pixel becomes 0, REP 118's "no return"."""
    enc, big = msg.encoding.upper(), bool(msg.is_bigendian)
    dtypes = {
        "32FC1": np.dtype(">f4" if big else "<f4"),
        "16UC1": np.dtype(">u2" if big else "<u2"),
    }
    if enc not in dtypes:
        raise ValueError(
            f"depth image encoding {msg.encoding!r} not supported "
            "(expected 32FC1 metres or 16UC1 mm)"
        )
    dtype = dtypes[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = bytes(msg.data)
    if h == 0 or w == 0 or step < w * dtype.itemsize or len(data) < h * step:
        raise ValueError(
            f"depth image {w}x{h} step {step} {enc} does not fit its {len(data)} data bytes"
        )
    rows = np.frombuffer(data[: h * step], np.uint8).reshape(h, step)[:, : w * dtype.itemsize]
    values = np.ascontiguousarray(rows).view(dtype).reshape(h, w)
    if enc == "16UC1":
        return values.astype(schema.DEPTH_DTYPE)
    with np.errstate(invalid="ignore"):
        mm = np.rint(values.astype(np.float64) * schema.DEPTH_MM_PER_M)
        ok = np.isfinite(mm) & (mm > 0) & (mm <= np.iinfo(np.uint16).max)
    return np.where(ok, mm, 0).astype(schema.DEPTH_DTYPE)


def compressed_to_jpeg(msg: Any) -> bytes:
    """sensor_msgs/CompressedImage → JPEG bytes (JPEG kept byte for byte)."""
    data = bytes(msg.data)
    if "jpeg" in msg.format.lower() or "jpg" in msg.format.lower():
        if not data.startswith(b"\xff\xd8"):
            raise ValueError(f"CompressedImage says {msg.format!r} but the data is not JPEG")
        return data
    img, noise = decode_image(data)
    if img is None:
        raise ValueError(
            f"CompressedImage of format {msg.format!r} cannot be decoded "
            f"({noise or 'OpenCV returned nothing'})"
        )
    return encode_jpeg(img)


# CARLA's semantic LiDAR (sensor.lidar.ray_cast_semantic) as carla-ros-bridge publishes it
# (carla_ros_bridge/semantic_lidar.py): x, y, z, CosAngle, ObjIdx, ObjTag, and no intensity.
SEMANTIC_LIDAR_FIELDS = ("CosAngle", "ObjIdx", "ObjTag")


def is_semantic_cloud(msg: Any) -> bool:
    """A PointCloud2 of CARLA's semantic LiDAR: a semantic field and no intensity. It is not a
    LiDAR of the contract (x, y, z, intensity), so the adapter ignores it with a note."""
    names = {f.name for f in msg.fields}
    return "intensity" not in names and bool(names & set(SEMANTIC_LIDAR_FIELDS))


def pointcloud_to_xyzi(msg: Any) -> np.ndarray:
    """sensor_msgs/PointCloud2 → (N, 4) float32 x, y, z, intensity, by field offset and datatype."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in schema.LIDAR_COLUMNS if n not in fields]
    if missing:
        raise ValueError(
            f"PointCloud2 lacks field(s) {', '.join(missing)} (has {', '.join(fields) or 'none'})"
        )
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for n in schema.LIDAR_COLUMNS:
        f = fields[n]
        if f.datatype not in POINTFIELD_DTYPES:
            raise ValueError(f"PointCloud2 field {n} has unknown datatype {f.datatype}")
        names.append(n)
        formats.append(order + POINTFIELD_DTYPES[f.datatype])
        offsets.append(int(f.offset))
    step, width, height = int(msg.point_step), int(msg.width), int(msg.height)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    data = bytes(msg.data)
    row_step = int(msg.row_step) or width * step
    if step <= 0 or row_step < width * step or len(data) < height * row_step:
        raise ValueError(
            f"PointCloud2 {width}x{height} point_step {step} row_step {row_step} "
            f"does not fit its {len(data)} data bytes"
        )
    rows = np.frombuffer(data[: height * row_step], dtype=np.uint8).reshape(height, row_step)[
        :, : width * step
    ]
    structured = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    points = np.stack([structured[n].astype(np.float32) for n in names], axis=1)
    if not msg.is_dense:
        points = points[np.isfinite(points).all(axis=1)]
    return np.ascontiguousarray(points, dtype=schema.LIDAR_DTYPE)


def camera_info(msg: Any) -> CameraIntrinsics:
    k = list(msg.k)
    if len(k) != 9 or k[0] <= 0 or k[4] <= 0:
        raise ValueError(f"CameraInfo k = {k} is not a pinhole matrix")
    return CameraIntrinsics(
        int(msg.width), int(msg.height), float(k[0]), float(k[4]), float(k[2]), float(k[5])
    )


def checked_pose(translation: tuple, quat: tuple, what: str, normalised: list[float]) -> np.ndarray:
    """A pose from ROS translation + quaternion after the shared checks
    (mmcd_data/recording/validate.py):
    a non-finite value or a quaternion far from unit norm raises ValueError naming `what`; one a
    little off is normalised and its offset appended to `normalised` (the adapter notes it)."""
    if not np.isfinite(np.asarray(translation, dtype=np.float64)).all():
        raise ValueError(f"{what}: translation {tuple(translation)} is not finite")
    try:
        unit, off = unit_quaternion(quat)
    except ValueError as e:
        raise ValueError(f"{what}: {e}") from None
    if off:
        normalised.append(off)
    return pose_from(translation, unit)


def ros_pose(pose: Any, what: str, normalised: list[float]) -> np.ndarray:
    p, q = pose.position, pose.orientation
    return checked_pose((p.x, p.y, p.z), (q.x, q.y, q.z, q.w), what, normalised)


def odometry(msg: Any, normalised: list[float]) -> tuple[np.ndarray, float]:
    """nav_msgs/Odometry → (pose base → world, speed m/s)."""
    v = msg.twist.twist.linear
    return ros_pose(msg.pose.pose, "odometry pose", normalised), float(
        np.linalg.norm([v.x, v.y, v.z])
    )


def tf_transforms(msg: Any, normalised: list[float]) -> list[tuple[int, str, str, np.ndarray]]:
    """tf2_msgs/TFMessage → [(stamp ns, parent, child, 4×4 child → parent)]."""
    out = []
    for tf in msg.transforms:
        t, q = tf.transform.translation, tf.transform.rotation
        parent, child = tf.header.frame_id.lstrip("/"), tf.child_frame_id.lstrip("/")
        out.append(
            (
                stamp_ns(tf.header),
                parent,
                child,
                checked_pose(
                    (t.x, t.y, t.z),
                    (q.x, q.y, q.z, q.w),
                    f"transform {parent} → {child}",
                    normalised,
                ),
            )
        )
    return out


def action_from_control(control: Any, threshold: float) -> dict[str, Any]:
    raw = float(control.brake)
    return {
        "brake": int(raw >= threshold),
        "brake_raw": raw,
        "throttle": float(control.throttle),
        "steer": float(control.steer),
    }


def action_from_status(msg: Any, threshold: float) -> dict[str, Any]:
    """CarlaEgoVehicleStatus: the control CARLA applied this tick, and the speed."""
    action = action_from_control(msg.control, threshold)
    action["speed"] = float(msg.velocity)
    return action


@dataclass(frozen=True)
class ObjectBox:
    """One vehicle of a derived_object_msgs/ObjectArray, as published (the adapter converts
    `pose` and `velocity` of a left-handed bag before `actors_message`)."""

    id: int
    cls: str  # one of schema.ACTOR_CLASSES
    pose: np.ndarray  # 4×4 object → world, at the place `objects_pose` says (bottom or centre)
    size: tuple[float, float, float]  # the box's x, y, z sides: length, width, height
    velocity: np.ndarray  # (3,) world-frame linear velocity, m/s


def _finite(values: Any, what: str) -> list[float]:
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise ValueError(f"{what} {values!r} is not numbers") from None
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} {tuple(out)} is not finite")
    return out


def _world_frame(frame_id: str, what: str, allow_empty: bool = False) -> None:
    frame = frame_id.lstrip("/")
    if frame not in WORLD_FRAMES and not (allow_empty and frame == ""):
        raise ValueError(
            f"{what} {frame_id!r} is not a world frame ({' or '.join(WORLD_FRAMES)}): "
            "the boxes cannot be placed"
        )


def object_boxes(msg: Any, normalised: list[float]) -> list[ObjectBox]:
    """derived_object_msgs/ObjectArray → its cars and trucks. Every number read is checked: a
    pose through `checked_pose`, the velocity finite and within ±MAX_SPEED_MS, the shape a BOX of
    three finite sides in (0, MAX_BOX_SIDE_M]; ids unique. Raises ValueError naming the field."""
    _world_frame(msg.header.frame_id, "header.frame_id")
    out: list[ObjectBox] = []
    seen: set[int] = set()
    for k, obj in enumerate(msg.objects):
        cls = OBJECT_CLASSES.get(int(obj.classification))
        if cls is None:
            continue
        oid = int(obj.id)
        what = f"objects[{k}] (id {oid})"
        if oid in seen:
            raise ValueError(f"{what}: id {oid} is listed twice")
        seen.add(oid)
        _world_frame(obj.header.frame_id, f"{what} header.frame_id", allow_empty=True)
        pose = ros_pose(obj.pose, f"{what} pose", normalised)
        velocity = _finite(
            (obj.twist.linear.x, obj.twist.linear.y, obj.twist.linear.z), f"{what} twist.linear"
        )
        if math.hypot(*velocity) > MAX_SPEED_MS:
            raise ValueError(
                f"{what} twist.linear {tuple(velocity)}: faster than {MAX_SPEED_MS} m/s"
            )
        if int(obj.shape.type) != SOLID_PRIMITIVE_BOX:
            raise ValueError(
                f"{what} shape.type {int(obj.shape.type)} is not BOX ({SOLID_PRIMITIVE_BOX}): "
                "a vehicle needs a box"
            )
        dims = _finite(obj.shape.dimensions, f"{what} shape.dimensions")
        if len(dims) != 3:
            raise ValueError(
                f"{what} shape.dimensions {tuple(dims)} has {len(dims)} value(s); a BOX has 3 "
                "(x, y, z sides)"
            )
        if not all(0.0 < d <= MAX_BOX_SIDE_M for d in dims):
            raise ValueError(
                f"{what} shape.dimensions {tuple(dims)}: a side is outside (0, {MAX_BOX_SIDE_M}] m"
            )
        out.append(ObjectBox(oid, cls, pose, (dims[0], dims[1], dims[2]), np.array(velocity)))
    return out


def actors_message(boxes: list[ObjectBox], objects_pose: str) -> dict[str, Any]:
    """The schema.TOPIC_ACTORS dict of one ObjectArray: no hazard (the bridge knows none), per
    vehicle the box centre (the pose, or with `objects_pose` "bottom" half the height up the
    object's z axis, as carla-ros-bridge's own markers place it), size, yaw about +z from the
    orientation and velocity, in the world frame, right-handed."""
    actors = []
    for b in boxes:
        rotation, position = b.pose[:3, :3], b.pose[:3, 3]
        lift = b.size[2] / 2 if objects_pose == "bottom" else 0.0
        centre = position + rotation[:, 2] * lift
        actors.append(
            {
                "id": b.id,
                "class": b.cls,
                "center": [float(v) for v in centre],
                "size": [float(v) for v in b.size],
                "yaw": float(math.atan2(rotation[1, 0], rotation[0, 0])),
                "velocity": [float(v) for v in b.velocity],
            }
        )
    return {"hazard": None, "actors": actors}

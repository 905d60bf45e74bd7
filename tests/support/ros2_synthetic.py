"""A carla-ros-bridge-like ROS 2 bag written with mcap_ros2.writer and the real message
definitions (mmcd_data/sources/ros_msgdefs.py): two vehicles, known world landmarks seen by both
LiDARs, so a reader can check poses, mounts and handedness against ground truth; optionally the
bridge's `/carla/objects` (derived_object_msgs/ObjectArray) with the boxes of `object_truth`, a
depth camera of the camera's size (registered) or of its own size, calibration and mount (a
fronto-parallel plane at `DEPTH_PLANE_M` + frame metres, so its registration is known), and a
semantic LiDAR (CARLA's fields, no intensity)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from mcap_ros2.writer import Writer

from mmcd_data.geometry.quaternion import pose_from_xyz_yaw, split_pose
from mmcd_data.sources import handedness
from mmcd_data.sources.ros_msgdefs import full_definition, ros_type

SIM_T0_NS = 1_000_000_000
LOG_T0_NS = 1_700_000_000_000_000_000  # log (wall) time differs from the header (sim) stamps
PERIOD_NS = 100_000_000
LANDMARKS = np.array([[25.0, 3.0, 0.5], [18.0, -2.0, 1.0], [40.0, 8.0, 0.2]])  # world, right-handed
EGO_MOUNT = pose_from_xyz_yaw(0.2, 0.0, 2.4, 0.0)
CAV_MOUNT = pose_from_xyz_yaw(0.0, 0.0, 2.0, np.radians(-90.0))
BRAKE_RAW = (0.0, 0.1, 0.8, 1.0, 0.3)
OBJECTS_TOPIC = "/carla/objects"
CAR_SIZE = (4.6, 2.0, 1.5)
TRUCK_SIZE = (8.0, 2.6, 3.2)
# A truck parked on a slope (yaw 20°, nose 4° down) whose box holds the landmark (25, 3, 0.5):
# one return of each LiDAR falls inside it.
PARKED_TRUCK = pose_from_xyz_yaw(25.0, 3.0, 0.0, np.radians(20.0)) @ np.array(
    [
        [np.cos(np.radians(4.0)), 0, np.sin(np.radians(4.0)), 0],
        [0, 1, 0, 0],
        [-np.sin(np.radians(4.0)), 0, np.cos(np.radians(4.0)), 0],
        [0, 0, 0, 1],
    ]
)
# derived_object_msgs/Object.classification codes
CLASS_PEDESTRIAN, CLASS_CAR, CLASS_TRUCK, CLASS_OTHER_VEHICLE = 4, 6, 7, 9
CAMERA_SIZE = (32, 24)  # the default camera's width, height
# A camera's optical frame (z forward, x right, y down) → its body frame (x forward, y left, z up):
# carla-ros-bridge publishes a camera's transform already turned to the optical frame.
OPTICAL_TO_BODY = np.array(
    [[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=np.float64
)
CAMERA_MOUNT = pose_from_xyz_yaw(1.0, 0.0, 1.8, 0.0) @ OPTICAL_TO_BODY  # rgb_front, optical
DEPTH_BEHIND_MOUNT = pose_from_xyz_yaw(0.5, 0.0, 1.8, 0.0) @ OPTICAL_TO_BODY  # 0.5 m behind it
DEPTH_PLANE_M = 8.0  # a depth camera of its own size sees a wall this far (+ the frame index)
DEPTH_TOPIC = "/carla/ego_vehicle/depth_front/image"


def ego_pose(i: int) -> np.ndarray:
    return pose_from_xyz_yaw(10.0 + i, 5.0, 0.0, np.radians(30.0))


def cav_pose(i: int) -> np.ndarray:
    return pose_from_xyz_yaw(30.0, -4.0 + 0.5 * i, 0.0, np.radians(190.0))


def scene_objects(i: int) -> list[tuple[int, int, np.ndarray, tuple, tuple]]:
    """Frame i's objects as the bridge publishes them (right-handed): (id, classification, pose of
    the box's bottom centre, size x/y/z, world velocity). The ego (100, its box at its pose),
    hero2 (101), the parked truck (102), a pedestrian (103, not a vehicle: skipped) and a car of
    no listed type (104, OTHER_VEHICLE) 240 m away, beyond meta.json's 100 m."""
    return [
        (100, CLASS_CAR, ego_pose(i), CAR_SIZE, (10.0, 0.0, 0.0)),
        (101, CLASS_CAR, cav_pose(i), CAR_SIZE, (0.0, 5.0, 0.0)),
        (102, CLASS_TRUCK, PARKED_TRUCK, TRUCK_SIZE, (0.0, 0.0, 0.0)),
        (103, CLASS_PEDESTRIAN, pose_from_xyz_yaw(20.0, 0.0, 0.0, 0.0), (0.5, 0.5, 1.8), (1, 0, 0)),
        (104, CLASS_OTHER_VEHICLE, pose_from_xyz_yaw(250.0, 5.0, 0.0, 0.0), CAR_SIZE, (0, 0, 0)),
    ]


def object_truth(i: int) -> list[dict]:
    """The actors a reader must make of frame i's objects: the vehicles, each box's centre half
    its height up its own z axis from the published (bottom) pose."""
    classes = {CLASS_CAR: "car", CLASS_TRUCK: "truck", CLASS_OTHER_VEHICLE: "car"}
    return [
        {
            "id": oid,
            "class": classes[cls],
            "center": (pose[:3, 3] + pose[:3, 2] * size[2] / 2).tolist(),
            "size": list(size),
            "yaw": float(np.arctan2(pose[1, 0], pose[0, 0])),
            "velocity": [float(v) for v in velocity],
        }
        for oid, cls, pose, size, velocity in scene_objects(i)
        if cls in classes
    ]


def _objects(t_ns: int, i: int, conv_pose, conv_vec) -> dict:
    zero = {"x": 0.0, "y": 0.0, "z": 0.0}
    return {
        "header": _header(t_ns, "map"),
        "objects": [
            {
                "header": _header(t_ns, "map"),
                "id": oid,
                "detection_level": 1,
                "object_classified": True,
                "pose": _pose_msg(conv_pose(pose)),
                "twist": {"linear": dict(zip("xyz", conv_vec(velocity))), "angular": zero},
                "accel": {"linear": zero, "angular": zero},
                "polygon": {"points": []},
                "shape": {"type": 1, "dimensions": list(size), "polygon": {"points": []}},
                "classification": cls,
                "classification_certainty": 255,
                "classification_age": i + 1,
            }
            for oid, cls, pose, size, velocity in scene_objects(i)
        ],
    }


def _stamp(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}


def _header(t_ns: int, frame: str) -> dict:
    return {"stamp": _stamp(t_ns), "frame_id": frame}


def _pose_msg(pose: np.ndarray) -> dict:
    t, q = split_pose(pose)
    return {"position": dict(zip("xyz", t.tolist())), "orientation": dict(zip("xyzw", q.tolist()))}


def _transform(t_ns: int, parent: str, child: str, pose: np.ndarray) -> dict:
    t, q = split_pose(pose)
    return {
        "header": _header(t_ns, parent),
        "child_frame_id": child,
        "transform": {
            "translation": dict(zip("xyz", t.tolist())),
            "rotation": dict(zip("xyzw", q.tolist())),
        },
    }


def _cloud(t_ns: int, frame: str, points: np.ndarray, layout: str) -> dict:
    """layout 'xyzi': x,y,z,intensity at 0,4,8,12, step 16; 'ixyz': intensity first, step 20
    (padding)."""
    n = len(points)
    if layout == "xyzi":
        names, offsets, step = ("x", "y", "z", "intensity"), (0, 4, 8, 12), 16
    else:
        names, offsets, step = ("intensity", "x", "y", "z"), (0, 4, 8, 12), 20
    buf = np.zeros((n, step), dtype=np.uint8)
    column = {"x": 0, "y": 1, "z": 2, "intensity": 3}
    for name, off in zip(names, offsets):
        buf[:, off : off + 4] = points[:, column[name]].astype("<f4").view(np.uint8).reshape(n, 4)
    fields = [
        {"name": nm, "offset": off, "datatype": 7, "count": 1} for nm, off in zip(names, offsets)
    ]
    return {
        "header": _header(t_ns, frame),
        "height": 1,
        "width": n,
        "fields": fields,
        "is_bigendian": False,
        "point_step": step,
        "row_step": step * n,
        "data": buf.tobytes(),
        "is_dense": True,
    }


def _image(t_ns: int, frame: str, i: int, size: tuple[int, int] = CAMERA_SIZE) -> dict:
    w, h = size
    y, x = np.mgrid[0:h, 0:w]
    bgra = np.stack(
        [(x * 8) % 256, (y * 10) % 256, np.full_like(x, 40 * i), np.full_like(x, 255)], -1
    ).astype(np.uint8)
    return {
        "header": _header(t_ns, frame),
        "height": h,
        "width": w,
        "encoding": "bgra8",
        "is_bigendian": 0,
        "step": w * 4,
        "data": bgra.tobytes(),
    }


def depth_metres(i: int) -> np.ndarray:
    """The depth camera's (24, 32) float32 image at frame i, in metres; pixel (0, 0) has no return
    (NaN)."""
    y, x = np.mgrid[0:24, 0:32]
    depth = (2.0 + 0.5 * x + 0.0371 * y + i).astype(np.float32)
    depth[0, 0] = np.nan
    return depth


def depth_plane(i: int, size: tuple[int, int]) -> np.ndarray:
    """A depth camera of its own `size` (w, h) facing a wall DEPTH_PLANE_M + i metres ahead (the
    same optical-axis depth at every pixel); pixel (0, 0) has no return (NaN)."""
    depth = np.full(size[::-1], DEPTH_PLANE_M + i, dtype=np.float32)
    depth[0, 0] = np.nan
    return depth


def _depth_image(t_ns: int, frame: str, i: int, size: tuple[int, int] | None = None) -> dict:
    depth = depth_metres(i) if size is None else depth_plane(i, size)
    h, w = depth.shape
    return {
        "header": _header(t_ns, frame),
        "height": h,
        "width": w,
        "encoding": "32FC1",
        "is_bigendian": 0,
        "step": w * 4,
        "data": depth.astype("<f4").tobytes(),
    }


def intrinsics(size: tuple[int, int]) -> tuple[float, float, float]:
    """(f, cx, cy) of a 90° field of view, as CARLA's cameras default to."""
    w, h = size
    return w / 2, w / 2, h / 2


def _camera_info(t_ns: int, frame: str, size: tuple[int, int]) -> dict:
    f, cx, cy = intrinsics(size)
    return {
        "header": _header(t_ns, frame),
        "height": size[1],
        "width": size[0],
        "distortion_model": "plumb_bob",
        "d": [0.0] * 5,
        "k": [f, 0, cx, 0, f, cy, 0, 0, 1],
        "r": [1.0, 0, 0, 0, 1, 0, 0, 0, 1],
        "p": [f, 0, cx, 0, 0, f, cy, 0, 0, 0, 1, 0],
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def _semantic_cloud(t_ns: int, frame: str) -> dict:
    """CARLA's semantic LiDAR as carla_ros_bridge/semantic_lidar.py publishes it: x, y, z,
    CosAngle float32, ObjIdx, ObjTag uint32; no intensity."""
    dtype = np.dtype(
        [
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("CosAngle", "<f4"),
            ("ObjIdx", "<u4"),
            ("ObjTag", "<u4"),
        ]
    )
    points = np.zeros(3, dtype)
    points["x"], points["ObjTag"] = (5.0, 6.0, 7.0), (10, 14, 14)
    fields = [
        {"name": n, "offset": o, "datatype": 6 if n.startswith("Obj") else 7, "count": 1}
        for n, o in zip(dtype.names, (0, 4, 8, 12, 16, 20))
    ]
    return {
        "header": _header(t_ns, frame),
        "height": 1,
        "width": len(points),
        "fields": fields,
        "is_bigendian": False,
        "point_step": dtype.itemsize,
        "row_step": dtype.itemsize * len(points),
        "data": points.tobytes(),
        "is_dense": True,
    }


def sensor_points(pose: np.ndarray, mount: np.ndarray) -> np.ndarray:
    """The landmarks in a LiDAR frame, with intensity k/10."""
    world_to_sensor = np.linalg.inv(pose @ mount)
    xyz = (world_to_sensor[:3, :3] @ LANDMARKS.T).T + world_to_sensor[:3, 3]
    return np.column_stack([xyz, np.arange(len(xyz)) / 10.0]).astype(np.float32)


def write_carla_bag(
    path: Path,
    frames: int = 5,
    left_handed: bool = False,
    with_status: bool = True,
    async_tf: bool = False,
    ego_mount: np.ndarray | None = None,
    odom_quat_scale: float = 1.0,
    depth: bool = False,
    objects: bool = False,
    objects_topic: str = OBJECTS_TOPIC,
    edit_objects: Callable[[int, dict], None] | None = None,
    camera_size: tuple[int, int] = CAMERA_SIZE,
    camera_mount: np.ndarray | None = None,
    depth_size: tuple[int, int] | None = None,
    depth_info: bool = False,
    depth_mount: np.ndarray | None = None,
    semantic_lidar: str | None = None,
    edit_message: Callable[[str, int, dict], None] | None = None,
) -> Path:
    """Write the bag; with `left_handed`, every position, pose and point is stored CARLA-native.
    `async_tf`: as the bridge in asynchronous mode, sensor transforms are `map` → sensor with the
    sensor's world pose; `ego_mount` replaces the published ego LiDAR mount (a NaN, say);
    `odom_quat_scale` multiplies the ego odometry quaternion (a norm other than 1); `depth` adds the
    ego's depth camera `depth_front/image` (32FC1 metres, registered to `rgb_front`); `objects`
    adds the ObjectArray of `scene_objects` on `objects_topic`, after `edit_objects(i, message)`
    changed frame i's message as it likes (a malformed field, say). `camera_size` (w, h) sizes
    `rgb_front` (a 90° view: `intrinsics`); `camera_mount` publishes its /tf mount (optical, as the
    bridge does; none by default). `depth_size` makes the depth camera a `depth_plane` of that
    size instead; `depth_info` publishes its own `depth_front/camera_info` (90° view) and
    `depth_mount` its /tf mount. `semantic_lidar` publishes CARLA's semantic LiDAR on that topic
    (replacing the cloud of that topic, if the bag has one). `edit_message(topic, i, message)`
    may change any message of frame i before it is written (a broken field, say)."""
    published_mount = EGO_MOUNT if ego_mount is None else ego_mount
    conv_pose = (
        handedness.pose_to_right_handed if left_handed else (lambda p: p)
    )  # S T S is its own inverse
    conv_pts = handedness.points_to_right_handed if left_handed else (lambda p: p)

    def conv_vec(v):
        return conv_pts(np.array([v], dtype=np.float64))[0].tolist()

    with open(path, "wb") as f:
        w = Writer(f)
        sch = {
            n: w.register_msgdef(ros_type(n), full_definition(n))
            for n in (
                "sensor_msgs/Image",
                "sensor_msgs/CameraInfo",
                "sensor_msgs/PointCloud2",
                "nav_msgs/Odometry",
                "carla_msgs/CarlaEgoVehicleStatus",
                "carla_msgs/CarlaEgoVehicleControl",
                "tf2_msgs/TFMessage",
                "derived_object_msgs/ObjectArray",
            )
        }
        for i in range(frames):
            t, log = SIM_T0_NS + i * PERIOD_NS, LOG_T0_NS + i * PERIOD_NS + 3_000_000
            ego, cav = ego_pose(i), cav_pose(i)
            # the sensors' transforms: <role> → sensor, or in asynchronous mode map → sensor
            mounts = [
                ("ego_vehicle", "ego_vehicle/lidar", ego, published_mount),
                ("hero2", "hero2/lidar", cav, CAV_MOUNT),
                ("ego_vehicle", "ego_vehicle/rgb_front", ego, camera_mount),
                ("ego_vehicle", "ego_vehicle/depth_front", ego, depth_mount),
            ]
            transforms = [
                _transform(t, "map", child, conv_pose(pose @ mount))
                if async_tf
                else _transform(t, role, child, conv_pose(mount))
                for role, child, pose, mount in mounts
                if mount is not None
            ]
            msgs = [
                ("/tf", "tf2_msgs/TFMessage", {"transforms": transforms}),
                (
                    "/carla/ego_vehicle/rgb_front/image",
                    "sensor_msgs/Image",
                    _image(t, "ego_vehicle/rgb_front", i, camera_size),
                ),
                (
                    "/carla/ego_vehicle/rgb_front/camera_info",
                    "sensor_msgs/CameraInfo",
                    _camera_info(t, "ego_vehicle/rgb_front", camera_size),
                ),
                (
                    "/carla/ego_vehicle/lidar",
                    "sensor_msgs/PointCloud2",
                    _cloud(t, "ego_vehicle/lidar", conv_pts(sensor_points(ego, EGO_MOUNT)), "xyzi"),
                ),
                (
                    "/carla/hero2/lidar",
                    "sensor_msgs/PointCloud2",
                    _cloud(t, "hero2/lidar", conv_pts(sensor_points(cav, CAV_MOUNT)), "ixyz"),
                ),
                (
                    "/carla/ego_vehicle/odometry",
                    "nav_msgs/Odometry",
                    _odometry(t, "ego_vehicle", conv_pose(ego), 5.0, odom_quat_scale),
                ),
                (
                    "/carla/hero2/odometry",
                    "nav_msgs/Odometry",
                    _odometry(t, "hero2", conv_pose(cav), 2.0),
                ),
                (
                    "/carla/ego_vehicle/vehicle_control_cmd",
                    "carla_msgs/CarlaEgoVehicleControl",
                    _control(t, 0.0),
                ),  # the command; the status (what CARLA applied) must win
            ]
            if depth:
                msgs.append(
                    (
                        DEPTH_TOPIC,
                        "sensor_msgs/Image",
                        _depth_image(t, "ego_vehicle/depth_front", i, depth_size),
                    )
                )
                if depth_info:
                    size = depth_size or CAMERA_SIZE
                    msgs.append(
                        (
                            "/carla/ego_vehicle/depth_front/camera_info",
                            "sensor_msgs/CameraInfo",
                            _camera_info(t, "ego_vehicle/depth_front", size),
                        )
                    )
            if semantic_lidar is not None:
                frame = semantic_lidar.removeprefix("/carla/")
                msgs = [m for m in msgs if m[0] != semantic_lidar]
                msgs.append((semantic_lidar, "sensor_msgs/PointCloud2", _semantic_cloud(t, frame)))
            if with_status:
                msgs.append(
                    (
                        "/carla/ego_vehicle/vehicle_status",
                        "carla_msgs/CarlaEgoVehicleStatus",
                        {
                            "header": _header(t, "map"),
                            "velocity": 5.0,
                            "acceleration": {
                                "linear": {"x": 0, "y": 0, "z": 0},
                                "angular": {"x": 0, "y": 0, "z": 0},
                            },
                            "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
                            "control": _control(t, BRAKE_RAW[i % 5]),
                        },
                    )
                )
            if objects:
                array = _objects(t, i, conv_pose, conv_vec)
                if edit_objects is not None:
                    edit_objects(i, array)
                msgs.append((objects_topic, "derived_object_msgs/ObjectArray", array))
            for topic, name, msg in msgs:
                if edit_message is not None:
                    edit_message(topic, i, msg)
                w.write_message(topic, sch[name], msg, log_time=log, publish_time=log)
        w.finish()
    return path


def _odometry(
    t_ns: int, child: str, pose: np.ndarray, speed: float, quat_scale: float = 1.0
) -> dict:
    zero6 = [0.0] * 36
    msg = _pose_msg(pose)
    msg["orientation"] = {k: v * quat_scale for k, v in msg["orientation"].items()}
    return {
        "header": _header(t_ns, "map"),
        "child_frame_id": child,
        "pose": {"pose": msg, "covariance": zero6},
        "twist": {
            "twist": {"linear": {"x": speed, "y": 0, "z": 0}, "angular": {"x": 0, "y": 0, "z": 0}},
            "covariance": zero6,
        },
    }


def _control(t_ns: int, brake: float) -> dict:
    return {
        "header": _header(t_ns, "map"),
        "throttle": 0.5,
        "steer": 0.0,
        "brake": brake,
        "hand_brake": False,
        "reverse": False,
        "gear": 1,
        "manual_gear_shift": False,
    }

"""A carla-ros-bridge-like ROS 2 bag written with mcap_ros2.writer and the real message
definitions (mmcd_data/sources/ros_msgdefs.py): two vehicles, known world landmarks seen by both
LiDARs, so a reader can check poses, mounts and handedness against ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap_ros2.writer import Writer

from mmcd_data.quaternion import pose_from_xyz_yaw, split_pose
from mmcd_data.sources import handedness
from mmcd_data.sources.ros_msgdefs import full_definition, ros_type

SIM_T0_NS = 1_000_000_000
LOG_T0_NS = 1_700_000_000_000_000_000  # log (wall) time differs from the header (sim) stamps
PERIOD_NS = 100_000_000
LANDMARKS = np.array([[25.0, 3.0, 0.5], [18.0, -2.0, 1.0], [40.0, 8.0, 0.2]])  # world, right-handed
EGO_MOUNT = pose_from_xyz_yaw(0.2, 0.0, 2.4, 0.0)
CAV_MOUNT = pose_from_xyz_yaw(0.0, 0.0, 2.0, np.radians(-90.0))
BRAKE_RAW = (0.0, 0.1, 0.8, 1.0, 0.3)


def ego_pose(i: int) -> np.ndarray:
    return pose_from_xyz_yaw(10.0 + i, 5.0, 0.0, np.radians(30.0))


def cav_pose(i: int) -> np.ndarray:
    return pose_from_xyz_yaw(30.0, -4.0 + 0.5 * i, 0.0, np.radians(190.0))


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


def _image(t_ns: int, frame: str, i: int) -> dict:
    h, w = 24, 32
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


def _depth_image(t_ns: int, frame: str, i: int) -> dict:
    return {
        "header": _header(t_ns, frame),
        "height": 24,
        "width": 32,
        "encoding": "32FC1",
        "is_bigendian": 0,
        "step": 32 * 4,
        "data": depth_metres(i).astype("<f4").tobytes(),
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
) -> Path:
    """Write the bag; with `left_handed`, every position, pose and point is stored CARLA-native.
    `async_tf`: as the bridge in asynchronous mode, sensor transforms are `map` → sensor with the
    sensor's world pose; `ego_mount` replaces the published ego LiDAR mount (a NaN, say);
    `odom_quat_scale` multiplies the ego odometry quaternion (a norm other than 1); `depth` adds the
    ego's depth camera `depth_front/image` (32FC1 metres, registered to `rgb_front`)."""
    published_mount = EGO_MOUNT if ego_mount is None else ego_mount
    conv_pose = (
        handedness.pose_to_right_handed if left_handed else (lambda p: p)
    )  # S T S is its own inverse
    conv_pts = handedness.points_to_right_handed if left_handed else (lambda p: p)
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
            )
        }
        for i in range(frames):
            t, log = SIM_T0_NS + i * PERIOD_NS, LOG_T0_NS + i * PERIOD_NS + 3_000_000
            ego, cav = ego_pose(i), cav_pose(i)
            msgs = [
                (
                    "/tf",
                    "tf2_msgs/TFMessage",
                    {
                        "transforms": [
                            _transform(
                                t, "map", "ego_vehicle/lidar", conv_pose(ego @ published_mount)
                            ),
                            _transform(t, "map", "hero2/lidar", conv_pose(cav @ CAV_MOUNT)),
                        ]
                        if async_tf
                        else [
                            _transform(
                                t, "ego_vehicle", "ego_vehicle/lidar", conv_pose(published_mount)
                            ),
                            _transform(t, "hero2", "hero2/lidar", conv_pose(CAV_MOUNT)),
                        ]
                    },
                ),
                (
                    "/carla/ego_vehicle/rgb_front/image",
                    "sensor_msgs/Image",
                    _image(t, "ego_vehicle/rgb_front", i),
                ),
                (
                    "/carla/ego_vehicle/rgb_front/camera_info",
                    "sensor_msgs/CameraInfo",
                    {
                        "header": _header(t, "ego_vehicle/rgb_front"),
                        "height": 24,
                        "width": 32,
                        "distortion_model": "plumb_bob",
                        "d": [0.0] * 5,
                        "k": [16.0, 0, 16.0, 0, 16.0, 12.0, 0, 0, 1],
                        "r": [1.0, 0, 0, 0, 1, 0, 0, 0, 1],
                        "p": [16.0, 0, 16, 0, 0, 16, 12, 0, 0, 0, 1, 0],
                        "binning_x": 0,
                        "binning_y": 0,
                        "roi": {
                            "x_offset": 0,
                            "y_offset": 0,
                            "height": 0,
                            "width": 0,
                            "do_rectify": False,
                        },
                    },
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
                        "/carla/ego_vehicle/depth_front/image",
                        "sensor_msgs/Image",
                        _depth_image(t, "ego_vehicle/depth_front", i),
                    )
                )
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
            for topic, name, msg in msgs:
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

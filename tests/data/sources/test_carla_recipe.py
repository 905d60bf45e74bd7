"""The CARLA recording recipe (`manifests/carla/objects.json`, README "Your own recordings"):
every sensor the spawn file declares that ingest reads is assigned a stream by the default topic
map, every vehicle becomes an agent, and the sensors are the built-in generator's, mounted and
sized as the data contract needs (a depth camera registered to its RGB camera).

The topics are named as carla-ros-bridge names them (its ROS 2 bridge, 0.9.13): an actor's prefix
is `/carla/<parent prefix>/<id>`; a camera publishes `<prefix>/image` and `<prefix>/camera_info`,
a LiDAR, the odometry and the objects pseudo-sensors publish on `<prefix>` itself, every sensor
and the tf pseudo-sensor on `/tf`, and a vehicle whose role is one of the bridge's
`ego_vehicle_role_name`s (`carla_ros_bridge.launch.py`) is an EgoVehicle: `vehicle_status`,
`vehicle_info`, and the `vehicle_control_cmd` it listens to.
"""

from __future__ import annotations

from support import REPO
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from mmcd_data import schema
from mmcd_data.sim.meshes import VehicleShape
from mmcd_data.sim.sensors import (
    OPTICAL_TO_BODY,
    CameraSpec,
    LidarSpec,
    vehicle_camera_mount,
    vehicle_lidar_mount,
)
from mmcd_data.sources.ros2 import _camera_info_topic, missing_requirements
from mmcd_data.sources.topic_map import (
    CAMERA,
    CAMERA_INFO_TYPE,
    CONTROL,
    DEPTH,
    LIDAR,
    OBJECTS_TYPE,
    ODOMETRY,
    STATUS,
    STREAM_TYPES,
    TF_TYPE,
    TopicMap,
    resolve_topics,
)

ROOT = REPO
OBJECTS_FILE = ROOT / "manifests" / "carla" / "objects.json"
RECIPE_README = ROOT / "manifests" / "carla" / "README.md"

# carla_ros_bridge.launch.py's default `ego_vehicle_role_name`: these roles publish vehicle_status.
BRIDGE_EGO_ROLES = ("hero", "ego_vehicle", *(f"hero{i}" for i in range(10)))
IMAGE, CLOUD, ODOM = "sensor_msgs/msg/Image", "sensor_msgs/msg/PointCloud2", "nav_msgs/msg/Odometry"
(STATUS_TYPE,), (CONTROL_TYPE,) = STREAM_TYPES[STATUS], STREAM_TYPES[CONTROL]
INFO_TYPE = "carla_msgs/msg/CarlaEgoVehicleInfo"
# The sensor types a stream of ingest is read from (the rest are recorded for no stream).
STREAM_OF_SENSOR = {
    "sensor.camera.rgb": CAMERA,
    "sensor.camera.depth": DEPTH,
    "sensor.lidar.ray_cast": LIDAR,
    "sensor.pseudo.odom": ODOMETRY,
}
# CARLA's vehicle.tesla.model3: bounding-box extent ≈ 2.40 × 1.08 × 0.75 m (half sizes), its
# origin on the ground under the box centre, as the bridge's objects put it ("bottom").
MODEL3 = VehicleShape("car", 4.79, 2.16, 1.49)
MOUNT_TOL_M = 0.05


def load_objects() -> dict:
    return json.loads(OBJECTS_FILE.read_text())


def vehicles(objects: dict) -> list[dict]:
    return [o for o in objects["objects"] if o["type"].startswith("vehicle.")]


def sensor_topics(prefix: str, sensor: dict) -> dict[str, str]:
    """topic → ROS type of what the bridge publishes for one spawn-file entry under `prefix`."""
    kind, name = sensor["type"], f"{prefix}/{sensor['id']}"
    if kind.startswith("sensor.camera."):
        return {f"{name}/image": IMAGE, f"{name}/camera_info": CAMERA_INFO_TYPE, "/tf": TF_TYPE}
    if kind == "sensor.lidar.ray_cast":
        return {name: CLOUD, "/tf": TF_TYPE}
    if kind == "sensor.pseudo.odom":
        return {name: ODOM}
    if kind == "sensor.pseudo.tf":
        return {"/tf": TF_TYPE}
    if kind == "sensor.pseudo.objects":
        return {name: OBJECTS_TYPE}
    if kind == "actor.pseudo.control":
        return {}  # subscriptions only (set_transform, set_target_velocity)
    raise AssertionError(f"{kind} in {OBJECTS_FILE.name}: teach this test its topics")


def bridge_topics(objects: dict) -> dict[str, str]:
    types: dict[str, str] = {}
    for obj in objects["objects"]:
        if not obj["type"].startswith("vehicle."):
            types |= sensor_topics("/carla", obj)
            continue
        prefix = f"/carla/{obj['id']}"
        if obj["id"] in BRIDGE_EGO_ROLES:
            types |= {
                f"{prefix}/vehicle_status": STATUS_TYPE,
                f"{prefix}/vehicle_info": INFO_TYPE,
                f"{prefix}/vehicle_control_cmd": CONTROL_TYPE,
            }
        for sensor in obj.get("sensors", []):
            types |= sensor_topics(prefix, sensor)
    return types


def agent_of_roles(objects: dict) -> dict[str, str]:
    """ego_vehicle → ego, the others cav1, cav2… in sorted order (topic_map._name_roles)."""
    roles = sorted(v["id"] for v in vehicles(objects))
    others = [r for r in roles if r != TopicMap().ego_role]
    return {TopicMap().ego_role: schema.EGO} | {r: f"cav{i}" for i, r in enumerate(others, 1)}


def expected_streams(objects: dict) -> dict[tuple[str, str], str]:
    agent_of = agent_of_roles(objects)
    out = {}
    for v in vehicles(objects):
        agent, prefix = agent_of[v["id"]], f"/carla/{v['id']}"
        for sensor in v["sensors"]:
            stream = STREAM_OF_SENSOR.get(sensor["type"])
            if stream is not None:
                topic = f"{prefix}/{sensor['id']}"
                out[(agent, stream)] = f"{topic}/image" if stream in (CAMERA, DEPTH) else topic
        if v["id"] in BRIDGE_EGO_ROLES:
            out[(agent, STATUS)] = f"{prefix}/vehicle_status"
            out[(agent, CONTROL)] = f"{prefix}/vehicle_control_cmd"
    return out


def sensor(vehicle: dict, sensor_id: str) -> dict:
    found = [s for s in vehicle["sensors"] if s["id"] == sensor_id]
    assert len(found) == 1, f"{vehicle['id']}: {len(found)} sensors named {sensor_id!r}"
    return found[0]


def bridge_mount(spawn_point: dict, camera: bool) -> np.ndarray:
    """The sensor → vehicle transform the bridge publishes on /tf in synchronous mode: the spawn
    pose (ROS, right-handed; euler2quat's static x-y-z order), a camera's rotated to its optical
    frame (z forward, x right, y down)."""
    r, p, y = (math.radians(spawn_point.get(k, 0.0)) for k in ("roll", "pitch", "yaw"))
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    m = np.eye(4)
    m[:3, :3] = rz @ ry @ rx @ (OPTICAL_TO_BODY if camera else np.eye(3))
    m[:3, 3] = [spawn_point.get(k, 0.0) for k in ("x", "y", "z")]
    return m


def test_the_spawn_file_is_the_bridges_format():
    objects = load_objects()
    assert set(objects) == {"objects"}
    for obj in objects["objects"]:
        assert isinstance(obj["type"], str) and isinstance(obj["id"], str), obj
    ids = [v["id"] for v in vehicles(objects)]
    assert len(ids) == len(set(ids)), "a role name is used twice"
    for v in vehicles(objects):
        sensor_ids = [s["id"] for s in v["sensors"]]
        assert len(sensor_ids) == len(set(sensor_ids)), f"{v['id']}: a sensor id twice"
        for s in v["sensors"]:
            if "spawn_point" in s:
                assert set(s["spawn_point"]) <= {"x", "y", "z", "roll", "pitch", "yaw"}, s


def test_every_role_is_an_agent_the_ego_is_ego():
    objects = load_objects()
    resolved = resolve_topics(bridge_topics(objects), TopicMap())
    agent_of = agent_of_roles(objects)
    assert agent_of[TopicMap().ego_role] == schema.EGO
    assert resolved.frames == {a: r for r, a in agent_of.items()}
    assert all(schema.is_agent(a) for a in resolved.frames)
    assert 2 <= len(agent_of) <= 10  # an ego and connected vehicles; cav1…cav9 at most


def test_the_default_topic_map_reads_every_sensor_ingest_needs():
    objects = load_objects()
    types = bridge_topics(objects)
    resolved = resolve_topics(types, TopicMap())
    assert resolved.streams == expected_streams(objects)
    assert missing_requirements(resolved) == []
    assert resolved.objects == TopicMap().objects_topic == "/carla/objects"
    assert resolved.tf_topics == ("/tf",)
    for (agent, stream), topic in resolved.streams.items():
        if stream == CAMERA:  # its intrinsics come from the sibling camera_info
            assert types.get(_camera_info_topic(topic)) == CAMERA_INFO_TYPE, (agent, topic)
    for v in vehicles(objects):  # each vehicle carries the same set: every view like the ego's
        assert {STREAM_OF_SENSOR.get(s["type"]) for s in v["sensors"]} >= {
            CAMERA,
            DEPTH,
            LIDAR,
            ODOMETRY,
        }, v["id"]
        assert v["id"] in BRIDGE_EGO_ROLES, f"{v['id']} would publish no vehicle_status"


def test_the_cameras_are_the_generators_and_the_depth_is_registered():
    spec = CameraSpec()
    for v in vehicles(load_objects()):
        rgb, depth = sensor(v, "rgb_front"), sensor(v, "depth_front")
        assert rgb["type"] == "sensor.camera.rgb" and depth["type"] == "sensor.camera.depth"
        assert (rgb["image_size_x"], rgb["image_size_y"], rgb["fov"]) == (
            spec.width,
            spec.height,
            spec.hfov_deg,
        )
        for key in ("spawn_point", "image_size_x", "image_size_y", "fov"):
            assert depth[key] == rgb[key], f"{v['id']}: depth_front {key} ≠ rgb_front's"
        # the bridge's CameraInfo: fx = fy = w / (2 tan(fov / 2)), principal point at the centre
        fx = rgb["image_size_x"] / (2 * math.tan(math.radians(rgb["fov"]) / 2))
        k = spec.intrinsics()
        assert (fx, rgb["image_size_x"] / 2, rgb["image_size_y"] / 2) == pytest.approx(
            (k.fx, k.cx, k.cy)
        )
        mount, want = bridge_mount(rgb["spawn_point"], camera=True), vehicle_camera_mount(MODEL3)
        assert v["type"] == "vehicle.tesla.model3", "mounts are sized for the Model 3"
        np.testing.assert_allclose(mount[:3, :3], want[:3, :3], atol=1e-9)
        np.testing.assert_allclose(mount[:3, 3], want[:3, 3], atol=MOUNT_TOL_M)


def test_the_lidar_is_the_generators_one_turn_per_frame():
    spec = LidarSpec()
    for v in vehicles(load_objects()):
        lidar = sensor(v, "lidar")
        assert lidar["type"] == "sensor.lidar.ray_cast"
        assert lidar["channels"] == spec.channels
        assert (lidar["upper_fov"], lidar["lower_fov"]) == (
            spec.elevation_max_deg,
            spec.elevation_min_deg,
        )
        assert lidar["range"] == spec.max_range_m
        assert lidar["rotation_frequency"] == schema.DEFAULT_RATE_HZ  # a full turn per frame
        assert lidar["points_per_second"] == (
            spec.channels * spec.azimuths * lidar["rotation_frequency"]
        )
        assert lidar["noise_stddev"] == spec.range_noise_m
        assert lidar["dropoff_general_rate"] == spec.dropout
        assert lidar["dropoff_zero_intensity"] == 0.0  # no intensity-based drop on top
        mount, want = bridge_mount(lidar["spawn_point"], camera=False), vehicle_lidar_mount(MODEL3)
        np.testing.assert_allclose(mount[:3, :3], want[:3, :3], atol=1e-9)
        np.testing.assert_allclose(mount[:3, 3], want[:3, 3], atol=MOUNT_TOL_M)


def recorded_topics(expected: dict[tuple[str, str], str]) -> set[str]:
    """What the recipe records: every stream ingest reads, the camera_info of the cameras (their
    intrinsics) and of the depth cameras (to check their registration), /tf and the objects."""
    cams = {_camera_info_topic(t) for (_, s), t in expected.items() if s in (CAMERA, DEPTH)}
    return set(expected.values()) | cams | {"/tf", TopicMap().objects_topic}


def test_the_recipe_readme_lists_exactly_the_topics_to_record():
    expected = recorded_topics(expected_streams(load_objects()))
    text = RECIPE_README.read_text()
    blocks = re.findall(r"```text\n(.*?)```", text, re.DOTALL)
    listed = [line.strip() for b in blocks for line in b.splitlines() if line.startswith("/")]
    assert len(listed) == len(set(listed))
    assert set(listed) == expected


def readme_section() -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^### Your own recordings\n(.*?)(?=^#{2,3} )", text, re.DOTALL | re.MULTILINE)
    assert m, "README.md has no '### Your own recordings' section"
    return m.group(1)


def test_the_readme_records_those_topics_at_the_lidars_rate():
    objects = load_objects()
    section = readme_section().replace("\\\n", " ")
    roles = re.search(r"for role in ([^;]+); do", section)
    suffixes = re.search(r"for t in ([^;]+); do", section)
    start = re.search(r'topics="([^"]*)"', section)
    assert roles and suffixes and start, "the record loop is not where this test reads it"
    built = set(start.group(1).split()) | {
        f"/carla/{r}/{t}" for r in roles.group(1).split() for t in suffixes.group(1).split()
    }
    assert built == recorded_topics(expected_streams(objects))
    assert "ros2 bag record -s mcap" in section
    assert "objects_definition_file:=" in section and "manifests/carla/objects.json" in section
    delta = re.search(r"fixed_delta_seconds:=([0-9.]+)", section)
    assert delta and "synchronous_mode:=True" in section
    for v in vehicles(objects):  # one LiDAR turn per simulation step
        assert sensor(v, "lidar")["rotation_frequency"] * float(delta.group(1)) == pytest.approx(1)

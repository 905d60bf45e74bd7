"""Re-record a trial of ours (MCAP, docs/data-contract.md §2) in a format users bring, so that
the ROS 2 and COOPERNAUT / AutoCast adapters (docs/data-contract.md §2.3) can be tested and
benchmarked on real content:

- `write_carla_bag`: a rosbag2 folder (`metadata.yaml` + one ROS 2 CDR `.mcap`) holding what
  carla-ros-bridge (ROS 2) publishes for each vehicle of the trial;
- `write_autocast_episode`: an episode folder as AutoCastSim's DataLogger writes it, the layout
  COOPERNAUT reads (`mmcd_data/sources/coopernaut.py`).

Neither carries our scenario name (a user's recording does not): the ROS 2 adapter learns it from
the topic map (`topic_map_toml`), the AutoCast one from the `AutoCast_<N>` folder COOPERNAUT's data
sits in, for the three scenes AutoCast has (`autocast_parent`). A recording is named by the trial
id without its scenario (`short_name`: 'overtaking-0003' → '0003'), so the id an adapter makes of
it, `<scenario>-<name>`, is the original id. (AutoCast nests an episode as
`<Train|Val>/<trace>/episode_<n>`; the adapter takes every folder after `AutoCast_<N>` into the
id, so the episode sits directly in `AutoCast_<N>/<name>/` to keep the id.)

**Roles.** The bridge names a vehicle by its `role_name`: the ego is `ego_vehicle` (the topic
map's `ego_role`), a ground collaborator `cavK` is `heroK`, an aerial one `uavK` is `droneK`
(`role_of`). The default topic map names every non-ego role cav1, cav2… in sorted order, which
would make `drone1` cav1 and renumber a trial with cav1 and cav3; `topic_map_toml` therefore
names every role's agent in `[roles]`, so each collaborator comes back under its own name.

**What the bag holds, per role** (carla-ros-bridge, ROS 2): `/carla/<role>/rgb_front/image`
(sensor_msgs/Image bgra8, our JPEG decoded) with `rgb_front/camera_info`;
`/carla/<role>/lidar` (PointCloud2, float32 x y z intensity at offsets 0, 4, 8, 12: right-handed,
as the bridge's lidar.py publishes after negating CARLA's y, so our points go as they are);
`/carla/<role>/odometry` (nav_msgs/Odometry, `map` → role, speed along the vehicle's x, the
bridge's twist being in the vehicle frame); for the ego `vehicle_status` (what CARLA applied:
our brake_raw, throttle, steer, speed) and `vehicle_control_cmd` (the command, the same values);
`/tf` with `map` → `<role>` and `<role>` → `<role>/<sensor>` (synchronous mode: the sensor's
spawn pose relative to its vehicle; the camera's is the optical frame, as the bridge's camera.py
rotates it for OpenCV projection, which is our camera mount as it is) or, `async_tf`, `map` →
`<role>/<sensor>` (asynchronous mode: the sensor's world pose); `/clock` (rosgraph_msgs/Clock,
published in synchronous mode). Header stamps are the simulation time (our `t_ns`); the log time
is the recorder's clock, a fixed epoch plus the sim time (deterministic bytes, and unlike the
stamps, so a reader that took log times would be caught). Options: `compressed` adds
`rgb_front/image/compressed` (our JPEG bytes as image_transport's `compressed` plugin publishes
them) and `raw=False` drops the raw image; `objects` adds the bridge's `/carla/objects`
(derived_object_msgs/ObjectArray, off by default: a user's bag rarely has the simulator's ground
truth); `depth=(w, h)` adds `/carla/<role>/depth_front/image` (32FC1 metres) with its own
`depth_front/camera_info`, see below.

**Depth** (`depth=(w, h)`): a CARLA depth camera of `w × h` at the RGB camera's mount and
horizontal field of view, as the bridge would publish it: fx = fy = the RGB fx scaled by w / W
(CARLA cameras have square pixels and are specified by width, height and horizontal FOV; the
bridge's camera_info puts cx, cy at w / 2, h / 2). Values: where the trial has depth (generated
with `--depth`), each depth pixel takes the value of the RGB pixel its ray passes through
(nearest; the same mount, so the optical-axis depth of a ray is the same in both cameras), 0 mm
("no return", REP 118) → NaN; otherwise a model (`model_depth`): the ray's depth to the ground
plane, the horizontal plane through the ego's base_link (the road it drives on, so no constant
height), overlaid by the agent's own LiDAR returns at that time projected into the depth camera
(the nearer wins), and 1000 m where the ray meets neither: the far plane a CARLA depth camera
reports for the sky (CARLA docs, "Depth camera": in_meters = 1000 · normalized).

**AutoCast layout.** Only what DataLogger records: `measurements/<frame:05d>.json` (the ego's
CARLA transform, brake = our brake_raw, throttle, steer, speed and `other_actors`: every actor of
our `/ground_truth/actors` with a blueprint of its class, transform, speeds and bounding box),
`<id>_LIDAR/<frame>.npy` per agent (x, y, z in the LiDAR's CARLA frame, z negated, no intensity)
and `<egoid>_RGB/<frame>.png` for the ego only. AutoCast frames are CARLA ticks at 20 Hz
(`coopernaut.CARLA_FPS`): frame = round(t · 20 Hz), exact for our 10 Hz trials. The adapter puts
the LiDAR where AutoCast mounts it (on the roof, yawed, from the box height), so the points are
re-expressed in that frame: their world positions are kept, their sensor-frame coordinates and
the mount are not ours. The camera of the layout is AutoCast's bird's-eye camera (fixed mount and
90° FOV in the adapter): our front camera's pixels travel, its mount does not. A collaborator is
an actor with a LiDAR folder; the adapter numbers them cav1, cav2… by actor id, so ids are given
in our agent order and a UAV comes back as the next cavK (AutoCast has no aerial agent); a UAV's
blueprint is not `vehicle.*`, so it is not among the ground-truth vehicles.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml
from mcap_ros2.writer import Writer

from mmcd_data import schema
from mmcd_data.geometry.quaternion import split_pose
from mmcd_data.sources import coopernaut, handedness
from mmcd_data.sources.ros_msgdefs import MSG_DEFS, SEPARATOR, full_definition, ros_type
from mmcd_data.trial import CameraIntrinsics, Recording, Stamped

NS_PER_S = 1_000_000_000
# The recorder's clock at sim time 0 (2023-11-14): fixed, so the same trial gives the same bytes.
LOG_EPOCH_NS = 1_700_000_000_000_000_000
EGO_ROLE = "ego_vehicle"  # carla-ros-bridge's default ego role_name, the topic map's ego_role
ROLE_PREFIX = {"cav": "hero", "uav": "drone"}
RGB, DEPTH_CAM, LIDAR = "rgb_front", "depth_front", "lidar"
WORLD = "map"
CARLA_FAR_M = 1000.0  # a CARLA depth camera's far plane: what it reports for the sky
# image_transport's compressed plugin names the format "<encoding>; jpeg compressed <encoding>"
COMPRESSED_FORMAT = "bgr8; jpeg compressed bgr8"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
CLOCK_DEF = (
    "builtin_interfaces/Time clock\n"
    f"{SEPARATOR}\nMSG: builtin_interfaces/Time\n{MSG_DEFS['builtin_interfaces/Time']}"
)
ROS_TYPES = (
    "sensor_msgs/Image",
    "sensor_msgs/CompressedImage",
    "sensor_msgs/CameraInfo",
    "sensor_msgs/PointCloud2",
    "nav_msgs/Odometry",
    "carla_msgs/CarlaEgoVehicleStatus",
    "carla_msgs/CarlaEgoVehicleControl",
    "tf2_msgs/TFMessage",
    "derived_object_msgs/ObjectArray",
)
# derived_object_msgs/Object classification for our classes; a van has no code of its own, so it
# is OTHER_VEHICLE (which the adapter reads as a car); a UAV is no CARLA actor: not published.
OBJECT_CLASS = {"car": 6, "truck": 7, "van": 9}
# rosbag2's default QoS for a recorded topic (reliable, volatile, keep last), as `ros2 bag record`
# writes it into metadata.yaml.
QOS = (
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n"
    "  deadline:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n  liveliness: 1\n"
    "  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  avoid_ros_namespace_conventions: false"
)


# --- roles and names -----------------------------------------------------------------------------
def role_of(agent: str) -> str:
    """ego → ego_vehicle, cavK → heroK, uavK → droneK."""
    if agent == schema.EGO:
        return EGO_ROLE
    m = re.fullmatch(r"(cav|uav)(\d)", agent)
    if m is None:
        raise ValueError(f"{agent!r} is not an agent name")
    return f"{ROLE_PREFIX[m.group(1)]}{m.group(2)}"


def roles() -> dict[str, str]:
    """role → agent for every collaborator the contract allows (docs/data-contract.md §1)."""
    agents = schema.GROUND_COLLABORATORS + schema.AERIAL_COLLABORATORS
    return {role_of(a): a for a in agents}


def topic_map_toml(scenario: str | None = None) -> str:
    """The topic map a user of these bags passes with `--topic-map`: the ego role, every role's
    agent, and the scenario (the bag has none)."""
    lines = [f'ego_role = "{EGO_ROLE}"']
    if scenario is not None:
        lines.append(f'scenario = "{scenario}"')
    lines += ["", "[roles]"] + [f'{r} = "{a}"' for r, a in roles().items()]
    return "\n".join(lines) + "\n"


def short_name(trial_id: str, scenario: str) -> str:
    """The trial's name without the scenario ('overtaking-0003' → '0003'): what its recording is
    called, so the scenario is not in its name and `{scenario}-{name}`, the id the adapters
    make of it, is the original id."""
    name = trial_id.removeprefix(f"{scenario}-")
    return name or trial_id


# --- small helpers -------------------------------------------------------------------------------
def _at(stream: list[Stamped] | None) -> dict[int, object]:
    return {s.t_ns: s.value for s in stream or []}


def _stamp(t_ns: int) -> dict:
    return {"sec": t_ns // NS_PER_S, "nanosec": t_ns % NS_PER_S}


def _header(t_ns: int, frame: str) -> dict:
    return {"stamp": _stamp(t_ns), "frame_id": frame}


def _xyz(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _pose_msg(pose: np.ndarray) -> dict:
    t, q = split_pose(pose)
    return {"position": _xyz(t), "orientation": dict(zip("xyzw", q.tolist()))}


def _transform(t_ns: int, parent: str, child: str, pose: np.ndarray) -> dict:
    t, q = split_pose(pose)
    return {
        "header": _header(t_ns, parent),
        "child_frame_id": child,
        "transform": {"translation": _xyz(t), "rotation": dict(zip("xyzw", q.tolist()))},
    }


def _decode_jpeg(jpeg: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("the trial holds an image OpenCV cannot decode")
    return img


# --- cameras and depth ---------------------------------------------------------------------------
def depth_intrinsics(rgb: CameraIntrinsics, size: tuple[int, int]) -> CameraIntrinsics:
    """A CARLA camera of `size` (w, h) with the RGB camera's horizontal FOV: square pixels, the
    principal point at the centre, as carla-ros-bridge's camera_info computes it."""
    w, h = size
    f = rgb.fx * w / rgb.width
    return CameraIntrinsics(w, h, f, f, w / 2, h / 2)


def _rays(k: CameraIntrinsics) -> np.ndarray:
    """(h, w, 3) optical-frame rays through pixel centres, z = 1 (so depth = the ray's scale)."""
    u, v = np.meshgrid(np.arange(k.width) + 0.5, np.arange(k.height) + 0.5)
    return np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], -1)


def resample_depth(depth_mm: np.ndarray, rgb: CameraIntrinsics, dk: CameraIntrinsics) -> np.ndarray:
    """Our (H, W) uint16 mm depth, registered to `rgb`, as the depth camera `dk` at the same mount
    sees it: each pixel takes the RGB pixel its ray passes through (nearest); 0 mm (no return) and
    rays outside the RGB image are NaN. (h, w) float32 metres."""
    rays = _rays(dk)
    u = np.floor(rays[..., 0] * rgb.fx + rgb.cx).astype(np.int64)
    v = np.floor(rays[..., 1] * rgb.fy + rgb.cy).astype(np.int64)
    inside = (u >= 0) & (u < depth_mm.shape[1]) & (v >= 0) & (v < depth_mm.shape[0])
    mm = np.zeros(u.shape, np.float64)
    mm[inside] = depth_mm[v[inside], u[inside]]
    return np.where(mm > 0, mm / schema.DEPTH_MM_PER_M, np.nan).astype(np.float32)


def model_depth(
    dk: CameraIntrinsics,
    camera_to_world: np.ndarray,
    ground_z: float,
    points_camera: np.ndarray | None,
) -> np.ndarray:
    """(h, w) float32 metres of optical-axis depth for a trial without depth: the ray's depth to
    the horizontal plane z = `ground_z` (world), the nearer LiDAR return projected to a pixel
    where there is one (`points_camera`: (N, 3) in the camera's optical frame), CARLA_FAR_M
    where the ray meets neither."""
    rays = _rays(dk)
    r, o = camera_to_world[:3, :3], camera_to_world[:3, 3]
    down = rays @ r[2]  # world z of each ray (per unit optical depth)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (ground_z - o[2]) / down
    depth = np.where((down < 0) & (s > 0), s, CARLA_FAR_M)
    if points_camera is not None and len(points_camera):
        p = points_camera[points_camera[:, 2] > 0]
        u = np.floor(p[:, 0] / p[:, 2] * dk.fx + dk.cx).astype(np.int64)
        v = np.floor(p[:, 1] / p[:, 2] * dk.fy + dk.cy).astype(np.int64)
        ok = (u >= 0) & (u < dk.width) & (v >= 0) & (v < dk.height)
        np.minimum.at(depth, (v[ok], u[ok]), p[ok, 2])
    return depth.astype(np.float32)


def _camera_info(t_ns: int, frame: str, k: CameraIntrinsics) -> dict:
    return {
        "header": _header(t_ns, frame),
        "height": k.height,
        "width": k.width,
        "distortion_model": "plumb_bob",
        "d": [0.0] * 5,
        "k": [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
        "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "p": [k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def _image(t_ns: int, frame: str, bgra: np.ndarray, encoding: str, itemsize: int) -> dict:
    h, w = bgra.shape[:2]
    return {
        "header": _header(t_ns, frame),
        "height": h,
        "width": w,
        "encoding": encoding,
        "is_bigendian": 0,
        "step": w * itemsize,
        "data": np.ascontiguousarray(bgra).tobytes(),
    }


def _cloud(t_ns: int, frame: str, points: np.ndarray) -> dict:
    n = len(points)
    fields = [
        {"name": name, "offset": 4 * i, "datatype": 7, "count": 1}  # 7: PointField.FLOAT32
        for i, name in enumerate(schema.LIDAR_COLUMNS)
    ]
    return {
        "header": _header(t_ns, frame),
        "height": 1,
        "width": n,
        "fields": fields,
        "is_bigendian": False,
        "point_step": 16,
        "row_step": 16 * n,
        "data": np.ascontiguousarray(points, dtype="<f4").tobytes(),
        "is_dense": True,
    }


def _control(t_ns: int, action: dict) -> dict:
    return {
        "header": _header(t_ns, WORLD),
        "throttle": float(action.get("throttle", 0.0)),
        "steer": float(action.get("steer", 0.0)),
        "brake": float(action.get("brake_raw", action["brake"])),
        "hand_brake": False,
        "reverse": False,
        "gear": 1,
        "manual_gear_shift": False,
    }


def _objects(t_ns: int, actors: dict) -> dict:
    """Our actors message as the bridge's ObjectArray: each box's pose at its bottom centre (the
    CARLA actor origin the bridge publishes), yaw about +z, BOX of its sides."""
    zero = {"x": 0.0, "y": 0.0, "z": 0.0}
    objects = []
    for a in actors.get("actors", []):
        if a["class"] not in OBJECT_CLASS:
            continue
        pose = np.eye(4)
        c, s = math.cos(a["yaw"]), math.sin(a["yaw"])
        pose[:2, :2] = [[c, -s], [s, c]]
        pose[:3, 3] = [a["center"][0], a["center"][1], a["center"][2] - a["size"][2] / 2]
        objects.append(
            {
                "header": _header(t_ns, WORLD),
                "id": int(a["id"]),
                "detection_level": 1,
                "object_classified": True,
                "pose": _pose_msg(pose),
                "twist": {"linear": _xyz(a["velocity"]), "angular": zero},
                "accel": {"linear": zero, "angular": zero},
                "polygon": {"points": []},
                "shape": {
                    "type": 1,  # SolidPrimitive.BOX
                    "dimensions": [float(v) for v in a["size"]],
                    "polygon": {"points": []},
                },
                "classification": OBJECT_CLASS[a["class"]],
                "classification_certainty": 255,
                "classification_age": 1,
            }
        )
    return {"header": _header(t_ns, WORLD), "objects": objects}


# --- carla-ros-bridge bag ------------------------------------------------------------------------
@dataclass(frozen=True)
class BagOptions:
    depth: tuple[int, int] | None = None  # (w, h) of a depth camera beside each RGB camera
    objects: bool = False  # the bridge's /carla/objects (simulator ground truth)
    compressed: bool = False  # rgb_front/image/compressed beside (or, raw=False, instead of) raw
    raw: bool = True  # rgb_front/image (sensor_msgs/Image bgra8)
    async_tf: bool = False  # map → sensor transforms (the bridge's asynchronous mode)


class _Bag:
    """One ROS 2 MCAP being written: schemas registered once, messages counted per topic for
    metadata.yaml."""

    def __init__(self, f):
        self.writer = Writer(f)
        self.schemas = {
            n: self.writer.register_msgdef(ros_type(n), full_definition(n)) for n in ROS_TYPES
        }
        self.schemas["rosgraph_msgs/Clock"] = self.writer.register_msgdef(CLOCK_TYPE, CLOCK_DEF)
        self.counts: dict[str, tuple[str, int]] = {}
        self.first = self.last = None

    def put(self, topic: str, type_name: str, msg: dict, log_ns: int) -> None:
        sch = self.schemas[type_name]
        self.writer.write_message(topic, sch, msg, log_time=log_ns, publish_time=log_ns)
        kind, n = self.counts.get(topic, (sch.name, 0))
        self.counts[topic] = (kind, n + 1)
        self.first = log_ns if self.first is None else min(self.first, log_ns)
        self.last = log_ns if self.last is None else max(self.last, log_ns)


def write_carla_bag(rec: Recording, folder: Path, options: BagOptions = BagOptions()) -> Path:
    """Write `rec` as a rosbag2 folder `folder` (metadata.yaml + `<name>_0.mcap`, `name` the
    folder's name), as carla-ros-bridge publishes and `ros2 bag record` stores it (module
    docstring). Returns the folder."""
    folder.mkdir(parents=True, exist_ok=False)
    file_name = f"{folder.name}_0.mcap"
    with open(folder / file_name, "wb") as f:
        bag = _Bag(f)
        _BridgeTicks(rec, options, bag).write()
        bag.writer.finish()
    _write_metadata(folder, file_name, bag)
    return folder


class _BridgeTicks:
    """What the bridge publishes at each simulation tick of the trial, written to `bag`."""

    def __init__(self, rec: Recording, options: BagOptions, bag: _Bag):
        self.rec, self.options, self.bag = rec, options, bag
        agents = rec.agents
        self.images = {a: _at(rec.images.get(a)) for a in agents}
        self.lidar = {a: _at(rec.lidar.get(a)) for a in agents}
        self.depth = {a: _at(rec.depth.get(a)) for a in agents}
        self.poses = {a: _at(rec.poses.get(a)) for a in agents}
        self.speeds = {a: _at(rec.speeds.get(a)) for a in agents}
        self.actions, self.actors = _at(rec.actions), _at(rec.actors)
        self.action_times = sorted(self.actions)
        self._log = LOG_EPOCH_NS

    def write(self) -> None:
        streams = (*self.images.values(), *self.lidar.values(), *self.poses.values())
        times = {t for d in streams for t in d} | set(self.actions)
        if self.options.objects:
            times |= set(self.actors)
        for t in sorted(times):
            self._log = LOG_EPOCH_NS + t
            self.put("/clock", "rosgraph_msgs/Clock", {"clock": _stamp(t)})
            self.put("/tf", "tf2_msgs/TFMessage", {"transforms": self.transforms(t)})
            for agent in self.rec.agents:
                self.agent(agent, t)
            if t in self.actions:
                self.action(t)
            if self.options.objects and t in self.actors:
                self.put(
                    "/carla/objects", "derived_object_msgs/ObjectArray", _objects(t, self.actors[t])
                )

    def put(self, topic: str, type_name: str, msg: dict) -> None:
        # the recorder receives each message of a tick a microsecond after the one before
        self._log += 1000
        self.bag.put(topic, type_name, msg, self._log)

    def transforms(self, t: int) -> list[dict]:
        out = []
        for agent in self.rec.agents:
            role, pose = role_of(agent), self.poses[agent].get(t)
            if pose is not None:
                out.append(_transform(t, WORLD, role, pose))
            mounts = []
            if t in self.lidar[agent] and agent in self.rec.lidar_mounts:
                mounts.append((LIDAR, self.rec.lidar_mounts[agent]))
            if t in self.images[agent] and agent in self.rec.camera_mounts:
                mounts.append((RGB, self.rec.camera_mounts[agent]))
                if self.options.depth is not None:  # mounted with the RGB camera
                    mounts.append((DEPTH_CAM, self.rec.camera_mounts[agent]))
            for sensor, mount in mounts:
                child = f"{role}/{sensor}"
                if not self.options.async_tf:
                    out.append(_transform(t, role, child, mount))
                elif pose is not None:
                    out.append(_transform(t, WORLD, child, pose @ mount))
        return out

    def agent(self, agent: str, t: int) -> None:
        role = role_of(agent)
        base = f"/carla/{role}"
        jpeg, cam = self.images[agent].get(t), self.rec.cameras.get(agent)
        if jpeg is not None:
            self.camera(agent, t, jpeg, cam)
        points = self.lidar[agent].get(t)
        if points is not None:
            cloud = _cloud(t, f"{role}/{LIDAR}", points)
            self.put(f"{base}/{LIDAR}", "sensor_msgs/PointCloud2", cloud)
        pose = self.poses[agent].get(t)
        if pose is not None:
            speed = float(self.speeds[agent].get(t, 0.0))
            zero = {"x": 0.0, "y": 0.0, "z": 0.0}
            odom = {
                "header": _header(t, WORLD),
                "child_frame_id": role,
                "pose": {"pose": _pose_msg(pose), "covariance": [0.0] * 36},
                "twist": {
                    "twist": {"linear": _xyz((speed, 0.0, 0.0)), "angular": zero},
                    "covariance": [0.0] * 36,
                },
            }
            self.put(f"{base}/odometry", "nav_msgs/Odometry", odom)

    def camera(self, agent: str, t: int, jpeg: bytes, cam: CameraIntrinsics | None) -> None:
        role = role_of(agent)
        base, frame = f"/carla/{role}/{RGB}", f"{role}/{RGB}"
        if self.options.raw:
            bgra = cv2.cvtColor(_decode_jpeg(jpeg), cv2.COLOR_BGR2BGRA)
            self.put(f"{base}/image", "sensor_msgs/Image", _image(t, frame, bgra, "bgra8", 4))
        if self.options.compressed:
            msg = {"header": _header(t, frame), "format": COMPRESSED_FORMAT, "data": jpeg}
            self.put(f"{base}/image/compressed", "sensor_msgs/CompressedImage", msg)
        if cam is None:
            return
        self.put(f"{base}/camera_info", "sensor_msgs/CameraInfo", _camera_info(t, frame, cam))
        if self.options.depth is None:
            return
        dk = depth_intrinsics(cam, self.options.depth)
        metres = self.depth_image(agent, t, cam, dk)
        if metres is None:
            return
        base, frame = f"/carla/{role}/{DEPTH_CAM}", f"{role}/{DEPTH_CAM}"
        self.put(
            f"{base}/image", "sensor_msgs/Image", _image(t, frame, metres.astype("<f4"), "32FC1", 4)
        )
        self.put(f"{base}/camera_info", "sensor_msgs/CameraInfo", _camera_info(t, frame, dk))

    def depth_image(
        self, agent: str, t: int, cam: CameraIntrinsics, dk: CameraIntrinsics
    ) -> np.ndarray | None:
        """The depth camera's image at t: our depth resampled where the trial has it, else the
        ground-plane + LiDAR model (module docstring); None without the poses the model needs."""
        ours = self.depth[agent].get(t)
        if ours is not None:
            return resample_depth(ours, cam, dk)
        pose, mount = self.poses[agent].get(t), self.rec.camera_mounts.get(agent)
        ego = self.poses.get(schema.EGO, {}).get(t)
        if pose is None or mount is None or ego is None:
            return None
        points, in_camera = self.lidar[agent].get(t), None
        if points is not None and agent in self.rec.lidar_mounts:
            to_camera = np.linalg.inv(mount) @ self.rec.lidar_mounts[agent]
            xyz = points[:, :3].astype(np.float64)
            in_camera = xyz @ to_camera[:3, :3].T + to_camera[:3, 3]
        return model_depth(dk, pose @ mount, float(ego[2, 3]), in_camera)

    def action(self, t: int) -> None:
        action = self.actions[t]
        k = self.action_times.index(t)
        speed = float(action.get("speed", 0.0))
        # CarlaEgoVehicleStatus.acceleration: the speed's backward difference (ours records none)
        accel = 0.0
        if k > 0:
            t0 = self.action_times[k - 1]
            accel = (speed - float(self.actions[t0].get("speed", 0.0))) * NS_PER_S / (t - t0)
        pose = self.poses.get(schema.EGO, {}).get(t)
        quat = split_pose(pose)[1] if pose is not None else np.array([0.0, 0.0, 0.0, 1.0])
        zero = {"x": 0.0, "y": 0.0, "z": 0.0}
        status = {
            "header": _header(t, WORLD),
            "velocity": speed,
            "acceleration": {"linear": _xyz((accel, 0.0, 0.0)), "angular": zero},
            "orientation": dict(zip("xyzw", quat.tolist())),
            "control": _control(t, action),
        }
        base = f"/carla/{EGO_ROLE}"
        self.put(f"{base}/vehicle_status", "carla_msgs/CarlaEgoVehicleStatus", status)
        self.put(
            f"{base}/vehicle_control_cmd", "carla_msgs/CarlaEgoVehicleControl", _control(t, action)
        )


def _write_metadata(folder: Path, file_name: str, bag: _Bag) -> None:
    """rosbag2's metadata.yaml (format version 5, ROS 2 Humble) for a single-file MCAP bag."""
    start, duration = bag.first or 0, (bag.last or 0) - (bag.first or 0)
    total = sum(n for _, n in bag.counts.values())
    info = {
        "version": 5,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": total,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": topic,
                    "type": kind,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": QOS,
                },
                "message_count": n,
            }
            for topic, (kind, n) in sorted(bag.counts.items())
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [file_name],
        "files": [
            {
                "path": file_name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": total,
            }
        ],
    }
    text = yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False)
    (folder / "metadata.yaml").write_text(text)


# --- COOPERNAUT / AutoCast episode ---------------------------------------------------------------
AUTOCAST_SCENE = {name: n for n, name in coopernaut.AUTOCAST_SCENARIOS.items()}
# CARLA blueprint ids for our classes (coopernaut.BLUEPRINT_CLASSES reads them back); a UAV is no
# CARLA vehicle: a blueprint outside `vehicle.*` keeps it out of the ground-truth vehicles.
BLUEPRINT = {
    "car": "vehicle.tesla.model3",
    "van": "vehicle.mercedes.sprinter",
    "truck": "vehicle.carlamotors.carlacola",
    "uav": "sensor.other.uav",
}
FIRST_ACTOR_ID = 200  # CARLA numbers actors from the map's own; ours from 0


def carla_transform(pose: np.ndarray) -> dict:
    """Our right-handed pose → a CARLA transform {x, y, z, roll, pitch, yaw} (left-handed, degrees):
    the inverse of handedness.carla_transform_to_pose."""
    m = handedness.pose_to_right_handed(pose)  # S T S: its own inverse
    r = m[:3, :3]
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, r[2, 0]))))
    yaw = math.degrees(math.atan2(r[1, 0], r[0, 0]))
    roll = math.degrees(math.atan2(-r[2, 1], r[2, 2]))
    x, y, z = (float(v) for v in m[:3, 3])
    return {"x": x, "y": y, "z": z, "roll": roll, "pitch": pitch, "yaw": yaw}


def _box_pose(actor: dict) -> np.ndarray:
    """A box's CARLA-origin pose (bottom centre, yaw about +z), right-handed."""
    c, s = math.cos(actor["yaw"]), math.sin(actor["yaw"])
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = [
        actor["center"][0],
        actor["center"][1],
        actor["center"][2] - actor["size"][2] / 2,
    ]
    return pose


def agent_actor_ids(rec: Recording) -> dict[str, int]:
    """Our actor id of each agent: the box whose centre is nearest the agent's position in the
    ground plane, within the box (half its diagonal), at the agent's first pose with actors."""
    actors = _at(rec.actors)
    out: dict[str, int] = {}
    for agent in rec.agents:
        for s in rec.poses.get(agent, []):
            if s.t_ns not in actors:
                continue
            xy = s.value[:2, 3]
            best = min(
                actors[s.t_ns]["actors"],
                key=lambda a: math.hypot(a["center"][0] - xy[0], a["center"][1] - xy[1]),
                default=None,
            )
            if best is not None:
                reach = math.hypot(best["size"][0], best["size"][1]) / 2
                if math.hypot(best["center"][0] - xy[0], best["center"][1] - xy[1]) <= reach:
                    out[agent] = int(best["id"])
            break
        if agent not in out:
            raise ValueError(
                f"{rec.path}: no ground-truth box holds {agent}: AutoCast needs each agent's "
                "other_actors entry (its bounding box places the LiDAR)"
            )
    return out


def autocast_ids(rec: Recording) -> tuple[dict[str, int], dict[int, int]]:
    """(agent → AutoCast actor id, our actor id → AutoCast id): agents first in our agent order
    (the adapter numbers collaborators by id), then every other actor in id order."""
    ours = agent_actor_ids(rec)
    agents = {a: FIRST_ACTOR_ID + k for k, a in enumerate(rec.agents)}
    ids = {ours[a]: agents[a] for a in rec.agents}
    others = sorted({int(a["id"]) for s in rec.actors for a in s.value["actors"]} - set(ids))
    ids.update({oid: FIRST_ACTOR_ID + len(agents) + k for k, oid in enumerate(others)})
    return agents, ids


def autocast_lidar_mount(extent_z: float) -> np.ndarray:
    """Where the adapter puts an AutoCast LiDAR (coopernaut._lidar_mount), right-handed."""
    height = 2 * abs(extent_z) + coopernaut.LIDAR_ROOF_TOP_M
    return handedness.carla_transform_to_pose(
        0.0, 0.0, height, 0.0, 0.0, coopernaut.LIDAR_YAW_CORRECTION_DEG
    )


@dataclass
class AutocastResult:
    episode: Path
    agents: dict[str, int]  # agent → AutoCast actor id
    max_time_shift_ns: int  # the most a time moved onto AutoCast's 20 Hz frame grid


def write_autocast_episode(rec: Recording, episode: Path) -> AutocastResult:
    """Write `rec` as an AutoCast episode folder (module docstring)."""
    agents, ids = autocast_ids(rec)
    our_id = {a: next(o for o, c in ids.items() if c == agents[a]) for a in agents}
    poses, speeds, lidar = (
        {a: _at(rec.poses.get(a)) for a in rec.agents},
        {a: _at(rec.speeds.get(a)) for a in rec.agents},
        {a: _at(rec.lidar.get(a)) for a in rec.agents},
    )
    actions, actors, images = _at(rec.actions), _at(rec.actors), _at(rec.images.get(schema.EGO))
    ego_id = agents[schema.EGO]
    (episode / coopernaut.MEASUREMENTS).mkdir(parents=True, exist_ok=False)
    for a in rec.agents:
        if a in rec.lidar:
            (episode / f"{agents[a]}_LIDAR").mkdir()
    if images:
        (episode / f"{ego_id}_RGB").mkdir()
    extent_z: dict[str, float] = {}  # per agent, as first written: the adapter's LiDAR mount
    shift, seen = 0, set()
    period = NS_PER_S / coopernaut.CARLA_FPS
    for t in sorted(poses[schema.EGO]):
        if t not in actions:
            continue
        frame = int(round(t / period))
        shift = max(shift, abs(int(round(frame * period)) - t))
        if frame in seen:
            raise ValueError(f"{rec.path}: two frames fall on AutoCast frame {frame} (20 Hz)")
        seen.add(frame)
        name = f"{frame:05d}"
        boxes = {int(a["id"]): a for a in actors.get(t, {"actors": []})["actors"]}
        other = {}
        for oid, box in sorted(boxes.items()):
            agent = next((a for a, o in our_id.items() if o == oid), None)
            pose = poses[agent].get(t) if agent is not None else None
            entry = _other_actor(box, pose, speeds[agent].get(t) if agent else None)
            if agent is not None:
                extent_z.setdefault(agent, entry["bounding_box"]["extent_z"])
            other[str(ids[oid])] = entry
        action = actions[t]
        ego_speed = float(speeds[schema.EGO].get(t, action.get("speed", 0.0)))
        heading = poses[schema.EGO][t][:3, 0] * ego_speed
        m = {
            "ego_vehicle_id": ego_id,
            "brake": float(action.get("brake_raw", action["brake"])),
            "throttle": float(action.get("throttle", 0.0)),
            "steer": float(action.get("steer", 0.0)),
            "ego_vehicle_can_speed": ego_speed,
            "ego_velocity": {"vx": heading[0], "vy": -heading[1], "vz": heading[2]},
            "ego_vehicle_transform": carla_transform(poses[schema.EGO][t]),
            "other_actors": other,
        }
        (episode / coopernaut.MEASUREMENTS / f"{name}.json").write_text(
            json.dumps(m, sort_keys=True, indent=4)
        )
        for a in rec.agents:
            points = lidar[a].get(t)
            if points is None or a not in rec.lidar_mounts or a not in extent_z:
                continue
            np.save(
                episode / f"{agents[a]}_LIDAR" / f"{name}.npy",
                _autocast_points(points, rec.lidar_mounts[a], extent_z[a]),
            )
        if t in images:
            cv2.imwrite(str(episode / f"{ego_id}_RGB" / f"{name}.png"), _decode_jpeg(images[t]))
    return AutocastResult(episode, agents, shift)


def _other_actor(box: dict, pose: np.ndarray | None, speed: float | None) -> dict:
    """One `other_actors` entry: an agent at its own pose (the box offset from it), any other actor
    at its box's bottom centre; half sizes; speeds; CARLA frames (y negated)."""
    origin = pose if pose is not None else _box_pose(box)
    local = np.linalg.inv(origin) @ np.array([*box["center"], 1.0])
    vx, vy, vz = (float(v) for v in box["velocity"])
    return {
        "type": BLUEPRINT[box["class"]],
        "transform": carla_transform(origin),
        "velocity": float(speed) if speed is not None else math.hypot(vx, vy),
        "velocity_vec": {"vx": vx, "vy": -vy, "vz": vz},
        "bounding_box": {
            "loc_x": float(local[0]),
            "loc_y": -float(local[1]),
            "loc_z": float(local[2]),
            "extent_x": box["size"][0] / 2,
            "extent_y": box["size"][1] / 2,
            "extent_z": box["size"][2] / 2,
        },
    }


def _autocast_points(points: np.ndarray, mount: np.ndarray, extent_z: float) -> np.ndarray:
    """Our (N, 4) points (sensor frame, right-handed) → what AutoCast stores: (N, 3) float32 in
    the LiDAR frame the adapter assumes, CARLA-handed (y negated), z negated."""
    a = np.linalg.inv(autocast_lidar_mount(extent_z)) @ mount
    xyz = points[:, :3].astype(np.float64) @ a[:3, :3].T + a[:3, 3]
    xyz[:, 1] = -xyz[:, 1]
    xyz[:, 2] = -xyz[:, 2]
    return xyz.astype(np.float32)


def autocast_parent(out: Path, scenario: str) -> Path:
    """Where an episode of `scenario` goes under `out`: `AutoCast_<N>/` for the three scenes
    AutoCast has (COOPERNAUT README: 6 overtaking, 8 left turn, 10 red light), which is how its
    data names the scenario; `out` itself for the others, which then read as unknown."""
    scene = AUTOCAST_SCENE.get(scenario)
    return out / f"AutoCast_{scene}" if scene is not None else out

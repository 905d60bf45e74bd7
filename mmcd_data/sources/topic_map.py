"""How a ROS 2 recording maps onto mmcd agents and streams (docs/data-contract.md §2.3).

The built-in default follows carla-ros-bridge (ROS 2): every vehicle is a role under
`/carla/<role>/…` (camera `<sensor>/image` sensor_msgs/Image bgra8 with `<sensor>/camera_info`,
LiDAR `lidar` sensor_msgs/PointCloud2, `odometry` nav_msgs/Odometry, `vehicle_status`
carla_msgs/CarlaEgoVehicleStatus, `vehicle_control_cmd` carla_msgs/CarlaEgoVehicleControl) and
`/tf` carries `map` → `<role>` and `<role>` → `<role>/<sensor>`; `/carla/objects`
(derived_object_msgs/ObjectArray, in `map`) holds every vehicle's box, read as the ground-truth
actors (`objects_topic`, `objects_pose`). `manifests/topic_map_carla.toml`
is the same default written out (a test keeps the two equal); a TOML file given with
`--topic-map` overrides any of its keys.
"""

from __future__ import annotations

import fnmatch
import re
import tomllib
from dataclasses import dataclass, field, replace

from mmcd_data import schema
from mmcd_data.errors import UserError

CAMERA, LIDAR, ODOMETRY, STATUS, CONTROL = "camera", "lidar", "odometry", "status", "control"
# A depth camera: its image becomes the front camera's depth channel, as it is when it has the
# camera's pose and size (carla-ros-bridge's `depth_front` placed with `rgb_front`), registered by
# reprojection when its own camera_info and /tf mount say otherwise (sources/ros2_optional.py).
DEPTH = "depth"
STREAMS = (DEPTH, CAMERA, LIDAR, ODOMETRY, STATUS, CONTROL)  # depth first: it claims its topic
STREAM_TYPES = {
    DEPTH: ("sensor_msgs/msg/Image",),
    CAMERA: ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"),
    LIDAR: ("sensor_msgs/msg/PointCloud2",),
    ODOMETRY: ("nav_msgs/msg/Odometry",),
    STATUS: ("carla_msgs/msg/CarlaEgoVehicleStatus",),
    CONTROL: ("carla_msgs/msg/CarlaEgoVehicleControl",),
}
TF_TYPE = "tf2_msgs/msg/TFMessage"
OBJECTS_TYPE = "derived_object_msgs/msg/ObjectArray"
# Where an Object's pose sits on its box: carla-ros-bridge publishes the CARLA actor's transform,
# whose origin is under the box at the bottom ("bottom"); derived_object_msgs (a SolidPrimitive
# is centred on 0, 0, 0) puts it at the box centre ("center").
OBJECTS_POSES = ("bottom", "center")
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POINTCLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
# A PointCloud2 topic whose name says semantic (carla-ros-bridge names the sensor by its id, e.g.
# /carla/<role>/semantic_lidar) is CARLA's semantic LiDAR: x, y, z, CosAngle, ObjIdx, ObjTag, no
# intensity. No LiDAR pattern takes it (a `lidar*` would take `lidar_semantic`); the adapter notes
# it as ignored. A semantic cloud under another name is told by its fields when it is read.
SEMANTIC_LIDAR_GLOB = "*semantic*"
ROLE_TOPIC_RE = re.compile(r"^/carla/([^/]+)/(.+)$")
WORLD_FRAMES = ("map", "world")

DEFAULT_PATTERNS = {
    DEPTH: ("depth_front/image", "*depth*/image"),
    CAMERA: (
        "rgb_front/image",
        "rgb_front/image/compressed",
        "*rgb*/image",
        "*rgb*/image/compressed",
        "*/image",
        "*/image/compressed",
    ),
    LIDAR: ("lidar", "lidar/point_cloud", "lidar/*/point_cloud", "lidar*"),
    ODOMETRY: ("odometry", "odom"),
    STATUS: ("vehicle_status",),
    CONTROL: ("vehicle_control_cmd", "vehicle_control_cmd_manual"),
}


@dataclass(frozen=True)
class TopicMap:
    ego_role: str = "ego_vehicle"
    # carla-ros-bridge publishes right-handed ROS frames already (see sources/handedness.py)
    left_handed: bool = False
    time_source: str = "header"  # "header": header.stamp (sim time); "log": the MCAP log time
    brake_threshold: float | None = None  # set: overrides SourceOptions.brake_threshold
    scenario: str | None = None
    roles: dict[str, str] = field(default_factory=dict)  # role → agent ("cav2", "uav1")
    topics: dict[str, str] = field(
        default_factory=dict
    )  # topic → "agent.stream", wins over patterns
    patterns: dict[str, tuple[str, ...]] = field(default_factory=lambda: dict(DEFAULT_PATTERNS))
    tf_topics: tuple[str, ...] = ("/tf", "/tf_static")
    # ground-truth boxes (OBJECTS_TYPE) read into Recording.actors; "" reads none
    objects_topic: str = "/carla/objects"
    objects_pose: str = "bottom"  # one of OBJECTS_POSES


def load_topic_map(path: str | None) -> TopicMap:
    """The default map, with the keys of the TOML file at `path` (if any) overriding it."""
    if path is None:
        return TopicMap()
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise UserError(f"{path}: cannot read topic map ({e})") from None
    return topic_map_from_dict(data, path)


def topic_map_from_dict(data: dict, where: str = "topic map") -> TopicMap:
    known = {
        "ego_role",
        "left_handed",
        "time_source",
        "brake_threshold",
        "scenario",
        "roles",
        "topics",
        "patterns",
        "tf_topics",
        "objects_topic",
        "objects_pose",
    }
    unknown = sorted(set(data) - known)
    if unknown:
        raise UserError(
            f"{where}: unknown keys {', '.join(unknown)}; expected {', '.join(sorted(known))}"
        )
    base = TopicMap()
    patterns = dict(base.patterns)
    for stream, pats in data.get("patterns", {}).items():
        if stream not in STREAMS:
            raise UserError(f"{where}: [patterns] {stream!r} is not one of {', '.join(STREAMS)}")
        patterns[stream] = tuple(pats)
    for topic, target in data.get("topics", {}).items():
        agent, _, stream = str(target).partition(".")
        if not schema.is_agent(agent) or stream not in STREAMS:
            raise UserError(
                f"{where}: [topics] {topic!r} = {target!r} must be 'agent.stream' with agent "
                f"ego/cavN/uavN and stream one of {', '.join(STREAMS)}"
            )
    for role, agent in data.get("roles", {}).items():
        if not schema.is_agent(agent):
            raise UserError(
                f"{where}: [roles] {role!r} = {agent!r} is not an agent name (ego, cav1…, uav1…)"
            )
    if data.get("time_source", "header") not in ("header", "log"):
        raise UserError(f"{where}: time_source must be 'header' or 'log'")
    if not isinstance(data.get("objects_topic", ""), str):
        raise UserError(f'{where}: objects_topic must be a topic name ("" reads none)')
    if data.get("objects_pose", "bottom") not in OBJECTS_POSES:
        raise UserError(f"{where}: objects_pose must be one of {', '.join(OBJECTS_POSES)}")
    simple = {
        k: data[k]
        for k in (
            "ego_role",
            "left_handed",
            "time_source",
            "brake_threshold",
            "scenario",
            "objects_topic",
            "objects_pose",
        )
        if k in data
    }
    return replace(
        base,
        **simple,
        roles=dict(data.get("roles", {})),
        topics=dict(data.get("topics", {})),
        patterns=patterns,
        tf_topics=tuple(data.get("tf_topics", base.tf_topics)),
    )


@dataclass(frozen=True)
class ResolvedTopics:
    streams: dict[tuple[str, str], str]  # (agent, stream) → topic
    frames: dict[str, str]  # agent → its base frame in /tf (the role name)
    tf_topics: tuple[str, ...]
    objects: str | None = None  # the topic of ground-truth boxes (OBJECTS_TYPE), if the bag has it
    semantic_lidar: tuple[str, ...] = ()  # semantic LiDAR topics no stream took (noted, not read)

    def topic(self, agent: str, stream: str) -> str | None:
        return self.streams.get((agent, stream))

    @property
    def agents(self) -> list[str]:
        return sorted({a for a, _ in self.streams}, key=schema.agent_sort_key)


def _match_role_streams(
    suffixes: dict[str, str], types: dict[str, str], patterns: dict[str, tuple[str, ...]]
) -> dict[str, str]:
    """For one role: stream → topic, taking the first pattern that matches a topic of the right type
    that no earlier stream took (so the camera's `*/image` never takes the depth camera's image)."""
    found: dict[str, str] = {}
    for stream in STREAMS:
        for pattern in patterns.get(stream, ()):
            hits = sorted(
                t
                for suffix, t in suffixes.items()
                if fnmatch.fnmatchcase(suffix, pattern)
                and types[t] in STREAM_TYPES[stream]
                and t not in found.values()
                and not (stream == LIDAR and is_semantic_lidar_topic(suffix, types[t]))
            )
            if hits:
                found[stream] = hits[0]
                break
    return found


def is_semantic_lidar_topic(topic: str, ros_type: str) -> bool:
    return ros_type == POINTCLOUD_TYPE and fnmatch.fnmatchcase(topic.lower(), SEMANTIC_LIDAR_GLOB)


def resolve_topics(types: dict[str, str], tmap: TopicMap) -> ResolvedTopics:
    """Assign the recording's topics (topic → ROS type) to (agent, stream) per the topic map."""
    per_role: dict[str, dict[str, str]] = {}
    for topic in types:
        m = ROLE_TOPIC_RE.match(topic)
        if m:
            per_role.setdefault(m.group(1), {})[m.group(2)] = topic
    matched = {role: _match_role_streams(s, types, tmap.patterns) for role, s in per_role.items()}
    matched = {role: s for role, s in matched.items() if s}
    agent_of = _name_roles(sorted(matched), tmap)
    streams = {
        (agent_of[role], stream): topic
        for role, s in matched.items()
        for stream, topic in s.items()
    }
    for topic, target in tmap.topics.items():
        if topic in types:
            agent, _, stream = target.partition(".")
            streams[(agent, stream)] = topic
    frames = {agent: role for role, agent in agent_of.items()}
    taken = set(streams.values())
    return ResolvedTopics(
        streams,
        frames,
        tuple(t for t in tmap.tf_topics if types.get(t) == TF_TYPE),
        tmap.objects_topic if types.get(tmap.objects_topic) == OBJECTS_TYPE else None,
        tuple(
            sorted(
                t for t, ty in types.items() if is_semantic_lidar_topic(t, ty) and t not in taken
            )
        ),
    )


def _name_roles(roles: list[str], tmap: TopicMap) -> dict[str, str]:
    """Ego role → ego, roles named in the map → their agent, the rest → cav1, cav2… in sorted
    order."""
    agent_of = {r: schema.EGO for r in roles if r == tmap.ego_role}
    agent_of.update({r: tmap.roles[r] for r in roles if r in tmap.roles})
    taken = set(agent_of.values())
    free = (f"cav{i}" for i in range(1, 10) if f"cav{i}" not in taken)
    for role in roles:
        if role not in agent_of:
            agent_of[role] = next(free, None)
    return {r: a for r, a in agent_of.items() if a is not None}

"""ROS 2 recordings as carla-ros-bridge writes them → `Recording` (docs/data-contract.md §2.3).

Streams are found by the topic map (sources/topic_map.py); messages are decoded with
mcap-ros2-support from the schemas in the file; times are `header.stamp` (the simulation time the
bridge stamps in synchronous mode; the MCAP log time when a stamp is zero or `time_source="log"`).
A depth camera (sensor_msgs/Image 32FC1 metres or 16UC1 mm, the topic map's `depth` stream)
becomes the front camera's 16-bit millimetre depth channel: as it is at the camera's size and
intrinsics, registered by reprojection when it has its own camera_info and mount
(sources/ros2_optional.py), else left out with a note.
Poses come from nav_msgs/Odometry, or from /tf (`map`/`world` → `<role>`) when a role has no
odometry; sensor mounts from /tf or /tf_static (`<role>` → the sensor's header.frame_id; identity
when the sensor publishes in the vehicle frame itself; in the bridge's asynchronous mode, where
only `map` → sensor is published, the vehicle's pose inverted times that at the same stamp). The ego
action is CarlaEgoVehicleStatus.control (the control CARLA applied), else CarlaEgoVehicleControl
(the command); brake = raw ≥ threshold, raw kept as `brake_raw`. The ground-truth actors come
from the topic map's `objects_topic` (derived_object_msgs/ObjectArray, `/carla/objects` by
default; a bag without it has none): one schema.TOPIC_ACTORS dict per message, its cars and trucks
with no hazard (ros2_decode.object_boxes). With `left_handed = true` the map
declares CARLA-native frames, converted here (sources/handedness.py). Streams keep the
recording's log-time order with their own stamps, never re-sorted: stamps that go backwards are
left for validation to refuse.

Only the required streams (a camera or LiDAR per agent, the poses, the ego action) refuse a bag. An
optional one that does not fit is left out of the trial with a note naming the file, the topic and
the reason (validate.leave_out; docs/data-contract.md §3.6): a depth camera that cannot be
registered or does not decode, an objects topic of another type, of a frame that is not the
world's, or of invalid content (any message: the boxes of one frame are not dropped alone), and
a semantic LiDAR (ignored: it has no intensity).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap_ros2.decoder import DecoderFactory

from mmcd_data import schema
from mmcd_data.errors import DataError
from mmcd_data.recording.validate import LEFT_OUT, leave_out, normalised_note
from mmcd_data.sources import handedness
from mmcd_data.sources import ros2_decode as rd
from mmcd_data.sources.naming import UNKNOWN_SCENARIO, measured_rate_hz, trial_id_for
from mmcd_data.sources.options import SourceItem, SourceOptions
from mmcd_data.sources.ros2_bag import BagMessage, bag_files, merge_messages, topic_types
from mmcd_data.sources.ros2_optional import (
    OBJECTS_KIND,
    DepthCamera,
    finish_depth,
    objects_as_actors,
    semantic_note,
)
from mmcd_data.sources.topic_map import (
    CAMERA,
    CAMERA_INFO_TYPE,
    CONTROL,
    DEPTH,
    LIDAR,
    OBJECTS_TYPE,
    ODOMETRY,
    STATUS,
    WORLD_FRAMES,
    ResolvedTopics,
    TopicMap,
    load_topic_map,
    resolve_topics,
)
from mmcd_data.trial import Recording, Stamped, TrialInfo

# A mount composed from world poses differs between stamps by float rounding of the poses only;
# more than this (metres, or rotation matrix entries) means the sensor moves on the vehicle.
MOUNT_RIGID_TOL = 1e-4
# what decoding a message may raise; on a required topic it refuses the bag, on an optional one
# it leaves that topic out
DECODE_ERRORS = (
    ValueError,
    AttributeError,
    KeyError,
    TypeError,
    IndexError,
    struct.error,
    McapError,
)


def missing_requirements(resolved: ResolvedTopics) -> list[str]:
    """What a recording lacks to make ego frames: a sensor, a pose source and an action."""
    ego = schema.EGO
    missing = []
    if not (resolved.topic(ego, CAMERA) or resolved.topic(ego, LIDAR)):
        missing.append(
            "an ego camera or LiDAR (sensor_msgs/msg/Image, CompressedImage or PointCloud2)"
        )
    if not (resolved.topic(ego, ODOMETRY) or resolved.tf_topics):
        missing.append("an ego pose (nav_msgs/msg/Odometry or /tf)")
    if not (resolved.topic(ego, STATUS) or resolved.topic(ego, CONTROL)):
        missing.append(
            "an ego action (carla_msgs/msg/CarlaEgoVehicleStatus or CarlaEgoVehicleControl)"
        )
    return missing


def _refuse(path: str, types: dict[str, str], tmap: TopicMap, missing: list[str]) -> DataError:
    found = ", ".join(f"{t} ({ty})" for t, ty in sorted(types.items())) or "no topics"
    return DataError(
        path,
        f"cannot make ego frames (ego role {tmap.ego_role!r}): missing {'; '.join(missing)}; "
        f"found topics: {found}",
    )


class _Collector:
    """Decodes the messages of one recording into Recording streams."""

    def __init__(
        self,
        rec: Recording,
        resolved: ResolvedTopics,
        types: dict[str, str],
        tmap: TopicMap,
        threshold: float,
        files: list[str],
    ):
        self.rec, self.tmap, self.threshold, self.files = rec, tmap, threshold, files
        self.role_of = {topic: key for key, topic in resolved.streams.items()}
        info = {_camera_info_topic(t): a for (a, s), t in resolved.streams.items() if s == CAMERA}
        self.info_topics = {t: a for t, a in info.items() if types.get(t) == CAMERA_INFO_TYPE}
        # per agent its depth camera, and the topic of that camera's own calibration
        self.depth = {
            a: DepthCamera(t, _camera_info_topic(t))
            for (a, s), t in resolved.streams.items()
            if s == DEPTH
        }
        self.depth_info_topics = {
            d.info_topic: a
            for a, d in self.depth.items()
            if types.get(d.info_topic) == CAMERA_INFO_TYPE
        }
        self.tf_topics = set(resolved.tf_topics)
        self.objects_topic = resolved.objects
        self.objects: list[Stamped] = []  # per ObjectArray message, its [rd.ObjectBox]
        self.objects_normalised: list[float] = []  # kept apart: the objects may be left out
        self.left_out: set[str] = set()  # optional topics left out: their messages are skipped
        self.semantic: list[str] = []  # LiDAR topics whose clouds are CARLA's semantic LiDAR
        self.transforms: list[tuple[int, str, str, np.ndarray]] = []
        self.sensor_frames: dict[tuple[str, str], str] = {}
        self.normalised: list[float] = []  # how far each normalised quaternion was off unit norm
        self.status_actions: list[Stamped] = []
        self.control_actions: list[Stamped] = []
        self._decoders: dict[tuple[int, int], Callable[[bytes], Any]] = {}
        self._factory = DecoderFactory()

    def topics(self) -> set[str]:
        objects = {self.objects_topic} if self.objects_topic else set()
        depth_info = set(self.depth_info_topics)
        return set(self.role_of) | set(self.info_topics) | depth_info | self.tf_topics | objects

    def decode(self, m: BagMessage) -> Any:
        key = (m.file_index, m.channel.schema_id)
        if key not in self._decoders:
            decoder = self._factory.decoder_for(m.channel.message_encoding, m.schema)
            if decoder is None:
                raise ValueError(f"no ROS 2 decoder for encoding {m.channel.message_encoding!r}")
            self._decoders[key] = decoder
        return self._decoders[key](m.message.data)

    def time(self, msg: Any, m: BagMessage) -> int:
        stamp = rd.stamp_ns(msg.header) if self.tmap.time_source == "header" else 0
        return stamp if stamp > 0 else int(m.message.log_time)

    def add(self, m: BagMessage) -> None:
        """Decode one message into its stream. A message of an optional topic that does not
        decode leaves that topic out (a note); one of a required topic raises."""
        if m.topic in self.left_out:
            return
        optional = self.optional(m.topic)
        if optional is None:
            self._add(m)
            return
        try:
            self._add(m)
        except DECODE_ERRORS as e:
            self.leave_topic_out(
                m.topic,
                *optional,
                self.files[m.file_index],
                f"message at log time {m.message.log_time}: {e}",
            )

    def optional(self, topic: str) -> tuple[str, str] | None:
        """(note kind, what) of an optional topic: a depth camera, its calibration, the
        objects; None for a required one."""
        if topic == self.objects_topic:
            return OBJECTS_KIND, "ground-truth objects"
        agent = self.depth_info_topics.get(topic)
        if agent is None and self.role_of.get(topic, ("", ""))[1] == DEPTH:
            agent = self.role_of[topic][0]
        if agent is not None:
            return f"{agent}_depth_{LEFT_OUT}", f"{agent} depth"
        return None

    def leave_topic_out(self, topic: str, kind: str, what: str, file: str, reason: str) -> None:
        self.left_out.add(topic)
        if kind == OBJECTS_KIND:
            self.objects, self.objects_normalised = [], []
        else:  # a depth camera, or its calibration: the depth camera goes
            agent = next(a for a, d in self.depth.items() if topic in (d.topic, d.info_topic))
            self.left_out |= {self.depth[agent].topic, self.depth[agent].info_topic}
            del self.depth[agent]
        leave_out(self.rec, kind, what, f"{topic} in {file}", reason)

    def _add(self, m: BagMessage) -> None:
        msg = self.decode(m)
        if m.topic in self.tf_topics:
            self.transforms += rd.tf_transforms(msg, self.normalised)
            return
        if m.topic in self.info_topics:
            self.rec.cameras.setdefault(self.info_topics[m.topic], rd.camera_info(msg))
            return
        if m.topic in self.depth_info_topics:
            depth = self.depth[self.depth_info_topics[m.topic]]
            if depth.calibration is None:
                depth.calibration = rd.camera_info(msg)
            return
        if m.topic == self.objects_topic:
            boxes = rd.object_boxes(msg, self.objects_normalised)
            self.objects.append(Stamped(self.time(msg, m), boxes))
            return
        agent, stream = self.role_of[m.topic]
        t = self.time(msg, m)
        if stream == CAMERA:
            jpeg = rd.image_to_jpeg(msg) if hasattr(msg, "encoding") else rd.compressed_to_jpeg(msg)
            self.rec.images.setdefault(agent, []).append(Stamped(t, jpeg))
            self.sensor_frames.setdefault((agent, CAMERA), msg.header.frame_id.lstrip("/"))
        elif stream == DEPTH:  # the camera's depth once registered (sources/ros2_optional.py)
            depth = self.depth[agent]
            if not depth.images:
                depth.file, depth.frame = self.files[m.file_index], msg.header.frame_id.lstrip("/")
            depth.images.append(Stamped(t, rd.depth_image_mm(msg)))
        elif stream == LIDAR and agent not in self.rec.lidar and rd.is_semantic_cloud(msg):
            self.left_out.add(m.topic)  # CARLA's semantic LiDAR: no intensity
            self.semantic.append(f"{m.topic} in {self.files[m.file_index]}")
        elif stream == LIDAR:
            self.rec.lidar.setdefault(agent, []).append(Stamped(t, rd.pointcloud_to_xyzi(msg)))
            self.sensor_frames.setdefault((agent, LIDAR), msg.header.frame_id.lstrip("/"))
        elif stream == ODOMETRY:
            pose, speed = rd.odometry(msg, self.normalised)
            self.rec.poses.setdefault(agent, []).append(Stamped(t, pose))
            self.rec.speeds.setdefault(agent, []).append(Stamped(t, speed))
        elif stream == STATUS and agent == schema.EGO:
            self.status_actions.append(Stamped(t, rd.action_from_status(msg, self.threshold)))
        elif stream == CONTROL and agent == schema.EGO:
            self.control_actions.append(Stamped(t, rd.action_from_control(msg, self.threshold)))


def _camera_info_topic(camera_topic: str) -> str:
    """'/carla/ego_vehicle/rgb_front/image' → '/carla/ego_vehicle/rgb_front/camera_info'."""
    head = camera_topic.removesuffix("/compressed").rsplit("/", 1)[0]
    return f"{head}/camera_info"


def _poses_from_tf(c: _Collector, frames: dict[str, str]) -> None:
    for agent, frame in frames.items():
        if agent in c.rec.poses:
            continue
        poses = [
            Stamped(t, T)
            for t, parent, child, T in c.transforms
            if parent in WORLD_FRAMES and child == frame
        ]
        if poses:
            c.rec.poses[agent] = poses


def _sensor_mount(c: _Collector, agent: str, sensor_frame: str, base: str) -> np.ndarray | None:
    """The sensor frame → vehicle frame transform /tf gives, or None."""
    if sensor_frame in ("", base):
        return np.eye(4)
    found = next(
        (T for _, parent, child, T in c.transforms if parent == base and child == sensor_frame),
        None,
    )
    return _mount_from_world(c, agent, sensor_frame) if found is None else found


def _mounts_from_tf(c: _Collector, frames: dict[str, str]) -> None:
    targets = {LIDAR: c.rec.lidar_mounts, CAMERA: c.rec.camera_mounts}
    for agent, depth in c.depth.items():  # optional: a depth camera without a mount is noted
        if depth.images:
            try:
                depth.mount = _sensor_mount(c, agent, depth.frame, frames.get(agent, ""))
            except DataError as e:
                depth.mount_problem = e.problem
    for (agent, stream), sensor_frame in c.sensor_frames.items():
        base = frames.get(agent, "")
        found = _sensor_mount(c, agent, sensor_frame, base)
        if found is not None:
            targets[stream][agent] = found
        elif stream == LIDAR:
            raise DataError(
                c.rec.path,
                f"{agent} LiDAR frame {sensor_frame!r} has no transform from {base!r} "
                f"(nor from {' or '.join(WORLD_FRAMES)} at a time the vehicle has a pose) "
                f"in {', '.join(c.tf_topics) or 'any /tf topic'}: its points cannot be placed",
            )


def _mount_from_world(c: _Collector, agent: str, sensor_frame: str) -> np.ndarray | None:
    """carla-ros-bridge in asynchronous mode publishes a sensor's world pose (`map` → sensor):
    its mount is the vehicle's pose inverted times the sensor's world pose, at the same stamp.
    Every such pair must give the same mount (a sensor is rigid on its vehicle)."""
    poses = {s.t_ns: s.value for s in c.rec.poses.get(agent, [])}
    mounts = [
        np.linalg.inv(poses[t]) @ T
        for t, parent, child, T in c.transforms
        if parent in WORLD_FRAMES and child == sensor_frame and t in poses
    ]
    if not mounts:
        return None
    spread = max(float(np.abs(m - mounts[0]).max()) for m in mounts)
    if spread > MOUNT_RIGID_TOL:
        raise DataError(
            c.rec.path,
            f"{agent} sensor frame {sensor_frame!r}: the mount composed from its world pose "
            f"and the vehicle's moves by {spread:.3g} between stamps (more than "
            f"{MOUNT_RIGID_TOL}): not rigid on the vehicle",
        )
    return mounts[0]


def _to_right_handed(rec: Recording) -> None:
    for agent, scans in rec.lidar.items():
        rec.lidar[agent] = [
            Stamped(s.t_ns, handedness.points_to_right_handed(s.value)) for s in scans
        ]
    for agent, poses in rec.poses.items():
        rec.poses[agent] = [
            Stamped(s.t_ns, handedness.pose_to_right_handed(s.value)) for s in poses
        ]
    for mounts in (rec.lidar_mounts, rec.camera_mounts):
        for agent in mounts:
            mounts[agent] = handedness.pose_to_right_handed(mounts[agent])


def _finish_actions(c: _Collector) -> None:
    actions = c.status_actions or c.control_actions
    speeds = c.rec.speeds.get(schema.EGO, [])
    times = np.array([s.t_ns for s in speeds], dtype=np.int64)
    for a in actions:
        if "speed" not in a.value and len(times):
            a.value["speed"] = float(speeds[int(np.argmin(np.abs(times - a.t_ns)))].value)
    c.rec.actions = actions
    if schema.EGO not in c.rec.speeds and c.status_actions:
        c.rec.speeds[schema.EGO] = [Stamped(a.t_ns, a.value["speed"]) for a in actions]


def load_ros2(item: SourceItem, options: SourceOptions) -> Recording:
    files = bag_files(item.path, item.source_root)
    types = topic_types(files)
    tmap = load_topic_map(options.topic_map)
    resolved = resolve_topics(types, tmap)
    missing = missing_requirements(resolved)
    if missing:
        raise _refuse(item.path, types, tmap, missing)
    objects_type = types.get(tmap.objects_topic) if tmap.objects_topic else None
    threshold = options.brake_threshold if tmap.brake_threshold is None else tmap.brake_threshold
    scenario = options.scenario or tmap.scenario or UNKNOWN_SCENARIO
    name = Path(item.path).name.removesuffix(".mcap")
    info = TrialInfo(scenario, trial_id_for(scenario, name), None, "rosbag2", str(item.path))
    rec = Recording(info=info, path=str(item.path))
    c = _Collector(rec, resolved, types, tmap, threshold, files)
    if objects_type is not None and resolved.objects is None:
        leave_out(
            rec,
            OBJECTS_KIND,
            "ground-truth objects",
            f"{tmap.objects_topic} in {item.path}",
            f"it is {objects_type or 'of no schema'}, not {OBJECTS_TYPE}; set the topic map's "
            'objects_topic to the bag\'s ObjectArray topic, or "" to read no ground-truth boxes',
        )
    for m in merge_messages(files, c.topics()):
        try:
            c.add(m)
        except DECODE_ERRORS as e:
            raise DataError(
                files[m.file_index],
                f"undecodable message on {m.topic} at log time {m.message.log_time}: {e}",
            ) from None
    _poses_from_tf(c, resolved.frames)
    _mounts_from_tf(c, resolved.frames)
    _finish_actions(c)
    for agent, depth in sorted(c.depth.items()):
        if depth.images:  # registered in the bag's own frames, before any handedness conversion
            camera = c.sensor_frames.get((agent, CAMERA), "")
            finish_depth(rec, agent, depth, camera, ", ".join(resolved.tf_topics) or "no /tf topic")
    semantic_note(rec, [f"{t} in {item.path}" for t in resolved.semantic_lidar] + c.semantic)
    if schema.EGO not in rec.poses:
        raise DataError(
            item.path,
            f"no ego pose: no odometry for {tmap.ego_role!r} and no "
            f"map→{tmap.ego_role} transform in {', '.join(resolved.tf_topics) or '/tf'}",
        )
    if tmap.left_handed:
        _to_right_handed(rec)
    kept = objects_as_actors(rec, c.objects, c.objects_topic, tmap)
    normalised_note(rec, c.normalised + (c.objects_normalised if kept else []))
    ref = rec.lidar.get(schema.EGO) or rec.images.get(schema.EGO) or []
    rec.info = replace(info, rate_hz=measured_rate_hz([s.t_ns for s in ref]))
    return rec

"""The optional streams of a ROS 2 bag (docs/data-contract.md §2.3, §3.6): a depth camera, the
ground-truth objects, a semantic LiDAR. Each is kept, or left out of the trial with a note naming
the file, the topic and the reason (validate.leave_out); none refuses the bag.

A depth camera → the camera's depth channel. The contract's depth is registered to the camera
(its mount and intrinsics, §2.1). carla-ros-bridge places `depth_front` with `rgb_front` by
default, at the same size: such a depth camera, with no calibration or mount of its own that says
otherwise, is the camera's depth as it is (the reading so far, kept byte for byte). A depth camera
of its own size, intrinsics or pose is registered by reprojection (sources/registration.py) when
the bag gives both its calibration (its sibling `camera_info`) and its mount (/tf, as for every
sensor) and the camera's mount. When one of those is missing the depth is left out with a note
rather than kept as "unregistered": every reader of the depth channel (the STG detector,
docs/model.md §9; the contract's samples) back-projects it with the camera's intrinsics and
mount, so an unregistered image would place every point wrongly, and a flag a reader may ignore
would not prevent that.

The objects: every message's boxes, or none (a trial's ground truth is whole or absent). A
semantic LiDAR (CARLA's, no intensity) is not a LiDAR of the contract: ignored.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from mmcd_data.errors import DataError
from mmcd_data.recording.validate import IGNORED, LEFT_OUT, REGISTERED, check_time_order, leave_out
from mmcd_data.sources import handedness
from mmcd_data.sources import ros2_decode as rd
from mmcd_data.sources.registration import register_depth, same_geometry
from mmcd_data.sources.topic_map import TopicMap
from mmcd_data.trial import CameraIntrinsics, Recording, Stamped

# the tolerance of mounts read from /tf: the one of sources/ros2.py (float rounding of the poses)
MOUNT_TOL = 1e-4
OBJECTS_KIND = f"objects_{LEFT_OUT}"  # the note kinds
SEMANTIC_KIND = f"semantic_lidar_{IGNORED}"


@dataclass
class DepthCamera:
    """What a bag says of one agent's depth camera, besides its images (in `Recording.depth`)."""

    topic: str
    info_topic: str
    file: str = ""  # the bag file of its first image
    frame: str = ""  # its images' header.frame_id
    calibration: CameraIntrinsics | None = None  # its own camera_info, if any
    mount: np.ndarray | None = None  # its frame → the vehicle's, from /tf, if found
    mount_problem: str = ""  # why /tf gives no rigid mount, if it does not
    images: list[Stamped] = field(default_factory=list)


def _size(c: CameraIntrinsics) -> str:
    return f"{c.width}x{c.height}"


def finish_depth(
    rec: Recording, agent: str, depth: DepthCamera, camera_frame: str, tf_topics: str
) -> None:
    """Put `depth`'s images into `rec.depth[agent]` as the camera's depth channel: as they are,
    registered, or not at all with a note (the module docstring says which when)."""
    what, where = f"{agent} depth", f"{depth.topic} in {depth.file}"
    sizes = sorted({s.value.shape[::-1] for s in depth.images})
    if len(sizes) > 1:
        reason = f"its images change size ({', '.join(f'{w}x{h}' for w, h in sizes)})"
        return leave_out(rec, f"{agent}_depth_{LEFT_OUT}", what, where, reason)
    w, h = sizes[0]
    own, camera = depth.calibration, rec.cameras.get(agent)
    if own is not None and (own.width, own.height) != (w, h):
        reason = f"its images are {w}x{h}, its camera_info ({depth.info_topic}) says {_size(own)}"
        return leave_out(rec, f"{agent}_depth_{LEFT_OUT}", what, where, reason)
    if not rec.images.get(agent):
        reason = f"{agent} has no camera images to register it to"
        return leave_out(rec, f"{agent}_depth_{LEFT_OUT}", what, where, reason)
    # its calibration: its own, else, at the camera's size, the camera's (the bridge's default)
    if camera is None:
        calibration = own
    else:
        calibration = own or (camera if (w, h) == (camera.width, camera.height) else None)
    camera_mount = rec.camera_mounts.get(agent)
    if camera is None or (
        calibration is not None
        and same_geometry(calibration, camera, np.eye(4), np.eye(4), MOUNT_TOL)
        and (
            depth.mount is None
            or camera_mount is None
            or same_geometry(calibration, camera, depth.mount, camera_mount, MOUNT_TOL)
        )
    ):
        # registered already: the camera's size and intrinsics (or a camera of no calibration to
        # check it against, as before), and no mount that says it sits elsewhere
        rec.depth[agent] = depth.images
        return
    missing = []
    if calibration is None:
        missing.append(f"its own calibration ({depth.info_topic}, sensor_msgs/msg/CameraInfo)")
    if depth.mount is None:
        missing.append(
            f"its mount ({depth.mount_problem})"
            if depth.mount_problem
            else f"its mount (a transform to its frame {depth.frame!r} in {tf_topics})"
        )
    if camera_mount is None:
        missing.append(f"the camera's mount (a transform to {camera_frame!r} in {tf_topics})")
    if missing:
        reason = (
            f"{w}x{h} beside the {_size(camera)} camera, not registered to it; registering it "
            f"needs {' and '.join(missing)}, which the bag lacks"
        )
        return leave_out(rec, f"{agent}_depth_{LEFT_OUT}", what, where, reason)
    assert calibration is not None and depth.mount is not None and camera_mount is not None
    registered = [
        Stamped(s.t_ns, register_depth(s.value, calibration, depth.mount, camera, camera_mount))
        for s in depth.images
    ]
    rec.depth[agent] = registered
    covered = float(np.mean([np.count_nonzero(s.value) / s.value.size for s in registered]))
    rec.notes[f"{agent}_depth_{REGISTERED}"] = (
        f"{what} registered: {where}: {w}x{h} with its own camera_info and mount "
        f"({depth.frame!r}), reprojected into the {_size(camera)} camera ({camera_frame!r}), "
        f"the nearest return per pixel; {100 * covered:.0f} % of the camera's pixels have depth"
    )


def _boxes_to_right_handed(objects: list[Stamped]) -> list[Stamped]:
    """Each box's pose as every pose (S T S), its velocity as a point (y negated)."""
    return [
        Stamped(
            s.t_ns,
            [
                replace(
                    b,
                    pose=handedness.pose_to_right_handed(b.pose),
                    velocity=handedness.points_to_right_handed(b.velocity[None])[0],
                )
                for b in s.value
            ],
        )
        for s in objects
    ]


def objects_as_actors(
    rec: Recording, objects: list[Stamped], topic: str | None, tmap: TopicMap
) -> bool:
    """The ObjectArray messages' boxes (`rd.ObjectBox` lists) as `rec.actors`, converted as the
    poses are; whether they were kept. Stamps that go backwards leave them all out, noted."""
    objects = _boxes_to_right_handed(objects) if tmap.left_handed else objects
    actors = [Stamped(s.t_ns, rd.actors_message(s.value, tmap.objects_pose)) for s in objects]
    try:
        check_time_order(rec.path, f"actors of {topic}", actors)
    except DataError as e:
        where = f"{topic} in {rec.path}"
        leave_out(rec, OBJECTS_KIND, "ground-truth objects", where, e.problem)
        return False
    rec.actors = actors
    return True


def semantic_note(rec: Recording, found: list[str]) -> None:
    """One note for every semantic LiDAR topic (`TOPIC in FILE`): by its name (no stream took it)
    or by its fields."""
    if found:
        rec.notes[SEMANTIC_KIND] = (
            f"semantic LiDAR ignored: {'; '.join(found)}: CARLA's semantic LiDAR (fields x, y, z, "
            f"{', '.join(rd.SEMANTIC_LIDAR_FIELDS)}) has no intensity, so it is not a LiDAR of the "
            "contract (x, y, z, intensity) (trial kept: it is optional)"
        )

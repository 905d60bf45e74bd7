"""Checks on a `Recording` before it is synchronised (DESIGN §7).

Each check raises `DataError(path, problem)` with a one-line problem naming the stream and
message at fault; ingest turns it into a quarantine entry and goes on with the other trials.
"""

from __future__ import annotations

import cv2
import numpy as np

from mmcd_data import schema
from mmcd_data.errors import DataError
from mmcd_data.trial import Recording, Stamped

JPEG_SOI, JPEG_EOI = b"\xff\xd8", b"\xff\xd9"


def validate_recording(rec: Recording) -> None:
    check_info(rec)
    check_ego(rec)
    check_agents(rec)
    for name, stream in named_streams(rec):
        check_time_order(rec.path, name, stream)
    check_reference_unique(rec)
    for agent, stream in rec.lidar.items():
        for i, s in enumerate(stream):
            check_points(rec.path, f"{schema.topic(schema.TOPIC_LIDAR, agent)} message {i}", s.value)
    for agent, stream in rec.images.items():
        size = (rec.cameras[agent].width, rec.cameras[agent].height) if agent in rec.cameras else None
        for i, s in enumerate(stream):
            check_jpeg(rec.path, f"{schema.topic(schema.TOPIC_CAMERA, agent)} message {i}", s.value, size)
    for agent, stream in rec.poses.items():
        check_poses(rec.path, agent, [s.value for s in stream])


def check_info(rec: Recording) -> None:
    if not schema.TRIAL_ID_RE.match(rec.info.trial_id or ""):
        raise DataError(rec.path, f"bad trial_id {rec.info.trial_id!r}: letters, digits, '-' and '_' only")
    if not schema.TRIAL_ID_RE.match(rec.info.scenario or ""):
        raise DataError(rec.path, f"bad scenario {rec.info.scenario!r}: letters, digits, '-' and '_' only (it names shards)")


def check_ego(rec: Recording) -> None:
    missing = [name for name, ok in (
        ("pose", bool(rec.poses.get(schema.EGO))),
        ("action", bool(rec.actions)),
        ("sensor (camera or LiDAR)", bool(rec.images.get(schema.EGO) or rec.lidar.get(schema.EGO))),
    ) if not ok]
    if missing:
        raise DataError(rec.path, f"missing ego stream: {', '.join(missing)}")
    for i, s in enumerate(rec.actions):
        if not isinstance(s.value, dict) or "brake" not in s.value:
            raise DataError(rec.path, f"ego action message {i} has no brake value")
        if not np.isfinite(float(s.value.get("brake_raw", s.value["brake"]))):
            raise DataError(rec.path, f"ego action message {i} has a non-finite brake value")


def check_agents(rec: Recording) -> None:
    for agent in rec.agents:
        if not schema.is_agent(agent):
            raise DataError(rec.path, f"unknown agent name {agent!r}")
        has_sensor = bool(rec.images.get(agent) or rec.lidar.get(agent))
        if has_sensor and not rec.poses.get(agent):
            raise DataError(rec.path, f"collaborator {agent} has sensor data but no pose")


def named_streams(rec: Recording) -> list[tuple[str, list[Stamped]]]:
    out = [("ego action", rec.actions), ("hazard visibility", rec.hazard)]
    for kind, streams in (("camera", rec.images), ("lidar", rec.lidar), ("pose", rec.poses), ("speed", rec.speeds)):
        out += [(f"{kind} of {agent}", s) for agent, s in sorted(streams.items())]
    return out


def check_time_order(path: str, name: str, stream: list[Stamped]) -> None:
    t = np.array([s.t_ns for s in stream], dtype=np.int64)
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        i = int(back[0]) + 1
        raise DataError(path, f"time goes backwards in {name} at message {i}: {t[i]} ns after {t[i - 1]} ns")


def check_reference_unique(rec: Recording) -> None:
    """Frames are built at the ego LiDAR (else camera) times: two scans at one time would make
    two frames of one instant."""
    kind, stream = ("LiDAR", rec.lidar[schema.EGO]) if rec.lidar.get(schema.EGO) else ("camera", rec.images[schema.EGO])
    t = np.array([s.t_ns for s in stream], dtype=np.int64)
    same = np.flatnonzero(np.diff(t) == 0)
    if len(same):
        raise DataError(rec.path, f"ego {kind} messages {int(same[0])} and {int(same[0]) + 1} share the time {t[same[0]]} ns")


def check_points(path: str, where: str, points: object) -> None:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != len(schema.LIDAR_COLUMNS):
        raise DataError(path, f"{where}: points have shape {arr.shape}, expected (N, {len(schema.LIDAR_COLUMNS)})")
    if arr.dtype.kind != "f":
        raise DataError(path, f"{where}: points have dtype {arr.dtype}, expected float32")
    if np.isfinite(arr).all():  # one flat pass; the per-row count below only for the message
        return
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise DataError(path, f"{where}: {int(bad.sum())} of {len(arr)} points are NaN or infinite")


def check_jpeg(path: str, where: str, data: object, size: tuple[int, int] | None) -> None:
    """The JPEG must be whole (SOI … EOI) and decode; the 1/8-scale decode still runs the entropy
    decoder over every byte, at a third of a full decode's cost."""
    if not isinstance(data, (bytes, bytearray, memoryview)) or len(data) < 4:
        raise DataError(path, f"{where}: image is not JPEG bytes")
    data = bytes(data)
    if not data.startswith(JPEG_SOI) or not data.rstrip(b"\x00").endswith(JPEG_EOI):
        raise DataError(path, f"{where}: corrupt JPEG (missing start or end marker)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_COLOR_8)
    if img is None:
        raise DataError(path, f"{where}: corrupt JPEG (does not decode)")
    if size is not None:
        expected = (-(-size[1] // 8), -(-size[0] // 8))
        if img.shape[:2] != expected:
            raise DataError(path, f"{where}: JPEG is not {size[0]}x{size[1]} as the camera calibration says")


def check_poses(path: str, agent: str, poses: list[object]) -> None:
    """All of an agent's poses in one array pass; on a failure the per-pose check names the first."""
    try:
        arr = np.asarray(poses, dtype=np.float64)
        if arr.shape[1:] == (4, 4) and np.isfinite(arr).all() and np.allclose(arr[:, 3], (0, 0, 0, 1)):
            return
    except (ValueError, TypeError):
        pass  # ragged or not numbers: the per-pose check says which
    for i, pose in enumerate(poses):
        check_pose(path, f"pose of {agent} message {i}", pose)


def check_pose(path: str, where: str, pose: object) -> None:
    arr = np.asarray(pose, dtype=np.float64)
    if arr.shape != (4, 4) or not np.isfinite(arr).all():
        raise DataError(path, f"{where}: not a finite 4x4 transform")
    if not np.allclose(arr[3], (0, 0, 0, 1)):
        raise DataError(path, f"{where}: last row is not (0, 0, 0, 1)")

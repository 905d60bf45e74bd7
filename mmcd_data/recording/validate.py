"""Checks on a `Recording` before it is synchronised (docs/reliability.md §1), and the one numeric
validator every source adapter uses while it reads (so a reason names the file and frame).

Each check raises `DataError(path, problem)` with a one-line problem naming the stream and
message at fault; ingest turns it into a quarantine entry and goes on with the other trials.
`validate_recording` is the last gate for every adapter: every numeric field that reaches the
dataset (action, speed, pose, sensor mounts, intrinsics, points) must be finite and in range.
Nothing is repaired here; the only tolerated repair is a quaternion a little off unit norm
(`unit_quaternion`), which the adapter records as a note on the recording (the card counts them).

Only the required streams (a camera or LiDAR per agent, the poses, the ego action) decide whether a
recording is kept. An optional one that does not fit (depth, ground-truth actors, hazard
visibility; in a ROS 2 bag also a semantic LiDAR or an objects topic of another type) is left out
of the recording with a note instead (`leave_out`, `leave_out_unfit_optional`): docs/reliability.md
§1, "nothing valid is lost".
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from mmcd_data import schema
from mmcd_data.errors import DataError
from mmcd_data.trial import CameraIntrinsics, Recording, Stamped

JPEG_SOI, JPEG_EOI = b"\xff\xd8", b"\xff\xd9"
# Ranges of the action fields (CARLA's VehicleControl: brake and throttle 0…1, steer −1…1); speed
# is bounded by what a road vehicle reaches (100 m/s = 360 km/h), so a unit mix-up is caught.
MAX_SPEED_MS = 100.0
ACTION_RANGES = {
    "brake_raw": (0.0, 1.0),
    "throttle": (0.0, 1.0),
    "steer": (-1.0, 1.0),
    "speed": (-MAX_SPEED_MS, MAX_SPEED_MS),
}
ROTATION_TOL = 1e-6  # |R Rᵀ − I| and |det R − 1| of a pose or mount
QUATERNION_UNIT_TOL = 1e-6  # |‖q‖ − 1| within this is float rounding: taken as unit
QUATERNION_NORMALISE_TOL = 1e-3  # within this it is normalised and noted; beyond, refused


def validate_recording(rec: Recording) -> None:
    """Refuse a recording whose required streams do not hold (DataError), after leaving out the
    optional streams that do not fit, each with a note (`leave_out_unfit_optional`)."""
    leave_out_unfit_optional(rec)
    check_info(rec)
    check_ego(rec)
    check_agents(rec)
    for name, stream in named_streams(rec):
        check_time_order(rec.path, name, stream)
    check_reference_unique(rec)
    check_numbers(rec)  # before the images: their size is checked against the intrinsics
    for agent, stream in rec.lidar.items():
        for i, s in enumerate(stream):
            check_points(
                rec.path,
                f"{schema.topic(schema.TOPIC_LIDAR, agent)} message {i} (t={s.t_ns} ns)",
                s.value,
            )
    # every image at the size of its camera's calibration where known (the depth images were
    # checked against it by `leave_out_unfit_optional`)
    for agent, stream in rec.images.items():
        camera = rec.cameras.get(agent)
        size = (camera.width, camera.height) if camera is not None else None
        for i, s in enumerate(stream):
            where = f"{schema.topic(schema.TOPIC_CAMERA, agent)} message {i} (t={s.t_ns} ns)"
            check_jpeg(rec.path, where, s.value, size)
    for agent, stream in rec.poses.items():
        check_poses(rec.path, agent, [s.value for s in stream])


def check_depth(path: str, where: str, depth: object, size: tuple[int, int] | None) -> None:
    """A depth image is (H, W) uint16 mm registered to the camera: the calibration's size."""
    if not isinstance(depth, np.ndarray) or depth.ndim != 2 or depth.dtype != np.uint16:
        raise DataError(path, f"{where}: depth is not an (H, W) uint16 image")
    if size is not None and depth.shape != (size[1], size[0]):
        raise DataError(
            path,
            f"{where}: depth is {depth.shape[1]}x{depth.shape[0]}, not {size[0]}x{size[1]} "
            f"as the camera calibration says (depth must be registered to the camera)",
        )


def check_numbers(rec: Recording) -> None:
    """Actions, speeds, mounts and intrinsics: finite and in range (points and poses above)."""
    for i, s in enumerate(rec.actions):
        check_action(rec.path, f"ego action message {i} (t={s.t_ns} ns)", s.value)
    for agent, stream in rec.speeds.items():
        for i, s in enumerate(stream):
            check_scalar(
                rec.path,
                f"speed of {agent} message {i} (t={s.t_ns} ns)",
                s.value,
                -MAX_SPEED_MS,
                MAX_SPEED_MS,
            )
    for kind, mounts in (("LiDAR", rec.lidar_mounts), ("camera", rec.camera_mounts)):
        for agent, m in mounts.items():
            check_pose(rec.path, f"{kind} mount of {agent}", m)
    for agent, cam in rec.cameras.items():
        check_intrinsics(rec.path, f"camera calibration of {agent}", cam)


def check_scalar(
    path: str, where: str, value: object, lo: float | None = None, hi: float | None = None
) -> float:
    """A finite number within [lo, hi]; returns it as float."""
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise DataError(path, f"{where}: {value!r} is not a number") from None
    if not math.isfinite(x):
        raise DataError(path, f"{where}: {x} is not finite")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise DataError(path, f"{where}: {x} is outside [{lo}, {hi}]")
    return x


def check_action(path: str, where: str, action: object) -> None:
    """brake 0/1; brake_raw, throttle, steer, speed (those present) finite and in range."""
    if not isinstance(action, Mapping) or "brake" not in action:
        raise DataError(path, f"{where}: has no brake value")
    if action["brake"] is None or float(
        check_scalar(path, f"{where}: brake", action["brake"])
    ) not in (0.0, 1.0):
        raise DataError(path, f"{where}: brake {action['brake']!r} is not 0 or 1")
    for key, (lo, hi) in ACTION_RANGES.items():
        if key in action:
            check_scalar(path, f"{where}: {key}", action[key], lo, hi)


def check_intrinsics(path: str, where: str, cam: CameraIntrinsics) -> None:
    for name in ("width", "height", "fx", "fy"):
        check_scalar(path, f"{where}: {name}", getattr(cam, name), 1e-9)
    for name in ("cx", "cy"):
        check_scalar(path, f"{where}: {name}", getattr(cam, name))


def unit_quaternion(quat: Any) -> tuple[tuple[float, float, float, float], float]:
    """(x, y, z, w) → (unit quaternion, how far its norm was from 1; 0 within rounding). Raises
    ValueError when a component is not finite or the norm is off by more than
    QUATERNION_NORMALISE_TOL: such a quaternion is not a rotation with rounding error but a wrong
    one. Plain floats: it runs once per transform of every trial read."""
    try:
        x, y, z, w = (float(v) for v in quat)
    except (TypeError, ValueError):
        raise ValueError(f"quaternion {quat!r} is not four numbers") from None
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(norm):
        raise ValueError(f"quaternion {(x, y, z, w)} is not four finite numbers")
    off = abs(norm - 1.0)
    if off > QUATERNION_NORMALISE_TOL:
        raise ValueError(
            f"quaternion {tuple(round(v, 6) for v in (x, y, z, w))} has norm {norm:.6g}, "
            f"not 1 (more than {QUATERNION_NORMALISE_TOL} off): not a rotation"
        )
    return (x / norm, y / norm, z / norm, w / norm), (off if off > QUATERNION_UNIT_TOL else 0.0)


QUATERNIONS_NORMALISED = "quaternions_normalised"  # the kind of note `normalised_note` makes
# The tails of an optional stream's note kinds (schema.OPTIONAL_NOTE_TAILS: the card reads them).
LEFT_OUT, IGNORED, REGISTERED = schema.NOTE_LEFT_OUT, schema.NOTE_IGNORED, schema.NOTE_REGISTERED


def leave_out(rec: Recording, kind: str, what: str, where: str, reason: str) -> None:
    """Note on `rec` that the optional stream `what` (at `where`: its topic and file) was left
    out for `reason`. Only optional streams are left out (docs/data-contract.md §3.6): the
    required ones (a camera or LiDAR per agent, the poses, the ego action) refuse the recording,
    so a trial is kept or lost by what it is for, never by an extra it carries."""
    rec.notes[kind] = f"{what} left out: {where}: {reason} (trial kept: {what} is optional)"


def leave_out_unfit_optional(rec: Recording) -> None:
    """Drop, with a note each, the optional streams a recording carries that do not fit the
    contract, whichever adapter read them: a depth image that is not the (H, W) uint16 of its
    camera's calibration, depth of an agent without a camera, and depth, ground-truth actors or
    hazard visibility whose times go backwards. The ROS 2 adapter registers a depth camera of its
    own calibration and mount before this (sources/registration.py)."""
    for agent in sorted(rec.depth):
        stream, what = rec.depth[agent], f"{agent} depth"
        where = schema.topic(schema.TOPIC_DEPTH, agent)
        camera = rec.cameras.get(agent)
        size = (camera.width, camera.height) if camera is not None else None
        try:
            if not rec.images.get(agent):
                raise DataError(rec.path, f"{agent} has no camera images to register it to")
            check_time_order(rec.path, f"depth of {agent}", stream)
            for i, s in enumerate(stream):
                check_depth(rec.path, f"message {i} (t={s.t_ns} ns)", s.value, size)
        except DataError as e:
            del rec.depth[agent]
            leave_out(rec, f"{agent}_depth_{LEFT_OUT}", what, f"{where} in {rec.path}", e.problem)
    for what, name, topic in (
        ("ground-truth actors", "actors", schema.TOPIC_ACTORS),
        ("hazard visibility", "hazard", schema.TOPIC_HAZARD),
    ):
        try:
            check_time_order(rec.path, what, getattr(rec, name))
        except DataError as e:
            setattr(rec, name, [])
            leave_out(rec, f"{name}_{LEFT_OUT}", what, f"{topic} in {rec.path}", e.problem)


def normalised_note(rec: Recording, offsets: list[float]) -> None:
    """Note on `rec` that quaternions off unit norm by `offsets` (within tolerance) were
    normalised."""
    if offsets:
        rec.notes[QUATERNIONS_NORMALISED] = (
            f"{len(offsets)} quaternion(s) off unit norm by up to {max(offsets):.1e} were "
            f"normalised (tolerance {QUATERNION_NORMALISE_TOL})"
        )


class DecoderNoise:
    """What a C decoder (libpng, libjpeg inside OpenCV) prints on stderr, captured at the file
    descriptor so it lands in the reason instead of on the terminal. One temporary file per
    process, reused."""

    _sink: int | None = None

    def __enter__(self) -> DecoderNoise:
        if DecoderNoise._sink is None:
            fd, name = tempfile.mkstemp(prefix="mmcd-decoder-noise-")
            os.unlink(name)
            DecoderNoise._sink = fd
        os.ftruncate(self._sink, 0)
        os.lseek(self._sink, 0, os.SEEK_SET)
        self._saved = os.dup(2)
        os.dup2(self._sink, 2)
        self.text = ""
        return self

    def __exit__(self, *exc: object) -> None:
        os.dup2(self._saved, 2)
        os.close(self._saved)
        size = os.fstat(self._sink).st_size
        if size:
            os.lseek(self._sink, 0, os.SEEK_SET)
            raw = os.read(self._sink, min(size, 4096)).decode("utf-8", "replace")
            self.text = "; ".join(line.strip() for line in raw.splitlines() if line.strip())


def decode_image(data: bytes, flags: int = cv2.IMREAD_COLOR) -> tuple[np.ndarray | None, str]:
    """cv2.imdecode with the decoder's stderr captured: (image or None, what it printed)."""
    with DecoderNoise() as noise:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    return img, noise.text


def check_info(rec: Recording) -> None:
    if not schema.TRIAL_ID_RE.match(rec.info.trial_id or ""):
        raise DataError(
            rec.path, f"bad trial_id {rec.info.trial_id!r}: letters, digits, '-' and '_' only"
        )
    if not schema.TRIAL_ID_RE.match(rec.info.scenario or ""):
        raise DataError(
            rec.path,
            f"bad scenario {rec.info.scenario!r}: letters, digits, '-' and '_' only "
            "(it names shards)",
        )


def check_ego(rec: Recording) -> None:
    missing = [
        name
        for name, ok in (
            ("pose", bool(rec.poses.get(schema.EGO))),
            ("action", bool(rec.actions)),
            (
                "sensor (camera or LiDAR)",
                bool(rec.images.get(schema.EGO) or rec.lidar.get(schema.EGO)),
            ),
        )
        if not ok
    ]
    if missing:
        raise DataError(rec.path, f"missing ego stream: {', '.join(missing)}")


def check_agents(rec: Recording) -> None:
    for agent in rec.agents:
        if not schema.is_agent(agent):
            raise DataError(rec.path, f"unknown agent name {agent!r}")
        has_sensor = bool(rec.images.get(agent) or rec.lidar.get(agent))
        if has_sensor and not rec.poses.get(agent):
            raise DataError(rec.path, f"collaborator {agent} has sensor data but no pose")


def named_streams(rec: Recording) -> list[tuple[str, list[Stamped]]]:
    # the optional streams' order is checked by `leave_out_unfit_optional`, which drops them
    out = [("ego action", rec.actions)]
    for kind, streams in (
        ("camera", rec.images),
        ("lidar", rec.lidar),
        ("pose", rec.poses),
        ("speed", rec.speeds),
    ):
        out += [(f"{kind} of {agent}", s) for agent, s in sorted(streams.items())]
    return out


def check_time_order(path: str, name: str, stream: list[Stamped]) -> None:
    t = np.array([s.t_ns for s in stream], dtype=np.int64)
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        i = int(back[0]) + 1
        raise DataError(
            path, f"time goes backwards in {name} at message {i}: {t[i]} ns after {t[i - 1]} ns"
        )


def check_reference_unique(rec: Recording) -> None:
    """Frames are built at the ego LiDAR (else camera) times: two scans at one time would make
    two frames of one instant."""
    kind, stream = (
        ("LiDAR", rec.lidar[schema.EGO])
        if rec.lidar.get(schema.EGO)
        else ("camera", rec.images[schema.EGO])
    )
    t = np.array([s.t_ns for s in stream], dtype=np.int64)
    same = np.flatnonzero(np.diff(t) == 0)
    if len(same):
        raise DataError(
            rec.path,
            f"ego {kind} messages {int(same[0])} and {int(same[0]) + 1} share the time "
            f"{t[same[0]]} ns",
        )


def check_points(path: str, where: str, points: object) -> None:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != len(schema.LIDAR_COLUMNS):
        raise DataError(
            path,
            f"{where}: points have shape {arr.shape}, expected (N, {len(schema.LIDAR_COLUMNS)})",
        )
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
    img, noise = decode_image(data, cv2.IMREAD_REDUCED_COLOR_8)
    if img is None or "Corrupt JPEG" in noise:  # libjpeg warns, then fills the damage with grey
        raise DataError(path, f"{where}: corrupt JPEG ({noise or 'does not decode'})")
    if size is not None:
        expected = (-(-size[1] // 8), -(-size[0] // 8))
        if img.shape[:2] != expected:
            raise DataError(
                path, f"{where}: JPEG is not {size[0]}x{size[1]} as the camera calibration says"
            )


def check_poses(path: str, agent: str, poses: list[object]) -> None:
    """All of an agent's poses in one array pass; on a failure the per-pose check names the
    first."""
    try:
        arr = np.asarray(poses, dtype=np.float64)
        if (
            arr.shape[1:] == (4, 4)
            and np.isfinite(arr).all()
            and np.allclose(arr[:, 3], (0, 0, 0, 1))
            and _proper_rotations(arr[:, :3, :3])
        ):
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
    if not _proper_rotations(arr[None, :3, :3]):
        raise DataError(
            path, f"{where}: rotation part is not a rotation (not orthonormal with det 1)"
        )


def _proper_rotations(r: np.ndarray) -> bool:
    """Every (3, 3) of `r` orthonormal with determinant 1, within ROTATION_TOL."""
    gram = r @ np.swapaxes(r, 1, 2)
    return bool(
        np.abs(gram - np.eye(3)).max(initial=0.0) <= ROTATION_TOL
        and np.abs(np.linalg.det(r) - 1.0).max(initial=0.0) <= ROTATION_TOL
    )

"""Write a `Trial` as one MCAP in our profile (docs/data-contract.md §2) and read it back as a
`Recording`.

Writer guarantees:
- byte-deterministic: no wall clock anywhere, a fixed library string, channels registered in a
  fixed order (agents sorted ego, cav*, uav*; per agent camera, calibration, LiDAR, depth (only
  where recorded), state; then /tf, /ego/action, hazard, actors), deterministic protobuf and JSON
  (sorted keys) serialisation;
- zstd chunks whose uncompressed content stays ≤ 1 MiB (a chunk is closed before a message
  would push it past; a single larger message gets a chunk of its own);
- every message of a frame has log time = publish time = the frame's `t_ns`;
- atomic: written to a temporary sibling and renamed (mmcd_data/io/atomic.py);
- cheap to re-write (mmcd_data/mcap/writer.py): given what `read_recording` kept of a source in
  this profile (`SourceChunks`), poses take back the quaternions they were decoded from and a
  chunk whose content equals a source chunk takes its compressed bytes, so a trial that
  synchronisation left unchanged is written as the source's own bytes without running zstd.

Round trip: JPEG bytes and LiDAR float32 come back bitwise; poses travel as foxglove
FrameTransform translation + quaternion (float64), so they come back equal up to float64
quaternion arithmetic (≈1e-16 per entry; tests check atol 1e-9). Mounts are repeated in every
/tf message so Foxglove has them after a seek. Non-finite floats in the JSON messages (e.g. an
infinite TTC) are written as null.
"""

from __future__ import annotations

import os
from typing import Any, BinaryIO

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from google.protobuf.message import DecodeError
from mcap.records import Channel, Message, Metadata

from mmcd_data import schema
from mmcd_data.errors import DataError
from mmcd_data.io.atomic import atomic_path
from mmcd_data.mcap import profile as mp
from mmcd_data.mcap.profile import SourceChunks
from mmcd_data.mcap.reader import iter_records
from mmcd_data.mcap.writer import ProfileWriter
from mmcd_data.recording.validate import normalised_note
from mmcd_data.trial import Frame, Recording, Stamped, Trial, TrialInfo


# --- writer --------------------------------------------------------------------------------------
class _ProfileWriter:
    """Channels registered in layout order on a `ProfileWriter`, messages addressed by
    (agent, kind)."""

    def __init__(
        self, stream: BinaryIO, layout: list[tuple[str | None, str]], reuse: SourceChunks | None
    ):
        self._writer = ProfileWriter(stream, schema.MCAP_PROFILE, mp.LIBRARY, reuse)
        self.channels: dict[tuple[str | None, str], int] = {}
        schema_ids: dict[str, int] = {}
        for agent, kind in layout:
            if kind not in schema_ids:
                schema_ids[kind] = self._writer.register_schema(*mp.schema_record(kind))
            self.channels[(agent, kind)] = self._writer.register_channel(
                _topic(agent, kind), mp.message_encoding(kind), schema_ids[kind]
            )

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._writer.add_metadata(name, values)

    def message(self, agent: str | None, kind: str, t_ns: int, sequence: int, data: bytes) -> None:
        self._writer.add_message(self.channels[(agent, kind)], t_ns, data, sequence)

    def finish(self) -> None:
        self._writer.finish()


def _topic(agent: str | None, kind: str) -> str:
    return schema.topic(mp.AGENT_TOPICS[kind], agent) if agent else mp.GLOBAL_TOPICS[kind]


def channel_layout(trial: Trial) -> list[tuple[str | None, str]]:
    """(agent, kind) of every channel the trial needs, in registration order."""
    layout: list[tuple[str | None, str]] = []
    for agent in trial.agents:
        seen = [f.agents.get(agent) for f in trial.frames]
        if any(a is not None and a.rgb_jpeg is not None for a in seen):
            layout.append((agent, mp.CAMERA))
        if agent in trial.cameras:
            layout.append((agent, mp.CALIBRATION))
        if any(a is not None and a.lidar is not None for a in seen):
            layout.append((agent, mp.LIDAR))
        if any(a is not None and a.depth_mm is not None for a in seen):
            layout.append((agent, mp.DEPTH))
        layout.append((agent, mp.STATE))
    layout += [(None, mp.TF), (None, mp.ACTION)]
    if any(f.hazard is not None for f in trial.frames):
        layout.append((None, mp.HAZARD))
    if any(f.actors is not None for f in trial.frames):
        layout += [(None, mp.ACTORS), (None, mp.SCENE)]
    return layout


def _frame_transforms(trial: Trial, frame: Frame, known: dict[bytes, np.ndarray] | None) -> bytes:
    msg = FrameTransforms()
    for agent in sorted(frame.agents, key=schema.agent_sort_key):
        base = schema.topic(schema.FRAME_BASE, agent)
        mp.add_transform(msg, frame.t_ns, schema.FRAME_WORLD, base, frame.agents[agent].pose, known)
        # the LiDAR's mount, then the camera's: the order of the transforms in the message
        for sensor, mounts in (
            (schema.FRAME_LIDAR, trial.lidar_mounts),
            (schema.FRAME_CAMERA, trial.camera_mounts),
        ):
            if agent in mounts:
                child = schema.topic(sensor, agent)
                mp.add_transform(msg, frame.t_ns, base, child, mounts[agent], known)
    return msg.SerializeToString(deterministic=True)


def _write_frame(
    w: _ProfileWriter, trial: Trial, frame: Frame, known: dict[bytes, np.ndarray] | None
) -> None:
    t, seq = frame.t_ns, frame.index
    for agent in sorted(frame.agents, key=schema.agent_sort_key):
        obs = frame.agents[agent]
        if obs.rgb_jpeg is not None:
            w.message(agent, mp.CAMERA, t, seq, mp.encode_image(agent, t, obs.rgb_jpeg))
        if agent in trial.cameras:
            w.message(
                agent, mp.CALIBRATION, t, seq, mp.encode_calibration(agent, t, trial.cameras[agent])
            )
        if obs.lidar is not None:
            w.message(agent, mp.LIDAR, t, seq, mp.encode_lidar(agent, t, obs.lidar))
        if obs.depth_mm is not None:
            w.message(agent, mp.DEPTH, t, seq, mp.encode_depth(agent, t, obs.depth_mm))
        w.message(agent, mp.STATE, t, seq, mp.encode_json({"speed": obs.speed}))
    w.message(None, mp.TF, t, seq, _frame_transforms(trial, frame, known))
    w.message(None, mp.ACTION, t, seq, mp.encode_json(frame.action))
    if frame.hazard is not None:
        w.message(None, mp.HAZARD, t, seq, mp.encode_json(frame.hazard))
    if frame.actors is not None:
        w.message(None, mp.ACTORS, t, seq, mp.encode_json(frame.actors))
        w.message(None, mp.SCENE, t, seq, mp.encode_scene(t, frame.actors))


def write_trial(trial: Trial, path: str | os.PathLike, reuse: SourceChunks | None = None) -> None:
    """Record `trial` as one MCAP at `path` (atomic; same Trial → same bytes). `reuse`: the chunks
    of the source it was read from, whose compressed bytes are taken for chunks of equal content
    (mmcd_data/mcap/writer.py)."""
    times = [f.t_ns for f in trial.frames]
    if any(b < a for a, b in zip(times, times[1:])):
        raise ValueError(f"trial {trial.info.trial_id}: frame times go backwards")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as stream:
            w = _ProfileWriter(stream, channel_layout(trial), reuse)
            w.metadata(schema.METADATA_TRIAL, trial.info.as_metadata())
            for frame in trial.frames:
                _write_frame(w, trial, frame, reuse.quaternions if reuse is not None else None)
            w.finish()


# --- reader --------------------------------------------------------------------------------------
def read_recording(
    path: str | os.PathLike, chunks: SourceChunks | None = None, stream: BinaryIO | None = None
) -> Recording:
    """Read a trial in our profile, CRCs validated. Raises DataError(path, problem). `chunks`, if
    given, collects every chunk with its uncompressed content and every pose's quaternion, for
    `write_trial(reuse=...)`. `stream`, if given, holds the file's bytes (already read by the
    caller, which hashed them); `path` then only names the file in errors.

    Every stream keeps the order of the file (the writer's frame order): nothing is re-sorted, so
    a file whose times go backwards reads back that way and validation can refuse it."""
    path = str(path)
    channels: dict[int, Channel] = {}
    metadata: dict[str, str] | None = None
    messages: list[Message] = []
    for record in iter_records(path, chunks, stream):
        if isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Metadata) and record.name == schema.METADATA_TRIAL:
            metadata = dict(record.metadata)
        elif isinstance(record, Message):
            messages.append(record)
    if metadata is None:
        raise DataError(path, f"no {schema.METADATA_TRIAL!r} metadata record: not an mmcd trial")
    try:
        info = TrialInfo.from_metadata(metadata)
    except ValueError as e:
        raise DataError(path, f"bad {schema.METADATA_TRIAL} metadata: {e}") from None
    rec = Recording(info=info, path=path)
    normalised: list[float] = []
    for msg in messages:
        channel = channels.get(msg.channel_id)
        if channel is None:
            raise DataError(path, f"message on unknown channel id {msg.channel_id}")
        agent, kind = mp.parse_topic(channel.topic)
        try:
            _add_message(rec, agent, kind, msg.log_time, msg.data, chunks, normalised)
        except (ValueError, KeyError, TypeError, DecodeError) as e:
            raise DataError(
                path, f"undecodable message on {channel.topic} at t={msg.log_time}: {e}"
            ) from None
    normalised_note(rec, normalised)
    return rec  # streams in file order, unsorted, so validation can see time going backwards


def _add_message(
    rec: Recording,
    agent: str | None,
    kind: str | None,
    t_ns: int,
    data: bytes,
    chunks: SourceChunks | None,
    normalised: list[float] | None = None,
) -> None:
    if kind == mp.CAMERA:
        rec.images.setdefault(agent, []).append(Stamped(t_ns, mp.decode_image(data)))
    elif kind == mp.LIDAR:
        rec.lidar.setdefault(agent, []).append(Stamped(t_ns, mp.decode_lidar(data)))
    elif kind == mp.DEPTH:
        rec.depth.setdefault(agent, []).append(Stamped(t_ns, mp.decode_depth(data)))
    elif kind == mp.CALIBRATION:
        rec.cameras.setdefault(agent, mp.decode_calibration(data))
    elif kind == mp.STATE:
        rec.speeds.setdefault(agent, []).append(Stamped(t_ns, float(mp.decode_json(data)["speed"])))
    elif kind == mp.TF:
        _add_transforms(
            rec,
            t_ns,
            mp.decode_transforms(
                data, chunks.quaternions if chunks is not None else None, normalised
            ),
        )
    elif kind == mp.ACTION:
        rec.actions.append(Stamped(t_ns, _action(mp.decode_json(data))))
    elif kind == mp.HAZARD:
        rec.hazard.append(Stamped(t_ns, mp.decode_json(data)))
    elif kind == mp.ACTORS:
        rec.actors.append(Stamped(t_ns, mp.decode_json(data)))
    # the scene topic is a view of the actors topic; other topics (a viewer's annotations, say) are
    # not part of the profile; both are skipped


def _action(value: Any) -> dict:
    if not isinstance(value, dict) or "brake" not in value:
        raise ValueError(f"action {value!r} lacks 'brake'")
    return value


def _add_transforms(
    rec: Recording, t_ns: int, transforms: list[tuple[str, str, np.ndarray]]
) -> None:
    for parent, child, pose in transforms:
        head, _, frame = child.partition("/")
        if not schema.is_agent(head):
            continue
        if parent == schema.FRAME_WORLD and child == schema.topic(schema.FRAME_BASE, head):
            rec.poses.setdefault(head, []).append(Stamped(t_ns, pose))
        elif parent == schema.topic(schema.FRAME_BASE, head):
            if child == schema.topic(schema.FRAME_LIDAR, head):
                rec.lidar_mounts.setdefault(head, pose)
            elif child == schema.topic(schema.FRAME_CAMERA, head):
                rec.camera_mounts.setdefault(head, pose)

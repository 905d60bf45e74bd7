"""A synchronised trial as its canonical MCAP will read back, without reading the file.

`synchronise(read_recording(path))` of a trial just written by `write_trial` is what the shards
are built from. Reading the file back costs as much again as reading the source (zstd, CRCs,
protobuf), so a trial built in this run goes through the same encoders and decoders the MCAP
writer and reader use (`profile`), in memory, message by message: poses and mounts through
the FrameTransform quaternion, JSON payloads through the JSON encoder, calibration through the
protobuf message, every stream at the frame time. JPEG and LiDAR bytes are carried unchanged,
as the profile does. `tests/data/ingest/test_ingest.py` checks the samples are byte-equal to those
of the read-back file; a resumed run reads the file itself.

`as_trial` goes one step further and gives the read-back file as `synchronise` would frame it,
without matching streams again: the canonical file holds every stream at the frame times, so
re-synchronising it is an identity on the frames whenever no two frames are within the matching
tolerance and every frame has every ego sensor stream the trial has (then it falls back to
synchronising `as_recording`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

from mmcd_data import schema
from mmcd_data.mcap import profile as mp
from mmcd_data.recording.sync import (
    SyncConfig,
    binarise_action,
    distance_m,
    downsample,
    synchronise,
    tolerance_ns,
)
from mmcd_data.trial import AgentFrame, Frame, Recording, Stamped, Trial


def pose_through_tf(t_ns: int, parent: str, child: str, pose, known=None) -> object:
    if known and np.asarray(pose, dtype=np.float64).tobytes() in known:
        # decoded from that quaternion and this translation: the file gives the same bits back
        return np.array(pose, dtype=np.float64)
    msg = FrameTransforms()
    mp.add_transform(msg, t_ns, parent, child, pose, known)
    return mp.decode_transforms(msg.SerializeToString(deterministic=True))[0][2]


def through_json(value: object) -> object:
    return mp.decode_json(mp.encode_json(value))


def add_agent(rec: Recording, trial: Trial, frame: Frame, agent: str, known=None) -> None:
    obs, t = frame.agents[agent], frame.t_ns
    base = schema.topic(schema.FRAME_BASE, agent)
    if obs.rgb_jpeg is not None:
        rec.images.setdefault(agent, []).append(Stamped(t, bytes(obs.rgb_jpeg)))
    if obs.lidar is not None:
        rec.lidar.setdefault(agent, []).append(Stamped(t, obs.lidar))
    if obs.depth_mm is not None:
        rec.depth.setdefault(agent, []).append(
            Stamped(t, mp.decode_depth(mp.encode_depth(agent, t, obs.depth_mm)))
        )
    if agent in trial.cameras and agent not in rec.cameras:
        rec.cameras[agent] = mp.decode_calibration(
            mp.encode_calibration(agent, t, trial.cameras[agent])
        )
    rec.speeds.setdefault(agent, []).append(
        Stamped(t, float(through_json({"speed": obs.speed})["speed"]))
    )
    rec.poses.setdefault(agent, []).append(
        Stamped(t, pose_through_tf(t, schema.FRAME_WORLD, base, obs.pose, known))
    )
    if agent in trial.lidar_mounts and agent not in rec.lidar_mounts:
        rec.lidar_mounts[agent] = pose_through_tf(
            t, base, schema.topic(schema.FRAME_LIDAR, agent), trial.lidar_mounts[agent], known
        )
    if agent in trial.camera_mounts and agent not in rec.camera_mounts:
        rec.camera_mounts[agent] = pose_through_tf(
            t, base, schema.topic(schema.FRAME_CAMERA, agent), trial.camera_mounts[agent], known
        )


def as_recording(trial: Trial, path: str, known=None) -> Recording:
    """What `read_recording` returns for the file `write_trial(trial, path, reuse)` writes, with
    `known` = `reuse.quaternions` (the source poses' quaternions,
    mmcd_data/geometry/quaternion.py)."""
    rec = Recording(info=trial.info, path=str(path))
    for frame in trial.frames:
        for agent in sorted(frame.agents, key=schema.agent_sort_key):
            add_agent(rec, trial, frame, agent, known)
        rec.actions.append(Stamped(frame.t_ns, through_json(frame.action)))
        if frame.hazard is not None:
            rec.hazard.append(Stamped(frame.t_ns, through_json(frame.hazard)))
        if frame.actors is not None:
            rec.actors.append(Stamped(frame.t_ns, through_json(frame.actors)))
    return rec


def as_trial(trial: Trial, path: str, sync: SyncConfig, known=None) -> Trial:
    """`synchronise(read_recording(path), sync)` for the file `write_trial(trial, path, reuse)`
    writes (`known` as in `as_recording`), built frame by frame when re-synchronising is an
    identity on the frames (`frames_rematch_themselves`), else by synchronising `as_recording`."""
    if not frames_rematch_themselves(trial, sync):
        return synchronise(as_recording(trial, path, known), sync)
    cameras, lidar_mounts, camera_mounts = _calibration_view(trial, known)
    frames = [_frame_view(trial, frame, sync, known) for frame in trial.frames]
    info = dataclasses.replace(trial.info, comm_range_m=sync.comm_range_m)
    return Trial(info, frames, cameras, lidar_mounts, camera_mounts)


def frames_rematch_themselves(trial: Trial, sync: SyncConfig) -> bool:
    """Whether `synchronise` of the canonical file matches every stream at frame i to frame i's
    message or to none: frames lie farther apart than the tolerance, and no frame is dropped (each
    has the ego pose, action and every ego sensor stream that any frame has)."""
    if not trial.frames:
        return False
    t = np.array([f.t_ns for f in trial.frames], dtype=np.int64)
    egos = [f.agents.get(schema.EGO) for f in trial.frames]
    if any(e is None or (e.lidar is None and e.rgb_jpeg is None) for e in egos):
        return False
    for has in (lambda e: e.lidar is not None, lambda e: e.rgb_jpeg is not None):
        if any(has(e) for e in egos) and not all(has(e) for e in egos):
            return False
    tol = tolerance_ns(trial.info.rate_hz, t, sync)
    return bool(np.all(np.diff(t) > tol))


def _calibration_view(trial: Trial, known) -> tuple[dict, dict, dict]:
    """Cameras and mounts as read back: one per agent that appears, in order of appearance."""
    rec = Recording(info=trial.info, path="")
    for frame in trial.frames:
        for agent in sorted(frame.agents, key=schema.agent_sort_key):
            t, base = frame.t_ns, schema.topic(schema.FRAME_BASE, agent)
            if agent in trial.cameras and agent not in rec.cameras:
                rec.cameras[agent] = mp.decode_calibration(
                    mp.encode_calibration(agent, t, trial.cameras[agent])
                )
            for sensor, mounts, found in (
                (schema.FRAME_LIDAR, trial.lidar_mounts, rec.lidar_mounts),
                (schema.FRAME_CAMERA, trial.camera_mounts, rec.camera_mounts),
            ):
                if agent in mounts and agent not in found:
                    child = schema.topic(sensor, agent)
                    found[agent] = pose_through_tf(t, base, child, mounts[agent], known)
    return rec.cameras, rec.lidar_mounts, rec.camera_mounts


def _frame_view(trial: Trial, frame: Frame, sync: SyncConfig, known) -> Frame:
    """One frame as `sync.build_frame` builds it from the read-back streams. It keeps its own
    index: a synchronised trial numbers its frames in order, so that is its position, and a trial
    of one live frame (mmcd_data/ingest/canonical.py) keeps the frame's number in its episode."""
    names = sorted(frame.agents, key=schema.agent_sort_key)
    views = {a: _agent_view(trial, frame, a, sync, known) for a in names}
    ego = views[schema.EGO]
    agents = {schema.EGO: ego}
    for name in names:
        af = views[name]
        if (
            name != schema.EGO
            and af is not None
            and distance_m(ego.pose, af.pose) <= sync.comm_range_m
        ):
            agents[name] = af
    return Frame(
        index=frame.index,
        t_ns=frame.t_ns,
        agents=agents,
        action=binarise_action(through_json(frame.action), sync.brake_threshold),
        hazard=through_json(frame.hazard) if frame.hazard is not None else None,
        actors=through_json(frame.actors) if frame.actors is not None else None,
    )


def _agent_view(
    trial: Trial, frame: Frame, agent: str, sync: SyncConfig, known
) -> AgentFrame | None:
    """As `sync.agent_frame` matches it: every stream at the frame time; None without a sensor."""
    obs, t = frame.agents[agent], frame.t_ns
    if obs.rgb_jpeg is None and obs.lidar is None:
        return None
    pose = pose_through_tf(
        t, schema.FRAME_WORLD, schema.topic(schema.FRAME_BASE, agent), obs.pose, known
    )
    af = AgentFrame(pose=np.asarray(pose, dtype=np.float64), speed=0.0)
    af.t_ns["pose"] = t
    if obs.rgb_jpeg is not None:
        af.rgb_jpeg, af.t_ns[schema.MODALITY_RGB] = bytes(obs.rgb_jpeg), t
    if obs.lidar is not None:
        af.lidar = downsample(obs.lidar, sync.max_points, f"{trial.info.trial_id}/{agent}/{t}")
        af.t_ns[schema.MODALITY_LIDAR] = t
    if obs.depth_mm is not None:
        af.depth_mm = mp.decode_depth(mp.encode_depth(agent, t, obs.depth_mm))
    af.speed = float(through_json({"speed": obs.speed})["speed"])
    return af

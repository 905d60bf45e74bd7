"""A synchronised trial as its canonical MCAP will read back, without reading the file.

`synchronise(read_recording(path))` of a trial just written by `write_trial` is what the shards
are built from. Reading the file back costs as much again as reading the source (zstd, CRCs,
protobuf), so a trial built in this run goes through the same encoders and decoders the MCAP
writer and reader use (`mcap_profile`), in memory, message by message: poses and mounts through
the FrameTransform quaternion, JSON payloads through the JSON encoder, calibration through the
protobuf message, every stream at the frame time. JPEG and LiDAR bytes are carried unchanged,
as the profile does. `tests/test_ingest.py` checks the samples are byte-equal to those of the
read-back file; a resumed run reads the file itself.
"""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

from mmcd_data import mcap_profile as mp
from mmcd_data import schema
from mmcd_data.trial import Frame, Recording, Stamped, Trial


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
    if agent in trial.cameras and agent not in rec.cameras:
        rec.cameras[agent] = mp.decode_calibration(mp.encode_calibration(agent, t, trial.cameras[agent]))
    rec.speeds.setdefault(agent, []).append(Stamped(t, float(through_json({"speed": obs.speed})["speed"])))
    rec.poses.setdefault(agent, []).append(Stamped(t, pose_through_tf(t, schema.FRAME_WORLD, base, obs.pose, known)))
    if agent in trial.lidar_mounts and agent not in rec.lidar_mounts:
        rec.lidar_mounts[agent] = pose_through_tf(t, base, schema.topic(schema.FRAME_LIDAR, agent), trial.lidar_mounts[agent], known)
    if agent in trial.camera_mounts and agent not in rec.camera_mounts:
        rec.camera_mounts[agent] = pose_through_tf(t, base, schema.topic(schema.FRAME_CAMERA, agent), trial.camera_mounts[agent], known)


def as_recording(trial: Trial, path: str, known=None) -> Recording:
    """What `read_recording` returns for the file `write_trial(trial, path, reuse)` writes, with
    `known` = `reuse.quaternions` (the source poses' quaternions, mmcd_data/quaternion.py)."""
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

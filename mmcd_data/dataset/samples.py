"""A synchronised `Trial` as WebDataset sample dicts, one per ego frame
(docs/data-contract.md §3.2).

A sample maps `__key__` to the key and each member name (`ego.rgb.jpg`, `cav1.lidar.npy`,
`meta.json`, `brake.cls`, and `ego.depth.npy` where depth was recorded) to its bytes. Encoding is
deterministic: `.npy` in format 1.0 of little-endian float32 (LiDAR) or uint16 (depth) without
pickle, `meta.json` with sorted keys and fixed separators.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from typing import Any

import numpy as np

from mmcd_data import schema
from mmcd_data.dataset.view_targets import in_boxes
from mmcd_data.io.strict_json import encode_json, to_plain  # noqa: F401 (re-exported: the sample encoding)
from mmcd_data.trial import AgentFrame, CameraIntrinsics, Frame, Trial


def encode_array(array: np.ndarray) -> bytes:
    """The one `.npy` encoder: an array → format 1.0, C order, no pickle, so the same array gives
    the same bytes whatever its memory layout (the shards are byte-reproducible,
    docs/reliability.md §4). The dtype is kept as given: a member's fixed dtype is the caller's
    (`encode_npy`, `encode_depth_npy`, the split's targets); a file written elsewhere (a cache
    of the trainer's) writes these bytes too."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def encode_npy(points: np.ndarray) -> bytes:
    """(N, 4) LiDAR points → `.npy` of little-endian float32 (schema.MEMBER_LIDAR)."""
    return encode_array(np.asarray(points, dtype=schema.LIDAR_DTYPE))


def encode_depth_npy(depth_mm: np.ndarray) -> bytes:
    """(H, W) uint16 mm → `.npy` of little-endian uint16 (schema.MEMBER_DEPTH)."""
    return encode_array(np.asarray(depth_mm, dtype=schema.DEPTH_DTYPE))


def decode_npy(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def camera_dict(cam: CameraIntrinsics | None) -> dict[str, float] | None:
    if cam is None:
        return None
    return {
        "width": cam.width,
        "height": cam.height,
        "fx": cam.fx,
        "fy": cam.fy,
        "cx": cam.cx,
        "cy": cam.cy,
    }


def agent_meta(trial: Trial, name: str, af: AgentFrame, ego: AgentFrame) -> dict[str, Any]:
    """Pose (base_link → world), speed, distance to the ego, and the sensor mounts that let a
    LiDAR model move this agent's points into the ego frame (paper §III-C). No per-stream source
    time: the canonical MCAP records every stream at the frame time, and samples are what it
    holds."""
    return {
        schema.META_POSE: af.pose,
        schema.META_SPEED: float(af.speed),
        schema.META_DISTANCE: float(np.linalg.norm(af.pose[:3, 3] - ego.pose[:3, 3])),
        schema.META_LIDAR_MOUNT: trial.lidar_mounts.get(name),
        schema.META_CAMERA_MOUNT: trial.camera_mounts.get(name),
        schema.META_CAMERA: camera_dict(trial.cameras.get(name)),
        schema.META_MODALITIES: agent_modalities(af),
    }


def agent_modalities(af: AgentFrame) -> list[str]:
    return [
        m
        for m, present in (
            (schema.MODALITY_LIDAR, af.lidar is not None),
            (schema.MODALITY_RGB, af.rgb_jpeg is not None),
        )
        if present
    ]


def frame_meta(trial: Trial, frame: Frame) -> dict[str, Any]:
    ego = frame.agents[schema.EGO]
    action = {k: v for k, v in frame.action.items() if k not in ("brake", "brake_raw")}
    meta = {
        schema.META_SCENARIO: trial.info.scenario,
        schema.META_TRIAL_ID: trial.info.trial_id,
        schema.META_FRAME: frame.index,
        schema.META_T_NS: frame.t_ns,
        schema.META_BRAKE: int(frame.action["brake"]),
        schema.META_BRAKE_RAW: float(frame.action.get("brake_raw", frame.action["brake"])),
        schema.META_ACTION: action,
        schema.META_AGENTS: {
            name: agent_meta(trial, name, af, ego) for name, af in sorted_agents(frame)
        },
    }
    if frame.hazard is not None:
        meta[schema.META_HAZARD] = frame.hazard
    box = hazard_box(frame.actors)
    if box is not None:
        meta[schema.META_HAZARD_ACTOR] = box
    actors = actor_entries(trial, frame)
    if actors is not None:
        meta[schema.META_ACTORS] = actors
    return meta


def actor_entries(trial: Trial, frame: Frame) -> list[dict[str, Any]] | None:
    """The frame's ground-truth actors within `schema.ACTOR_RANGE_M` of the ego, each with the
    count of every agent's LiDAR returns inside its box (docs/data-contract.md §3.3); None when the
    source has no actors' ground truth.

    The counts are the occlusion test of the auxiliary targets (`view_targets.vehicle_targets`):
    a LiDAR ray stops at the first surface, so a car hidden behind a building or a truck gets no
    returns from that agent, and any source with LiDAR and boxes has them."""
    listed = (frame.actors or {}).get("actors")
    if listed is None:
        return None
    ego_xy = frame.agents[schema.EGO].pose[:2, 3]
    near = [
        a
        for a in listed
        if np.hypot(*(np.asarray(a["center"][:2], np.float64) - ego_xy)) <= schema.ACTOR_RANGE_M
    ]
    returns: dict[str, np.ndarray] = {}
    for name, af in sorted_agents(frame):
        mount = trial.lidar_mounts.get(name)
        if af.lidar is None or mount is None or not near:
            continue
        world_from_lidar = af.pose @ mount
        points = af.lidar[:, :3].astype(np.float64) @ world_from_lidar[:3, :3].T
        returns[name] = in_boxes(points + world_from_lidar[:3, 3], near).sum(0)
    return [
        {**a, schema.META_LIDAR_RETURNS: {n: int(c[i]) for n, c in returns.items()}}
        for i, a in enumerate(near)
    ]


def hazard_box(actors: dict[str, Any] | None) -> dict[str, Any] | None:
    """The hazard actor's entry of the ground-truth actors message, or None without one."""
    if not actors or actors.get("hazard") is None:
        return None
    return next((a for a in actors.get("actors", []) if a.get("id") == actors["hazard"]), None)


def sorted_agents(frame: Frame) -> list[tuple[str, AgentFrame]]:
    return sorted(frame.agents.items(), key=lambda kv: schema.agent_sort_key(kv[0]))


def frame_sample(trial: Trial, frame: Frame) -> dict[str, Any]:
    sample: dict[str, Any] = {"__key__": schema.sample_key(trial.info.trial_id, frame.index)}
    for name, af in sorted_agents(frame):
        if af.rgb_jpeg is not None:
            sample[schema.member(schema.MEMBER_RGB, name)] = bytes(af.rgb_jpeg)
        if af.lidar is not None:
            sample[schema.member(schema.MEMBER_LIDAR, name)] = encode_npy(af.lidar)
        if af.depth_mm is not None:
            sample[schema.member(schema.MEMBER_DEPTH, name)] = encode_depth_npy(af.depth_mm)
    sample[schema.MEMBER_META] = encode_json(frame_meta(trial, frame))
    sample[schema.MEMBER_BRAKE] = b"1" if int(frame.action["brake"]) else b"0"
    return sample


def trial_samples(trial: Trial) -> Iterator[dict[str, Any]]:
    for frame in trial.frames:
        yield frame_sample(trial, frame)


def sample_agents(sample: dict[str, Any]) -> list[str]:
    names = {schema.parse_member(k)[0] for k in sample if not k.startswith("__")}
    return sorted((n for n in names if n is not None), key=schema.agent_sort_key)


def sample_modalities(sample: dict[str, Any]) -> list[str]:
    """The modalities of the sample's sensor members, by the contract's one member-name parser
    (`schema.member_modality_problem`); `__key__`, meta.json and brake.cls hold none."""
    found = {schema.member_modality_problem(k)[1] for k in sample}
    return sorted(m for m in found if m in schema.MODALITIES)

"""Synchronise a `Recording` (streams on their own clocks) onto the ego's frames
(docs/data-contract.md §1).

- Frames are built at the ego LiDAR times (the paper's 10 Hz decision rate); an ego without a
  LiDAR stream is framed by its camera times.
- Every other stream is matched by nearest time within a tolerance (default half the measured
  frame period). A frame whose required stream (ego pose, ego action, every ego sensor stream the
  recording has) finds no match is dropped and reported, never filled.
- A collaborator is kept at a frame only when its pose is matched there, it lies within the
  communication range τ of the ego (paper §IV-A, default 150 m) and it has a sensor there.
- LiDAR is downsampled to `max_points` per scan by a random subset seeded from the trial id,
  agent and scan time, so the same scan always keeps the same points (the order of the kept
  points is the recorded order). Scans within the budget are kept whole, which makes
  re-synchronising a canonical trial an identity.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from mmcd_data import schema
from mmcd_data.errors import DataError
from mmcd_data.io.text_seed import seed_from_text
from mmcd_data.trial import AgentFrame, Frame, Recording, Stamped, Trial

NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class SyncConfig:
    comm_range_m: float = schema.DEFAULT_COMM_RANGE_M
    tolerance_s: float | None = None  # None: half the measured ego frame period
    max_points: int | None = 8192  # LiDAR budget per scan; None keeps every point
    brake_threshold: float = schema.DEFAULT_BRAKE_THRESHOLD


def reference_times(rec: Recording) -> tuple[str, np.ndarray]:
    """The ego stream frames are built on, and its times."""
    for modality, streams in (
        (schema.MODALITY_LIDAR, rec.lidar),
        (schema.MODALITY_RGB, rec.images),
    ):
        if streams.get(schema.EGO):
            return modality, np.array([s.t_ns for s in streams[schema.EGO]], dtype=np.int64)
    raise DataError(rec.path, "ego has neither a LiDAR nor a camera stream")


def tolerance_ns(rate_hz: float, ref_t: np.ndarray, cfg: SyncConfig) -> int:
    """The matching tolerance for frames at `ref_t`; `rate_hz` (the recording's nominal rate)
    gives the period of a single frame."""
    if cfg.tolerance_s is not None:
        return int(round(cfg.tolerance_s * NS_PER_S))
    if len(ref_t) >= 2:
        period = float(np.median(np.diff(ref_t)))
    else:
        period = NS_PER_S / rate_hz
    return int(period // 2)


def match_nearest(stream_t: np.ndarray, frame_t: np.ndarray, tol_ns: int) -> np.ndarray:
    """Index into `stream_t` (sorted) of the nearest message to each frame time, -1 beyond `tol_ns`.
    Ties go to the earlier message."""
    if len(stream_t) == 0:
        return np.full(len(frame_t), -1, dtype=np.int64)
    right = np.clip(np.searchsorted(stream_t, frame_t, side="left"), 0, len(stream_t) - 1)
    left = np.clip(right - 1, 0, len(stream_t) - 1)
    d_left, d_right = np.abs(frame_t - stream_t[left]), np.abs(stream_t[right] - frame_t)
    best = np.where(d_left <= d_right, left, right)
    best_d = np.minimum(d_left, d_right)
    return np.where(best_d <= tol_ns, best, -1)


def times(stream: list[Stamped]) -> np.ndarray:
    return np.array([s.t_ns for s in stream], dtype=np.int64)


def downsample(points: np.ndarray, budget: int | None, seed_text: str) -> np.ndarray:
    """At most `budget` points: a random subset seeded by `seed_text`, in recorded order."""
    points = np.ascontiguousarray(points, dtype=schema.LIDAR_DTYPE)
    if budget is None or len(points) <= budget:
        return points
    keep = np.sort(
        np.random.default_rng(seed_from_text(seed_text)).choice(
            len(points), size=budget, replace=False, shuffle=False
        )
    )
    return points[keep]


def speed_from_poses(poses: list[Stamped], i: int) -> float:
    """Speed from neighbouring poses when no speed stream exists (central difference)."""
    lo, hi = max(i - 1, 0), min(i + 1, len(poses) - 1)
    if lo == hi:
        return 0.0
    dt = (poses[hi].t_ns - poses[lo].t_ns) / NS_PER_S
    dist = float(np.linalg.norm(poses[hi].value[:3, 3] - poses[lo].value[:3, 3]))
    return dist / dt if dt > 0 else 0.0


class _Matcher:
    """Per-stream nearest-time indices for all reference frames, computed once."""

    def __init__(self, ref_t: np.ndarray, tol: int):
        self.ref_t, self.tol = ref_t, tol
        self.cache: dict[int, np.ndarray] = {}

    def index(self, stream: list[Stamped] | None, i: int) -> int:
        if not stream:
            return -1
        key = id(stream)
        if key not in self.cache:
            self.cache[key] = match_nearest(times(stream), self.ref_t, self.tol)
        return int(self.cache[key][i])


def binarise_action(action: dict[str, Any], threshold: float) -> dict[str, Any]:
    """`brake` is the 0/1 label and `brake_raw` the continuous value (docs/data-contract.md §1). A
    source that gives both has applied its threshold (a topic map may override it per recording, the
    generator's label is the expert's decision): its label is kept. A source that gives one
    continuous `brake` is binarised here with `threshold`."""
    out = dict(action)
    if "brake_raw" in action and action["brake"] in (0, 1):
        out["brake"], out["brake_raw"] = int(action["brake"]), float(action["brake_raw"])
        return out
    out["brake_raw"] = float(action["brake"])
    out["brake"] = int(out["brake_raw"] >= threshold)
    return out


def agent_frame(
    rec: Recording, m: _Matcher, agent: str, i: int, budget: int | None
) -> AgentFrame | None:
    """The agent's matched streams at reference frame `i`; None without pose or any sensor."""
    poses = rec.poses.get(agent)
    pi = m.index(poses, i)
    if pi < 0:
        return None
    af = AgentFrame(pose=np.asarray(poses[pi].value, dtype=np.float64), speed=0.0)
    af.t_ns["pose"] = poses[pi].t_ns
    images, scans = rec.images.get(agent), rec.lidar.get(agent)
    ii, li = m.index(images, i), m.index(scans, i)
    if ii >= 0:
        af.rgb_jpeg, af.t_ns[schema.MODALITY_RGB] = images[ii].value, images[ii].t_ns
    if li >= 0:
        seed = f"{rec.info.trial_id}/{agent}/{scans[li].t_ns}"
        af.lidar, af.t_ns[schema.MODALITY_LIDAR] = (
            downsample(scans[li].value, budget, seed),
            scans[li].t_ns,
        )
    if af.rgb_jpeg is None and af.lidar is None:
        return None
    depth = rec.depth.get(agent)
    di = m.index(depth, i)
    if di >= 0:  # optional: the camera's depth channel, matched like the other streams
        af.depth_mm = depth[di].value
    si = m.index(rec.speeds.get(agent), i)
    af.speed = float(rec.speeds[agent][si].value) if si >= 0 else speed_from_poses(poses, pi)
    return af


def missing_ego_streams(rec: Recording, m: _Matcher, i: int) -> list[str]:
    required = {
        "pose": rec.poses.get(schema.EGO),
        "action": rec.actions,
        schema.MODALITY_RGB: rec.images.get(schema.EGO),
        schema.MODALITY_LIDAR: rec.lidar.get(schema.EGO),
    }
    missing = [name for name, s in required.items() if name in ("pose", "action") and not s]
    missing += [name for name, s in required.items() if s and m.index(s, i) < 0]
    return missing


def synchronise(rec: Recording, cfg: SyncConfig, problems: list[str] | None = None) -> Trial:
    """Frames at the ego's reference times; dropped frames are appended to `problems`.
    Raises DataError when no frame is left."""
    problems = [] if problems is None else problems
    _, ref_t = reference_times(rec)
    tol = tolerance_ns(rec.info.rate_hz, ref_t, cfg)
    m = _Matcher(ref_t, tol)
    frames: list[Frame] = []
    for i, t in enumerate(ref_t):
        missing = missing_ego_streams(rec, m, i)
        if missing:
            problems.append(
                f"frame at t={int(t)} ns: no ego {', '.join(missing)} "
                f"within {tol / 1e6:g} ms; frame dropped"
            )
            continue
        frame = build_frame(rec, m, i, int(t), cfg)
        frame.index = len(frames)
        frames.append(frame)
    if not frames:
        detail = f" ({problems[0]})" if problems else ""
        raise DataError(rec.path, f"no synchronised frame left{detail}")
    info = dataclasses.replace(
        rec.info, comm_range_m=cfg.comm_range_m
    )  # the range this trial was cut to
    return Trial(
        info=info,
        frames=frames,
        cameras=dict(rec.cameras),
        lidar_mounts=dict(rec.lidar_mounts),
        camera_mounts=dict(rec.camera_mounts),
    )


def build_frame(rec: Recording, m: _Matcher, i: int, t: int, cfg: SyncConfig) -> Frame:
    ego = agent_frame(rec, m, schema.EGO, i, cfg.max_points)
    action = binarise_action(rec.actions[m.index(rec.actions, i)].value, cfg.brake_threshold)
    speed = action.get("speed")
    if schema.EGO not in rec.speeds and isinstance(speed, (int, float)) and np.isfinite(speed):
        ego.speed = float(speed)  # the action's speed is the recorded one; poses only estimate it
    agents = {schema.EGO: ego}
    for name in rec.agents:
        if name == schema.EGO:
            continue
        af = agent_frame(rec, m, name, i, cfg.max_points)
        if af is not None and distance_m(ego.pose, af.pose) <= cfg.comm_range_m:
            agents[name] = af
    hi, ai = m.index(rec.hazard, i), m.index(rec.actors, i)
    return Frame(
        index=i,
        t_ns=t,
        agents=agents,
        action=action,
        hazard=rec.hazard[hi].value if hi >= 0 else None,
        actors=rec.actors[ai].value if ai >= 0 else None,
    )


def distance_m(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a)[:3, 3] - np.asarray(b)[:3, 3]))

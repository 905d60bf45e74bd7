"""The tests' one synthetic trial, one synthetic recording (`make_recording`, and the `recording`
fixture of tests/conftest.py) and one JPEG maker (shared: keep the builders small and general)."""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

from mmcd_data import schema
from mmcd_data.trial import (
    AgentFrame,
    CameraIntrinsics,
    Frame,
    Recording,
    Stamped,
    Trial,
    TrialInfo,
)

PERIOD_NS = 100_000_000  # 10 Hz
CAM = CameraIntrinsics(width=32, height=24, fx=20.0, fy=20.0, cx=16.0, cy=12.0)


def make_jpeg(
    seed: int, width: int = CAM.width, height: int = CAM.height, brake: int | None = None
) -> bytes:
    """Seeded noise as a JPEG; with `brake`, dark noise tinted red (brake) or blue (drive), so a
    model can learn the label from the image (tests/support/model_fixtures.py)."""
    rng = np.random.default_rng(seed)
    if brake is None:
        img = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    else:
        img = rng.integers(0, 60, (height, width, 3), dtype=np.uint8)
        img[..., 2 if brake else 0] += 150  # BGR
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def make_points(seed: int, n: int = 64) -> np.ndarray:
    return np.random.default_rng(seed).normal(0, 10, (n, 4)).astype(np.float32)


def make_pose(x: float, y: float = 0.0, z: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = (x, y, z)
    return pose


def mount(z: float) -> np.ndarray:
    m = np.eye(4)
    m[2, 3] = z
    return m


def camera_mount() -> np.ndarray:
    """The front camera's optical frame (z forward, x right, y down) → base_link, 1.5 m ahead,
    1.4 m up."""
    m = np.eye(4)
    m[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    m[:3, 3] = (1.5, 0.0, 1.4)
    return m


def make_info(trial_id: str = "overtaking-0000", scenario: str = "overtaking") -> TrialInfo:
    return TrialInfo(
        scenario=scenario, trial_id=trial_id, seed=0, source="test", origin="synthetic_trial"
    )


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def make_trial(
    n_frames: int = 4,
    agents: tuple[str, ...] = ("ego", "cav1"),
    trial_id: str = "overtaking-0000",
    scenario: str = "overtaking",
    n_points: int = 64,
    hazard: bool = False,
    brake_frames: Iterable[int] | None = None,
    seed: int | None = None,
) -> Trial:
    """A synchronised trial built directly, as the generator builds one: collaborator k drives
    10·k m ahead of the ego along x at 5 m/s; the ego brakes on `brake_frames` (default: the odd
    frames); `hazard` adds the hazard's hit counts to every frame.

    With `seed` the values are general rather than axis-aligned, for round trips that a shortcut
    would get wrong: each pose gets a seeded random rotation and offset, a cloud holds a -0.0,
    and the action carries the generator's extras (an infinite TTC, a cause that may be null)."""
    rng = None if seed is None else np.random.default_rng(seed)
    brakes = set(range(1, n_frames, 2) if brake_frames is None else brake_frames)
    frames = []
    for i in range(n_frames):
        t = i * PERIOD_NS
        afs = {}
        for k, agent in enumerate(agents):
            pose, points = make_pose(10.0 * k + 0.5 * i), make_points(k * 1000 + i, n_points)
            if rng is not None:
                pose[:3, :3] = random_rotation(rng)
                pose[:3, 3] += rng.normal(scale=50, size=3)
                points = rng.normal(scale=20, size=(n_points, 4)).astype(np.float32)
                points[0, 0] = -0.0
            afs[agent] = AgentFrame(
                pose=pose,
                speed=5.0,
                rgb_jpeg=make_jpeg(k * 1000 + i),
                lidar=points,
                t_ns={"pose": t, "rgb": t, "lidar": t},
            )
        brake = int(i in brakes)
        action = {
            "brake": brake,
            "brake_raw": float(brake),
            "throttle": 0.3,
            "steer": 0.0,
            "speed": 5.0,
        }
        if rng is not None:
            action |= {
                "ttc_s": 1.5 if brake else float("inf"),
                "cause": "actor_7" if brake else None,
            }
        hz = {
            "actor": 7,
            "agents": {
                a: {"lidar_returns": k * i, "pixels": 3 * k * i} for k, a in enumerate(agents)
            },
        }
        frames.append(
            Frame(index=i, t_ns=t, agents=afs, action=action, hazard=hz if hazard else None)
        )
    return Trial(
        info=make_info(trial_id, scenario),
        frames=frames,
        cameras={a: CAM for a in agents},
        lidar_mounts={a: mount(1.8) for a in agents},
        camera_mounts={a: camera_mount() for a in agents},
    )


def make_recording(
    n_frames: int = 5,
    agents: tuple[str, ...] = ("ego", "cav1"),
    trial_id: str = "overtaking-0000",
    scenario: str = "overtaking",
    n_points: int = 64,
    offsets_m: dict[str, float] | None = None,
    jitter_ns: int = 0,
    brake_every: int = 2,
    path: str = "synthetic.mcap",
) -> Recording:
    """Every agent drives along x at 5 m/s; collaborator k starts `offsets_m[agent]` (default
    10·k m) ahead. Sensors of collaborators are `jitter_ns` late; actions brake on every
    `brake_every` frame."""
    offsets_m = offsets_m or {}
    rec = Recording(info=make_info(trial_id, scenario), path=path)
    for k, agent in enumerate(agents):
        dx = offsets_m.get(agent, 10.0 * k)
        late = 0 if agent == schema.EGO else jitter_ns
        ts = [i * PERIOD_NS for i in range(n_frames)]
        rec.poses[agent] = [Stamped(t, make_pose(dx + 0.5 * i)) for i, t in enumerate(ts)]
        rec.speeds[agent] = [Stamped(t, 5.0) for t in ts]
        rec.images[agent] = [Stamped(t + late, make_jpeg(k * 1000 + i)) for i, t in enumerate(ts)]
        rec.lidar[agent] = [
            Stamped(t + late, make_points(k * 1000 + i, n_points)) for i, t in enumerate(ts)
        ]
        rec.cameras[agent] = CAM
        rec.lidar_mounts[agent] = mount(1.8)
        rec.camera_mounts[agent] = mount(1.5)
    rec.actions = [
        Stamped(
            i * PERIOD_NS,
            {"brake": float(i % brake_every == 0), "throttle": 0.3, "steer": 0.0, "speed": 5.0},
        )
        for i in range(n_frames)
    ]
    return rec

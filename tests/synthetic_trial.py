"""A small synthetic Trial (2 agents, 3 frames by default) for round-trip tests."""

from __future__ import annotations

import cv2
import numpy as np

from mmcd_data.quaternion import pose_from_xyz_yaw
from mmcd_data.trial import AgentFrame, CameraIntrinsics, Frame, Trial, TrialInfo


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def jpeg(rng: np.random.Generator, width: int = 64, height: int = 48) -> bytes:
    img = rng.integers(0, 255, size=(height, width, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def make_trial(n_frames: int = 3, agents=("ego", "cav1"), seed: int = 0, points: int = 100,
               brake_frames=(1,)) -> Trial:
    rng = np.random.default_rng(seed)
    cam = CameraIntrinsics(64, 48, 50.0, 50.5, 32.0, 24.0)
    lidar_mount = pose_from_xyz_yaw(0.0, 0.0, 1.8, 0.0)
    camera_mount = np.eye(4)
    camera_mount[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # optical → base_link
    camera_mount[:3, 3] = (1.5, 0.0, 1.4)
    frames = []
    for i in range(n_frames):
        obs = {}
        for k, agent in enumerate(agents):
            pose = np.eye(4)
            pose[:3, :3] = _rotation(rng)
            pose[:3, 3] = rng.normal(scale=50, size=3) + (10.0 * k, 0, 0)
            pts = rng.normal(scale=20, size=(points, 4)).astype(np.float32)
            pts[0, 0] = -0.0
            obs[agent] = AgentFrame(pose=pose, speed=float(rng.uniform(0, 10)), rgb_jpeg=jpeg(rng), lidar=pts)
        brake = int(i in brake_frames)
        action = {"brake": brake, "throttle": 0.3, "steer": -0.01 * i, "speed": obs["ego"].speed,
                  "brake_raw": float(brake), "ttc_s": 1.5 if brake else float("inf"),
                  "cause": "actor_7" if brake else None}
        hazard = {"actor": 7, "agents": {a: {"lidar_returns": 3 * k, "pixels": 10 * k} for k, a in enumerate(agents)}}
        frames.append(Frame(index=i, t_ns=1_000_000_000 + i * 100_000_000, agents=obs, action=action, hazard=hazard))
    return Trial(
        info=TrialInfo("overtaking", "overtaking-0000", seed, "mmcd-sim", "test", 10.0, 150.0),
        frames=frames,
        cameras={a: cam for a in agents},
        lidar_mounts={a: lidar_mount for a in agents},
        camera_mounts={a: camera_mount for a in agents},
    )

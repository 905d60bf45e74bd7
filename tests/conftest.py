"""Small synthetic trials and recordings for tests (shared: keep builders small and general)."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from fixtures_path import FIXTURES, in_ci, missing_reason

from mmcd_data import schema
from mmcd_data.trial import AgentFrame, CameraIntrinsics, Frame, Recording, Stamped, Trial, TrialInfo

PERIOD_NS = 100_000_000  # 10 Hz
CAM = CameraIntrinsics(width=32, height=24, fx=20.0, fy=20.0, cx=16.0, cy=12.0)


def make_jpeg(seed: int, width: int = CAM.width, height: int = CAM.height) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (height, width, 3), dtype=np.uint8)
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


def make_info(trial_id: str = "overtaking-0000", scenario: str = "overtaking") -> TrialInfo:
    return TrialInfo(scenario=scenario, trial_id=trial_id, seed=0, source="test", origin="conftest")


def make_recording(n_frames: int = 5, agents: tuple[str, ...] = ("ego", "cav1"), trial_id: str = "overtaking-0000",
                   scenario: str = "overtaking", n_points: int = 64, offsets_m: dict[str, float] | None = None,
                   jitter_ns: int = 0, brake_every: int = 2, path: str = "synthetic.mcap") -> Recording:
    """Every agent drives along x at 5 m/s; collaborator k starts `offsets_m[agent]` (default 10·k m)
    ahead. Sensors of collaborators are `jitter_ns` late; actions brake on every `brake_every` frame."""
    offsets_m = offsets_m or {}
    rec = Recording(info=make_info(trial_id, scenario), path=path)
    for k, agent in enumerate(agents):
        dx = offsets_m.get(agent, 10.0 * k)
        late = 0 if agent == schema.EGO else jitter_ns
        ts = [i * PERIOD_NS for i in range(n_frames)]
        rec.poses[agent] = [Stamped(t, make_pose(dx + 0.5 * i)) for i, t in enumerate(ts)]
        rec.speeds[agent] = [Stamped(t, 5.0) for t in ts]
        rec.images[agent] = [Stamped(t + late, make_jpeg(k * 1000 + i)) for i, t in enumerate(ts)]
        rec.lidar[agent] = [Stamped(t + late, make_points(k * 1000 + i, n_points)) for i, t in enumerate(ts)]
        rec.cameras[agent] = CAM
        rec.lidar_mounts[agent] = mount(1.8)
        rec.camera_mounts[agent] = mount(1.5)
    rec.actions = [Stamped(i * PERIOD_NS, {"brake": float(i % brake_every == 0), "throttle": 0.3, "steer": 0.0,
                                           "speed": 5.0}) for i in range(n_frames)]
    return rec


def make_trial(n_frames: int = 4, agents: tuple[str, ...] = ("ego", "cav1"), trial_id: str = "overtaking-0000",
               scenario: str = "overtaking", n_points: int = 64, hazard: bool = False) -> Trial:
    """A synchronised trial built directly (as the generator does)."""
    frames = []
    for i in range(n_frames):
        t = i * PERIOD_NS
        afs = {a: AgentFrame(pose=make_pose(10.0 * k + 0.5 * i), speed=5.0, rgb_jpeg=make_jpeg(k * 1000 + i),
                             lidar=make_points(k * 1000 + i, n_points),
                             t_ns={"pose": t, "rgb": t, "lidar": t}) for k, a in enumerate(agents)}
        action = {"brake": i % 2, "brake_raw": float(i % 2), "throttle": 0.3, "steer": 0.0, "speed": 5.0}
        hz = {"actor": 7, "agents": {a: {"lidar_returns": k * i, "pixels": 3 * k * i} for k, a in enumerate(agents)}}
        frames.append(Frame(index=i, t_ns=t, agents=afs, action=action, hazard=hz if hazard else None))
    return Trial(info=make_info(trial_id, scenario), frames=frames, cameras={a: CAM for a in agents},
                 lidar_mounts={a: mount(1.8) for a in agents}, camera_mounts={a: mount(1.5) for a in agents})


@pytest.fixture
def shared_fixtures() -> Path:
    """The shared fixtures folder (tests/fixtures_path.py); skips without it, fails in CI."""
    reason = missing_reason(FIXTURES)
    if reason is None:
        return FIXTURES
    if in_ci():
        pytest.fail(f"{reason}; CI is set, so the tests that need it fail instead of skipping", pytrace=False)
    pytest.skip(reason)


@pytest.fixture
def recording() -> Recording:
    return make_recording()


@pytest.fixture(scope="module")
def module_tmp_path(tmp_path_factory, request) -> Path:
    """A folder for a module's shared fixtures, deleted when the module is done. pytest keeps
    tmp_path_factory folders for the whole session, and the suite's runs (a tiny model still has a
    full ResNet-18 and its Adam state) would add up to gigabytes on the runner's disk."""
    root = tmp_path_factory.mktemp(request.module.__name__.removeprefix("test_"))
    yield root
    shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op torch thread for a module: on a shared 2-core runner, more threads spin
    against each other (use with `pytestmark = pytest.mark.usefixtures("one_torch_thread")`)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)

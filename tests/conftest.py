"""Shared fixtures, and a synthetic recording built from the pieces of the one synthetic trial
(tests/synthetic_trial.py)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

# Under pytest-xdist (`-n 2`, scripts/test.sh) each worker process is one of the two cores: one
# thread each for torch / OpenMP / BLAS, in the worker and in the processes its tests start, set
# before anything imports them (two workers of two threads each would spin against each other).
if os.environ.get("PYTEST_XDIST_WORKER"):
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import pytest
from fixtures_path import FIXTURES, in_ci, missing_reason
from s3_server import s3  # noqa: F401 — the S3 server fixture, for any module that asks
from synthetic_trial import CAM, PERIOD_NS, make_info, make_jpeg, make_points, make_pose, mount

from mmcd_data import schema
from mmcd_data.trial import Recording, Stamped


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


@pytest.fixture
def shared_fixtures() -> Path:
    """The shared fixtures folder (tests/fixtures_path.py); skips without it, fails in CI."""
    reason = missing_reason(FIXTURES)
    if reason is None:
        return FIXTURES
    if in_ci():
        pytest.fail(
            f"{reason}; CI is set, so the tests that need it fail instead of skipping",
            pytrace=False,
        )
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

"""Shared fixtures, and a synthetic recording built from the pieces of the one synthetic trial
(tests/support/synthetic_trial.py)."""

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
from support.fixtures_path import FIXTURES, in_ci, missing_reason
from support.s3_server import s3  # noqa: F401 — the S3 server fixture, for any module that asks
from support.synthetic_trial import make_recording

from mmcd_data.trial import Recording


@pytest.fixture
def shared_fixtures() -> Path:
    """The shared fixtures folder (tests/support/fixtures_path.py); skips without it, fails in
    CI."""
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

"""The shared fixtures folder: a test that needs it is skipped without it, and fails in CI."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from support import REPO
from support.fixtures_path import in_ci, missing_reason

TESTS = REPO / "tests"


@pytest.mark.parametrize(
    "value, expected",
    [("", False), ("0", False), ("false", False), ("true", True), ("1", True), ("yes", True)],
)
def test_ci_is_read_from_the_environment(monkeypatch, value, expected):
    monkeypatch.setenv("CI", value)
    assert in_ci() is expected


def test_reason_names_the_folder_and_the_variable(tmp_path):
    assert missing_reason(tmp_path) is None
    reason = missing_reason(tmp_path / "absent")
    assert str(tmp_path / "absent") in reason and "MMCD_FIXTURES" in reason and "\n" not in reason


def _run_inner(tmp_path: Path, ci: str | None) -> subprocess.CompletedProcess:
    """A one-test session using our conftest, with MMCD_FIXTURES pointing at a missing folder."""
    inner = tmp_path / "inner"
    inner.mkdir(exist_ok=True)
    shutil.copy(TESTS / "conftest.py", inner / "conftest.py")
    shutil.copytree(TESTS / "support", inner / "support")
    (inner / "test_needs.py").write_text(
        "def test_needs(shared_fixtures):\n    assert shared_fixtures.is_dir()\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env.update(
        MMCD_FIXTURES=str(tmp_path / "absent"),
        PYTHONPATH=os.pathsep.join([str(REPO), str(inner)]),
    )
    if ci is not None:
        env["CI"] = ci
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", str(inner)],
        cwd=inner,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_without_the_folder_the_test_is_skipped_saying_why(tmp_path):
    run = _run_inner(tmp_path, ci=None)
    assert run.returncode == 0, run.stdout + run.stderr
    assert (
        "1 skipped" in run.stdout
        and f"shared fixtures folder {tmp_path / 'absent'} is absent" in run.stdout
    )


def test_in_ci_without_the_folder_the_test_fails_naming_it(tmp_path):
    run = _run_inner(tmp_path, ci="true")
    assert run.returncode == 1, run.stdout + run.stderr
    assert "skipped" not in run.stdout and f"{tmp_path / 'absent'} is absent" in run.stdout

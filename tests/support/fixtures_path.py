"""Where the shared fixture recordings live: real files written by other tools (rosbag2 bags,
a ROS 2 MCAP) that the adapter tests read. They are not in the repository; by default they sit
beside the clone in `../shared/fixtures/`, and `MMCD_FIXTURES` points elsewhere.

A test that needs them takes the `shared_fixtures` fixture (tests/conftest.py): without the
folder it is skipped with the reason, unless `CI` is set, where a skip would hide a lost folder,
so there it fails naming the folder.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV_VAR = "MMCD_FIXTURES"
DEFAULT = Path(__file__).resolve().parents[2].parent / "shared" / "fixtures"
FIXTURES = Path(os.environ.get(ENV_VAR) or DEFAULT).absolute()


def in_ci() -> bool:
    """`CI` set to anything but empty, 0, false or no (CI services set CI=true)."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def missing_reason(folder: Path = FIXTURES) -> str | None:
    """Why the fixtures cannot be read, in one line, or None when they can."""
    if folder.is_dir():
        return None
    return f"shared fixtures folder {folder} is absent (put it there or set {ENV_VAR})"

"""What the tests share beyond fixtures: synthetic trials and recordings, tiny case folders, a
re-recorder into users' formats, a ROS 2 bag writer, the S3 server, the shared fixtures folder.
`tests/` is on the tests' import path (pyproject.toml), so a test imports these as
`from support.synthetic_trial import make_recording`."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]  # the repository's root

#!/usr/bin/env bash
# Set up (scripts/setup.sh) and run the test suite. This is the command README and CI run.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# shellcheck disable=SC1091
source .venv/bin/activate
# Lint and format first (pyproject.toml [tool.ruff]): a second or two, and a failure names the line.
ruff check .
ruff format --check .
# One worker per core (pytest-xdist), a test file's tests on one worker (their module fixtures,
# e.g. the Ray instance and the S3 server, start once); tests/conftest.py gives each worker one
# thread. Arguments go to pytest (e.g. `-n 0` for one process, `tests/model/training/test_train.py`).
python -m pytest -n auto --dist loadfile "$@"

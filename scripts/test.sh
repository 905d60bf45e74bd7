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
python -m pytest "$@"

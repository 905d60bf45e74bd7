#!/usr/bin/env bash
# Set up (scripts/setup.sh) and run the test suite. This is the command README and CI run.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# shellcheck disable=SC1091
source .venv/bin/activate
python -m pytest "$@"

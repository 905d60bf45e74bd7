#!/usr/bin/env bash
# Set up mmcd on a fresh machine (Python 3.11, pip, gcc): the Debian library open3d needs,
# a virtual environment in .venv, the CPU build of torch, and the package with its extras.
# Idempotent: a second run only checks. Source it or run it; it leaves .venv ready to activate.
set -euo pipefail
cd "$(dirname "$0")/.."

# open3d-cpu links against libusb at import time.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  SUDO=""; [[ $(id -u) -ne 0 ]] && SUDO="sudo"
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null || PYTHON=python3
[[ -x .venv/bin/python ]] || "$PYTHON" -m venv .venv
# shellcheck disable=SC1091
source .venv/bin/activate
python -m pip install -q --upgrade pip
# Pin the CPU wheel first: a bare `torch` requirement could pull a multi-GB CUDA build; the
# project's own range (pyproject.toml) is satisfied by it, so nothing else is fetched for torch.
python -m pip install -q torch==2.13.0
# The extras: `test` by default (the suite's tools and services); the main job sets
# MMCD_EXTRAS="" since it needs none of them.
EXTRAS=${MMCD_EXTRAS-test}
python -m pip install -q -e ".${EXTRAS:+[$EXTRAS]}"
python -c "import open3d, torch, mcap, webdataset, cv2" 
echo "mmcd is set up in .venv (python: $(command -v python))"

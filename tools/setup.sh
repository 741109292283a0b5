#!/usr/bin/env bash
# Set up (or refresh) this checkout's environment: a Python 3.11 venv with every dependency,
# the package installed in development mode, and its ROS 2 messages built by colcon.
# Idempotent: a second run only checks what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)

PY=${PYTHON:-python3.11}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -r requirements.txt
.venv/bin/python -m pip install -q --disable-pip-version-check --no-deps -e .
echo "environment ready: $ROOT/.venv"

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

# ROS 2 messages (msg/, package gear_vibration_msgs), built by colcon (../shared/ROS_ENV.md). The PyPI wheels'
# CMake exports point at the interpreter they were built with: point that at this venv.
PYINC=$(.venv/bin/python -c 'import sysconfig;print(sysconfig.get_paths()["include"])')
PYLIB=$(.venv/bin/python -c 'import sysconfig;print(sysconfig.get_paths()["purelib"])')
mkdir -p /opt/python/cp311-cp311/include /opt/python/cp311-cp311/lib/python3.11
ln -sfn "$PYINC" /opt/python/cp311-cp311/include/python3.11
ln -sfn "$PYLIB" /opt/python/cp311-cp311/lib/python3.11/site-packages
stamp=install/.msg-stamp
if [ ! -f "$stamp" ] || [ -n "$(find msg -newer "$stamp" 2>/dev/null)" ]; then
  mkdir -p build
  (
    export VIRTUAL_ENV="$ROOT/.venv" PATH="$ROOT/.venv/bin:$PATH"
    export AMENT_PREFIX_PATH="$VIRTUAL_ENV" CMAKE_PREFIX_PATH="$VIRTUAL_ENV"
    colcon --log-base build/colcon-log build --paths msg --build-base build/colcon \
      --install-base install --cmake-args -DBUILD_TESTING=OFF -DPython3_EXECUTABLE="$VIRTUAL_ENV/bin/python" \
      > build/colcon.log 2>&1 || { tail -n 40 build/colcon.log; exit 1; }
  )
  touch "$stamp"
fi
echo "messages built: $ROOT/install"

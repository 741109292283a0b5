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
# pip warns, for every package it looks up, of each index location in the machine's pip
# configuration that does not exist (hundreds of lines on a machine whose global config names
# missing folders); those are counted in one line, anything else pip says is shown as it is
missing_index="^WARNING: Location '.*' is ignored: it is neither a file nor a directory\.\$"
pip_install() {
  local log status=0 n
  log=$(mktemp)
  .venv/bin/python -m pip install -q --disable-pip-version-check "$@" 2> "$log" || status=$?
  grep -v -- "$missing_index" "$log" >&2 || true
  n=$(grep -c -- "$missing_index" "$log" || true)
  if [ "$n" -gt 0 ]; then
    echo "pip: $n look-ups skipped index locations of the pip configuration that do not exist" >&2
  fi
  rm -f "$log"
  return "$status"
}
pip_install -r requirements.txt
pip_install --no-deps -e .
echo "environment ready: $ROOT/.venv"

# ROS 2 messages (msg/, package gear_vibration_msgs), built by colcon (docs/install.md).
# Everything stays inside this checkout: the PyPI wheels' CMake exports name their build
# image's interpreter (/opt/python/cp311-cp311/...), and msg/CMakeLists.txt points those
# paths at the interpreter given here, so no machine-wide link is made or read.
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

# The Foxglove client of the tests (test/test_foxglove_live.py): its source in test/foxglove_client,
# installed with the npm packages its package-lock.json pins into .venv/foxglove_client (with the
# rest of the environment, out of the source tree); `npm ci` only when the lock file changed.
client=.venv/foxglove_client
if command -v npm > /dev/null; then
  mkdir -p "$client"
  cp test/foxglove_client/client.mjs "$client/"
  if ! cmp -s test/foxglove_client/package-lock.json "$client/package-lock.json" || [ ! -d "$client/node_modules" ]; then
    cp test/foxglove_client/package.json test/foxglove_client/package-lock.json "$client/"
    (cd "$client" && npm ci --no-audit --no-fund --loglevel=error > /dev/null) || { echo "npm ci failed in $client"; exit 1; }
  fi
  echo "Foxglove test client ready: $ROOT/$client"
else
  echo "npm not found: the Foxglove client test (test/test_foxglove_live.py) will fail; install node and npm"
fi

# The compiled kernel, into numba's cache beside the sources: a first start of the node then
# loads it instead of compiling it (the node waits for it either way before it takes inputs).
tools/run python -m gear_vibration.twin.precompile

# Debian's Chromium lays out the study report in test_report_page.py (the page must fit 1600 px).
# It is the one thing set up outside the checkout: a system package, installed when missing.
if ! command -v chromium > /dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get > /dev/null; then
    echo "installing Debian's chromium (for the report's browser test) ..."
    mkdir -p build; { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } > build/apt.log 2>&1 \
      || { tail -n 20 build/apt.log; echo "apt-get install chromium failed"; exit 1; }
  else
    echo "chromium not found: test_report_page.py's browser test will fail; install it (Debian: apt-get install chromium)"
  fi
fi
echo "chromium: $(command -v chromium || echo missing)"

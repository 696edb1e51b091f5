#!/usr/bin/env bash
# Build an interface package of interfaces/ (vision_msgs by default, or the one named third) with
# plain CMake and install it into the venv (or, with a system ROS 2 sourced, into the venv as an
# overlay). Handles the two quirks of the ROS wheels: exported CMake targets that name include
# directories of the machine that built the wheels.
#   tools/build_interfaces.sh VENV [SYSTEM_ROS] [PACKAGE]
set -euo pipefail
VENV=$1
SYSTEM_ROS=${2:-0}
PKG=${3:-vision_msgs}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
BUILD=$ROOT/build/$PKG
PY=$VENV/bin/python
mkdir -p "$BUILD"
LOG=$BUILD/build.log
: > "$LOG"

if [ "$SYSTEM_ROS" = 0 ]; then
  inc=$("$PY" -c "import sysconfig; print(sysconfig.get_paths()['include'])")
  npinc=$("$PY" -c "import numpy; print(numpy.get_include())")
  # (none left to rewrite on a second build: grep finds nothing, which is not a failure)
  { grep -rlE '/opt/python/cp311-cp311/' "$VENV/share" --include='*.cmake' 2>/dev/null || true; } | while read -r f; do
    sed -i -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#$npinc#g" \
           -e "s#/opt/python/cp311-cp311/include/python3.11#$inc#g" "$f"
  done
  export AMENT_PREFIX_PATH=$VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}
  export CMAKE_PREFIX_PATH=$VENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}
  export PATH=$VENV/bin:$PATH
fi

if ! cmake -S "$ROOT/interfaces/$PKG" -B "$BUILD" \
    -DCMAKE_INSTALL_PREFIX="$VENV" -DPython3_EXECUTABLE="$PY" -DBUILD_TESTING=OFF >>"$LOG" 2>&1 \
  || ! cmake --build "$BUILD" -j "$(nproc)" >>"$LOG" 2>&1 \
  || ! cmake --install "$BUILD" >>"$LOG" 2>&1; then
  tail -n 30 "$LOG" >&2
  exit 1
fi

# The generated Python package lands in $VENV/lib/python3.11/site-packages (rosidl's default for
# this prefix); the .so libraries in $VENV/lib, which the wheels' bootstrapper puts on the path.

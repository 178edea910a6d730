#!/usr/bin/env bash
# Build srv_defs/ (the ament_cmake package mace_ros_interfaces) and install it into a venv prefix,
# the way shared/notes/ros2-wheels.md records it works with the PyPI ROS 2 wheels.
set -euo pipefail
venv=$(cd "${1:-.venv}" && pwd)
root=$(cd "$(dirname "$0")/.." && pwd)
py="$venv/bin/python3"
include=$("$py" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
numpy_include=$("$py" -c 'import numpy; print(numpy.get_include())')
# The wheels' exported CMake files carry their builder's Python paths: point them at this venv.
{ grep -rlE "/opt/python/cp311-cp311/(include|lib)" "$venv/share" --include='*_rosidl_generator_pyExport*.cmake' 2>/dev/null || true; } |
  xargs -r sed -i \
    -e "s#/opt/python/cp311-cp311/include/python3.11#${include}#g" \
    -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#${numpy_include}#g"
build="$root/build/srv_defs"
AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv" cmake -S "$root/srv_defs" -B "$build" \
  -DCMAKE_INSTALL_PREFIX="$venv" -DPython3_EXECUTABLE="$py" -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build "$build" -j"$(nproc)" >/dev/null
cmake --install "$build" >/dev/null
echo "mace_ros_interfaces installed into $venv"

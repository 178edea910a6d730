# Shared by tools/build_interfaces.sh and tools/build_moveit_msgs.sh (source it, do not run it):
# build an ament_cmake interface package and install it into a venv prefix, the way
# shared/notes/ros2-wheels.md records it works with the PyPI ROS 2 wheels.

# ament_venv VENV: set $venv (absolute), $root (the repository) and $py, and point the wheels'
# exported CMake files, which carry their builder's Python paths, at this venv (idempotent).
ament_venv() {
  venv=$(cd "${1:-.venv}" && pwd)
  root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
  py="$venv/bin/python3"
  local include numpy_include
  include=$("$py" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
  numpy_include=$("$py" -c 'import numpy; print(numpy.get_include())')
  { grep -rlE "/opt/python/cp311-cp311/(include|lib)" "$venv/share" --include='*_rosidl_generator_pyExport*.cmake' 2>/dev/null || true; } |
    xargs -r sed -i \
      -e "s#/opt/python/cp311-cp311/include/python3.11#${include}#g" \
      -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#${numpy_include}#g"
}

# ament_build SOURCE_DIR BUILD_DIR [EXTRA_PREFIXES]: configure, build and install into $venv.
# AMENT_PREFIX_PATH is the venv (plus EXTRA_PREFIXES, colon-separated, when given).
ament_build() {
  local src=$1 build=$2 prefixes="$venv${3:+:$3}"
  AMENT_PREFIX_PATH="$prefixes" CMAKE_PREFIX_PATH="$prefixes" cmake -S "$src" -B "$build" \
    -DCMAKE_INSTALL_PREFIX="$venv" -DPython3_EXECUTABLE="$py" -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release >/dev/null
  cmake --build "$build" -j"$(nproc)" >/dev/null
  cmake --install "$build" >/dev/null
}

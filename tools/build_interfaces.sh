#!/usr/bin/env bash
# Build srv_defs/ (the ament_cmake package mace_ros_interfaces) and install it into a venv prefix,
# the way shared/notes/ros2-wheels.md records it works with the PyPI ROS 2 wheels.
set -euo pipefail
source "$(dirname "$0")/ament_build.sh"
ament_venv "${1:-.venv}"
# The caller's ament prefixes too: a real moveit_msgs there (the subset then is not built) must be found.
ament_build "$root/srv_defs" "$root/build/srv_defs" "${AMENT_PREFIX_PATH:-}"
echo "mace_ros_interfaces installed into $venv"

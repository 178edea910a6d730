#!/usr/bin/env bash
# Build srv_defs/ (the ament_cmake package mace_ros_interfaces) and install it into a venv prefix,
# the way shared/notes/ros2-wheels.md records it works with the PyPI ROS 2 wheels.
set -euo pipefail
source "$(dirname "$0")/ament_build.sh"
ament_venv "${1:-.venv}"
ament_build "$root/srv_defs" "$root/build/srv_defs"
echo "mace_ros_interfaces installed into $venv"

#!/usr/bin/env bash
# Build the mace_ros wire-identical subset of moveit_msgs (moveit_msgs_subset/: object_recognition_msgs,
# octomap_msgs, then moveit_msgs) into a venv prefix, for setups with no real moveit_msgs (none is on
# PyPI). Where a real moveit_msgs is importable or on AMENT_PREFIX_PATH, nothing is built: the real
# one must never be shadowed. Ours are told apart by the marker in their package.xml description.
set -euo pipefail
source "$(dirname "$0")/ament_build.sh"
ament_venv "${1:-.venv}"
marker="mace_ros wire-identical subset"
subset="$root/moveit_msgs_subset"

# real_prefix NAME: print the install prefix of a real (not ours) NAME and succeed, or fail.
real_prefix() {
  local name=$1 p loc IFS=:
  for p in ${AMENT_PREFIX_PATH:-}; do
    [ -n "$p" ] && [ -f "$p/share/$name/package.xml" ] || continue
    grep -q "$marker" "$p/share/$name/package.xml" || { echo "$p"; return 0; }
  done
  unset IFS
  # Found by the venv's Python (its own site-packages, or PYTHONPATH from a sourced ROS)?
  loc=$("$py" -c 'import importlib.util, sys
s = importlib.util.find_spec(sys.argv[1])
print(s.submodule_search_locations[0] if s and s.submodule_search_locations else "")' "$name" 2>/dev/null) || loc=""
  [ -n "$loc" ] || return 1
  p=$(cd "$loc/../../../.." && pwd)  # <prefix>/lib/pythonX.Y/site-packages/NAME
  if [ -f "$p/share/$name/package.xml" ] && grep -q "$marker" "$p/share/$name/package.xml"; then
    return 1
  fi
  echo "$p"
}

if where=$(real_prefix moveit_msgs); then
  echo "real moveit_msgs found in $where: not building the mace_ros moveit_msgs subset"
  exit 0
fi
extra=""
for pkg in object_recognition_msgs octomap_msgs moveit_msgs; do
  if [ "$pkg" != moveit_msgs ] && where=$(real_prefix "$pkg"); then
    echo "real $pkg found in $where: using it"
    extra="${extra:+$extra:}$where"
    continue
  fi
  ament_build "$subset/$pkg" "$root/build/moveit_msgs_subset/$pkg" "$extra"
  echo "$pkg (mace_ros subset) installed into $venv"
done

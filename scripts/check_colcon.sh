#!/usr/bin/env bash
# CI check of the ROS packaging without ROS: colcon (from PyPI) builds the ament_python package,
# the executables land where `ros2 run ntrl_ros planner|trainer` looks, and each starts far
# enough to say clearly that rclpy is missing. (msg_defs/ is ament_cmake and needs ROS: not here.)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="$root/.venv/bin/python"
"$py" -m colcon --help >/dev/null 2>&1 || "$py" -m pip install --quiet colcon-common-extensions
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cd "$work"
"$py" -m colcon build --paths "$root" --event-handlers console_direct- >colcon.log 2>&1 || { cat colcon.log; exit 1; }
site="$(ls -d install/ntrl_ros/lib/python3*/site-packages)"
for exe in planner trainer; do
  bin="install/ntrl_ros/lib/ntrl_ros/$exe"
  [ -x "$bin" ] || { echo "colcon check: $bin is missing"; exit 1; }
  set +e
  out="$(PYTHONPATH="$site" "$py" "$bin" 2>&1)"
  rc=$?
  set -e
  if [ "$rc" -ne 1 ] || ! grep -q "rclpy is not available" <<<"$out"; then
    echo "colcon check: $exe should report the missing rclpy and exit 1; got rc=$rc: $out"
    exit 1
  fi
done
for f in share/ament_index/resource_index/packages/ntrl_ros share/ntrl_ros/package.xml \
         share/ntrl_ros/launch/ntrl.launch.py share/ntrl_ros/config/planner.yaml; do
  [ -e "install/ntrl_ros/$f" ] || { echo "colcon check: install/ntrl_ros/$f is missing"; exit 1; }
done
echo "colcon check: ntrl_ros builds; planner and trainer installed and report the missing rclpy"

#!/usr/bin/env bash
# Start one node of this package the way `ros2 run kite_towing <exe>` does:
#   scripts/ros2run.sh plant_node --ros-args -p clock_mode:=realtime
#   scripts/ros2run.sh nmpc_node --ros-args -p design:=multistage_1
# Executables: plant_node, nmpc_node, recorder_node (and the kite-* commands).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/_venv.sh"
exe="${1:?usage: ros2run.sh <executable> [--ros-args ...]}"; shift
exec "$exe" "$@"

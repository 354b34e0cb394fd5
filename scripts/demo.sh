#!/usr/bin/env bash
# The main job: one full closed-loop run over ROS 2 (standard_1 on the nominal plant with the
# sinusoidal wind, 150 s, lock-step), recorded to runs/demo/bag, with summary.json and
# trajectory.png. Extra arguments go to kite-run (see: kite-run --help).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/_venv.sh"
kite-run --controller standard_1 --E0 5 --c-tilde 0.028 --wind sinusoid --duration 150 \
  --out runs/demo "$@"
echo
echo "summary: runs/demo/summary.json"; cat runs/demo/summary.json
echo "plot:    runs/demo/trajectory.png"

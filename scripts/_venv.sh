#!/usr/bin/env bash
# Sourced by the other scripts: makes sure .venv exists with the pinned requirements and
# this package installed (editable), then puts it first on PATH.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
STAMP="$VENV/.kite_towing-requirements"
want="$(cat "$ROOT/requirements.txt" "$ROOT/requirements-dev.txt" "$ROOT/setup.py" | sha256sum | cut -d' ' -f1)"
# (also when the package itself went missing from the venv, e.g. after a manual pip call)
if [ ! -x "$VENV/bin/python" ] || [ "$(cat "$STAMP" 2>/dev/null)" != "$want" ] \
   || ! "$VENV/bin/python" -I -c 'import kite_control, kite_plant' 2>/dev/null; then
  echo "[setup] creating $VENV from the pinned requirements (about 30 s)"
  PY="${PYTHON:-python3}"
  "$PY" -c 'import sys; sys.exit(0 if sys.version_info[:2] >= (3, 11) else 1)' \
    || { echo "[setup] Python 3.11 or newer is needed (found $("$PY" --version))" >&2; exit 1; }
  [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
  # (pip's warnings about unreadable local index folders of this machine are dropped)
  quiet_pip() { "$VENV/bin/python" -m pip install -q --disable-pip-version-check "$@" \
    2> >(grep -v 'is neither a file nor a directory' >&2); }
  quiet_pip -r "$ROOT/requirements-dev.txt"
  quiet_pip --no-deps -e "$ROOT"
  echo "$want" > "$STAMP"
fi
export PATH="$VENV/bin:$PATH"
# ROS 2 from the pip wheels: keep logs out of ~/.ros, stay on this machine, use Fast DDS.
export ROS_LOG_DIR="${ROS_LOG_DIR:-$ROOT/runs/ros_log}"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
unset ROS_LOCALHOST_ONLY
if [ -n "${RMW_IMPLEMENTATION:-}" ] && [ "$RMW_IMPLEMENTATION" != rmw_fastrtps_cpp ]; then unset RMW_IMPLEMENTATION; fi
mkdir -p "$ROS_LOG_DIR"
cd "$ROOT"

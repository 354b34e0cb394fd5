#!/usr/bin/env bash
# The test suite (pytest). Extra arguments go to pytest.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/_venv.sh"
export ROS_LOG_DIR="$(mktemp -d)"
set +e
python -m pytest "$@"
code=$?
set -e
# pytest's "no tests collected" (exit 5) must not pass silently.
if [ "$code" -eq 5 ]; then echo "test.sh: pytest collected no tests" >&2; exit 1; fi
exit "$code"

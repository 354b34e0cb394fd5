"""Shared test set-up: ROS logs in a temporary folder, the repository on sys.path."""

import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
os.environ.setdefault('ROS_LOG_DIR', tempfile.mkdtemp(prefix='kite_ros_log_'))
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

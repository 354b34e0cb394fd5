"""Starting the nodes as separate processes, the way ``ros2 run`` does (ROS-free).

No ``launch`` package is available from the pip wheels; this module holds the little
that a closed-loop run needs: the node's command line, its environment on the run's
ROS domain (the domain itself: :mod:`kite_control.tools.domains`), clean stopping
(SIGINT, then SIGTERM, then SIGKILL), and processes that end with the process that
started them (:class:`ParentWatch`), also on ``kill -9``.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from kite_control.tools.domains import DOMAIN_PIDS_ENV, record_pid
from kite_plant.parent_watch import NODE_LOG_ENV, PARENT_PID_ENV

#: [s] a runner (kite-run) whose own runner is gone gets to stop its nodes before it
#: ends itself hard; then each node, seeing it gone, stops within ORPHAN_GRACE_S.
RUNNER_GRACE_S = 2.0


def stop_signals_as_interrupt() -> None:
    """Make SIGTERM (and SIGINT) raise KeyboardInterrupt in the main thread, so a command
    stopped by ``kill`` cleans up (stops its child processes) exactly as on Ctrl-C.
    SIGINT is set explicitly too: a command started in the background by a
    non-interactive shell inherits SIGINT ignored, and Python then keeps it ignored."""
    def handler(signum, frame):
        raise KeyboardInterrupt(f'signal {signum}')
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


NODE_MODULES = {
    'plant_node': 'kite_plant.ros.plant_node',
    'nmpc_node': 'kite_control.nodes.nmpc_node',
    'recorder_node': 'kite_control.nodes.recorder_node',
    'monitor_node': 'kite_control.nodes.monitor_node',
    'lifecycle_manager': 'kite_control.nodes.lifecycle_manager',
    'estimator_node': 'kite_control.nodes.estimator_node',
}


def node_command(executable: str) -> list[str]:
    """The command that starts ``executable`` of this package: the installed console
    script beside the interpreter, else ``python -m module``."""
    bindir = Path(sys.executable).parent
    script = bindir / executable
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    found = shutil.which(executable)
    if found and Path(found).parent == bindir:
        return [found]
    return [sys.executable, '-m', NODE_MODULES[executable]]


def ros_environment(domain: int, log_dir: Path) -> dict[str, str]:
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.pop('ROS_LOCALHOST_ONLY', None)
    env['ROS_LOG_DIR'] = str(log_dir)
    env['PYTHONUNBUFFERED'] = '1'
    if env.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp') != 'rmw_fastrtps_cpp':
        env.pop('RMW_IMPLEMENTATION')
    return env


@dataclass
class NodeProcess:
    """A node started in its own process group, its output teed to a log file."""

    name: str
    argv: list[str]
    env: dict[str, str]
    log_path: Path
    on_line: Callable[[str, str], None] | None = None
    proc: subprocess.Popen | None = None
    lines: list[str] = field(default_factory=list)
    _threads: list[threading.Thread] = field(default_factory=list)

    def start(self) -> 'NodeProcess':
        self._log = open(self.log_path, 'w', encoding='utf-8')
        # The node ends itself when this process is gone (ParentWatch), also after a
        # kill -9 of it; its PID goes into the domain's record (DomainLock).
        env = {**self.env, PARENT_PID_ENV: str(os.getpid()),
               NODE_LOG_ENV: str(Path(self.log_path).resolve())}
        self.proc = subprocess.Popen(self.argv, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     text=True, bufsize=1, start_new_session=True)
        if env.get(DOMAIN_PIDS_ENV):
            record_pid(env[DOMAIN_PIDS_ENV], self.proc.pid)
        t = threading.Thread(target=self._pump, daemon=True)
        t.start()
        self._threads.append(t)
        return self

    def _pump(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            self._log.write(line)
            self._log.flush()
            self.lines.append(line)
            if self.on_line is not None:
                self.on_line(self.name, line.rstrip('\n'))

    def wait_for_line(self, text: str, timeout: float) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if any(text in line for line in self.lines):
                return True
            if self.proc is not None and self.proc.poll() is not None:
                return any(text in line for line in self.lines)
            time.sleep(0.02)
        return False

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def wait(self, timeout: float | None = None) -> int | None:
        assert self.proc is not None
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT, then SIGTERM, then SIGKILL; returns the exit status (0 if it
        never started)."""
        if self.proc is None:
            return 0
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 5.0),
                          (signal.SIGKILL, 5.0)):
            if self.returncode is not None:
                break
            self.signal(sig)
            self.wait(wait)
        for t in self._threads:
            t.join(timeout=2.0)
        self._log.close()
        return int(self.returncode if self.returncode is not None else -9)

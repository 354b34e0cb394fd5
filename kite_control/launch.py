"""Starting the nodes as separate processes, the way ``ros2 run`` does (ROS-free).

No ``launch`` package is available from the pip wheels; this module holds the little
that a closed-loop run needs: the node's command line, an isolated ROS domain, and
clean stopping (SIGINT, then SIGTERM, then SIGKILL).
"""

from __future__ import annotations

import fcntl
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Callable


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
    'plant_node': 'kite_plant.plant_node',
    'nmpc_node': 'kite_control.nmpc_node',
    'recorder_node': 'kite_control.recorder_node',
    'monitor_node': 'kite_control.monitor_node',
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


class DomainLock:
    """Holds a ROS_DOMAIN_ID (1..100) for this process through a lock file, so
    parallel runs on one machine never share a DDS domain."""

    def __init__(self, preferred: int | None = None) -> None:
        self.domain: int | None = None
        self._file: IO | None = None
        folder = Path(tempfile.gettempdir()) / 'kite_towing_domains'
        folder.mkdir(exist_ok=True)
        candidates = [preferred] if preferred is not None else \
            [1 + (os.getpid() + i) % 100 for i in range(100)]
        for d in candidates:
            f = open(folder / f'{d}.lock', 'w')
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                f.close()
                continue
            self.domain, self._file = d, f
            return
        raise RuntimeError('no free ROS domain id in 1..100 (all held by other runs)')

    def release(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> 'DomainLock':
        return self

    def __exit__(self, *exc) -> None:
        self.release()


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
        self.proc = subprocess.Popen(self.argv, env=self.env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     text=True, bufsize=1, start_new_session=True)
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

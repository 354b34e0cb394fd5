"""Processes that end with the process that started them (ROS-free), also when that
one was killed with ``kill -9``.

A runner (kite-run, kite-study) puts its PID into the environment of each process it
starts (:data:`PARENT_PID_ENV`); the child's :class:`ParentWatch` notices within 0.1 s
that its parent is gone (``os.getppid()`` changed), asks for a clean stop (a recorder
closes its bag), and arms a hard deadline (``faulthandler``, in C, so that a main
thread stuck in a long solve does not keep the process alive).
"""

from __future__ import annotations

import faulthandler
import os
import threading
from typing import Callable

#: Environment variable naming the PID of the process that started this one; a
#: :class:`ParentWatch` stops its process once that parent is gone.
PARENT_PID_ENV = 'KITE_PARENT_PID'
#: Environment variable: the log file a node's output goes to once its parent is gone
#: (the parent's pump, which wrote it until then, died with it).
NODE_LOG_ENV = 'KITE_NODE_LOG'
#: [s] a process whose parent is gone gets to stop cleanly before it ends itself hard
#: (a recorder closes its bag in well under a second).
ORPHAN_GRACE_S = 3.0


class ParentWatch:
    """Ends this process once the process that started it is gone, also after a
    ``kill -9`` of that parent (which cannot pass anything on).

    The parent's PID comes from ``KITE_PARENT_PID`` (taken out of the environment, so
    that this process's own children do not inherit it); "gone" means ``os.getppid()``
    differs from it (the orphan was re-parented to PID 1 or a subreaper; the pip ROS
    wheels re-exec the interpreter in place, which keeps PID and parent). A daemon
    thread polls every ``period_s``; on "gone" it calls ``on_gone`` (a clean stop
    request) and arms faulthandler's C-level timer, which ends the process with status
    1 after ``grace_s`` even if the main thread is stuck in C code holding the GIL.
    Without the variable the watch does nothing.
    """

    def __init__(self, on_gone: Callable[[], None], grace_s: float = ORPHAN_GRACE_S,
                 period_s: float = 0.1, log_path: str | None = None) -> None:
        value = os.environ.pop(PARENT_PID_ENV, '')
        self.parent: int | None = int(value) if value.isdigit() else None
        self.on_gone = on_gone
        self.grace_s = grace_s
        self.period_s = period_s
        self.log_path = log_path
        self.fired = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def gone(self) -> bool:
        """True when the recorded parent is no longer this process's parent."""
        return self.parent is not None and os.getppid() != self.parent

    def start(self) -> 'ParentWatch':
        if self.parent is not None and self._thread is None:
            self._thread = threading.Thread(target=self._run, name='parent-watch',
                                            daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop watching (the hard deadline, once armed, stays)."""
        self._stop.set()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            if self.gone():
                self.fire()
                return

    def fire(self) -> None:
        """Parent gone: output to the log file, hard deadline armed, clean stop asked."""
        if self.fired:
            return
        self.fired = True
        self._redirect_output()
        print(f'[{os.getpid()}] the starting process (PID {self.parent}) is gone: stopping '
              f'(ended hard in {self.grace_s:g} s if not stopped by then)', flush=True)
        faulthandler.dump_traceback_later(self.grace_s, exit=True)
        self.on_gone()

    def _redirect_output(self) -> None:
        """Point stdout/stderr (a pipe to the dead parent) at the log file, else at
        /dev/null: a write to the broken pipe would raise in the middle of a close."""
        try:
            fd = os.open(self.log_path or os.devnull, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
        except OSError:
            fd = os.open(os.devnull, os.O_WRONLY)
        for target in (1, 2):
            os.dup2(fd, target)
        os.close(fd)

"""Orphan checks: does a killed runner leave node processes or a busy domain behind?

ROS-free apart from the lazy graph probe of ``kite_control.tools.domains.domain_in_use``.
:func:`kill_runner_check` is the chaos fault "runner killed with -9": it starts a
``kite-run``, kills it with SIGKILL once the plant flies, and reports how many of its
node processes are left after 5 s and whether its domain can be taken again.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from kite_control.tools.domains import DomainLock, is_node_process

#: The plant's log line once every subscriber matched: the run is flying.
FLYING_LINE = 'subscribers matched; starting'


def processes_with(text: str, nodes_only: bool = False) -> list[int]:
    """PIDs (other than this process) whose command line contains ``text`` (e.g. a
    run's output folder: each node's params file is in it); ``nodes_only``: only this
    package's node executables."""
    found = []
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmd = (entry / 'cmdline').read_bytes().replace(b'\0', b' ').decode(errors='replace')
        except OSError:
            continue
        if text in cmd and (not nodes_only or is_node_process(int(entry.name))):
            found.append(int(entry.name))
    return sorted(found)


def wait_until_gone(text: str, timeout: float, nodes_only: bool = False) -> float | None:
    """Seconds until no process with ``text`` in its command line is left (polled every
    50 ms), or None if some are still there after ``timeout``."""
    t0 = time.monotonic()
    while True:
        if not processes_with(text, nodes_only):
            return time.monotonic() - t0
        if time.monotonic() - t0 >= timeout:
            return None
        time.sleep(0.05)


def wait_for_log_line(log: Path, text: str, timeout: float,
                      proc: subprocess.Popen | None = None) -> bool:
    """True once ``log`` holds ``text``; False after ``timeout`` or when ``proc`` ended."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            if text in log.read_text(errors='replace'):
                return True
        except OSError:
            pass
        if proc is not None and proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


def kite_run_argv(argv: list[str], out: Path, domain: int | None) -> list[str]:
    """The command of a ``kite-run`` with ``argv`` writing to ``out`` (on ``domain``)."""
    cmd = [sys.executable, '-m', 'kite_control.tools.run', *argv, '--out', str(out)]
    return cmd + (['--domain-id', str(domain)] if domain is not None else [])


def domain_reusable(domain: int) -> tuple[bool, str]:
    """Whether a new run could take ``domain`` now, and what is alive on it if not
    (lock held by a live run, recorded node processes, DDS participants, nodes)."""
    try:
        lock = DomainLock(domain)
    except ValueError as err:   # SettingsError: held, or live nodes on it
        return False, str(err)
    lock.release()
    return True, ''


def kill_runner_check(argv: list[str], out: Path, domain: int | None = None,
                      after_s: float = 1.0, flying_timeout_s: float = 120.0,
                      settle_s: float = 5.0) -> dict:
    """Start ``kite-run argv --out out [--domain-id domain]``, SIGKILL it ``after_s``
    after its plant started flying, then report: ``nodes_left_after_5s`` (node
    processes of the run still alive ``settle_s`` after the kill), ``nodes_gone_s``
    (seconds until the last one ended, None if not within ``settle_s``),
    ``domain_reusable`` (and ``domain_busy``: what is alive on it), ``bag_closed``
    (the recorder closed its bag with metadata) and ``flew`` (the plant started)."""
    out = Path(out)
    (out / 'logs').mkdir(parents=True, exist_ok=True)
    if domain is None:      # a free one, named explicitly so that it is known
        probe = DomainLock()
        domain = probe.domain
        probe.release()
    marker = str(out.resolve() / 'params')
    with open(out / 'kite-run.log', 'w', encoding='utf-8') as log:
        runner = subprocess.Popen(kite_run_argv(argv, out.resolve(), domain), stdout=log,
                                  stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    flew = wait_for_log_line(out / 'logs' / 'plant.log', FLYING_LINE, flying_timeout_s,
                             runner)
    if flew:
        time.sleep(after_s)
    runner.send_signal(signal.SIGKILL)
    runner.wait()
    gone_s = wait_until_gone(marker, settle_s, nodes_only=True)
    # (once all are gone none comes back: the runner that started them is dead)
    left = [] if gone_s is not None else processes_with(marker, nodes_only=True)
    report = {'flew': flew, 'domain': domain, 'runner_pid': runner.pid,
              'nodes_left_after_5s': len(left), 'nodes_left_pids': left,
              'nodes_gone_s': gone_s,
              'bag_closed': (out / 'bag' / 'metadata.yaml').exists()}
    report['domain_reusable'], report['domain_busy'] = domain_reusable(domain)
    return report


def main(argv: list[str] | None = None) -> None:
    """``python -m kite_control.tools.orphans [kite-run options]``: the check, as JSON."""
    import json
    import tempfile
    args = list(sys.argv[1:] if argv is None else argv)
    out = Path(tempfile.mkdtemp(prefix='kite_orphans_'))
    print(json.dumps(kill_runner_check(args or ['--duration', '30', '--no-plot'], out),
                     indent=2))


if __name__ == '__main__':
    main()

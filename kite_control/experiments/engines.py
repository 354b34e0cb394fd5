"""Where a study's runs execute: on this machine (``local``) or on a Ray cluster (``ray``).

An engine gets one :class:`RunTask` at a time (from a worker thread of the study) and
gives back a :class:`RunResult`; the study around it (resumption, study_run.json, the
progress lines) is the same whichever engine runs. Both run the same command, ``kite-run``
as a subprocess, through :func:`run_kite`: the local engine writes straight into the
study folder, a Ray task writes into a temp folder on its worker's host and returns the
folder as a tarball (workers may be other machines: no shared filesystem is assumed),
which the study unpacks into the run's folder. Each kite-run takes its ROS domain on the
host it runs on (:class:`~kite_control.tools.domains.DomainLock`); runs on different hosts
never meet, discovery being LOCALHOST.

``ray`` is imported only by :class:`RayEngine` (and in its tasks), so ``--engine local``
never needs it.
"""

from __future__ import annotations

import io
import os
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from kite_control.tools.launch import stop_signals_as_interrupt
from kite_plant.parent_watch import PARENT_PID_ENV

ENGINES = ('local', 'ray')
#: [s] a kite-run asked to stop (SIGTERM: it stops its nodes) gets before a SIGKILL.
STOP_WAIT_S = 30.0
#: [s] a worker's temp folder of a run whose worker died is swept after this long.
STALE_WORK_S = 600.0
WORK_PREFIX = 'kite-study-'


def kite_run_command() -> list[str]:
    """The installed ``kite-run`` beside this interpreter, else ``python -m``."""
    script = Path(sys.executable).parent / 'kite-run'
    return [str(script)] if script.is_file() else [sys.executable, '-m', 'kite_control.tools.run']


@dataclass(frozen=True)
class RunTask:
    """One kite-run to execute: its arguments (``--out`` is the study's run folder; a
    Ray task replaces it with a folder of its own), the CPUs it asks for, and the
    design file's bytes when its controller is a file (a remote worker lacks it)."""

    run_id: str
    argv: tuple[str, ...]
    run_dir: Path
    cpus: int = 1
    design: tuple[str, bytes] | None = None
    #: The driver's OMP_NUM_THREADS (None: unset): a Ray worker sets its own, which
    #: would reach the solvers and could change their arithmetic.
    omp_num_threads: str | None = None


@dataclass
class RunResult:
    """What became of a RunTask. ``files``: the run folder as a tar (Ray only);
    ``error``: why the engine has no result (the task failed, was lost twice, ...)."""

    returncode: int | None = None
    output: str = ''
    stderr: str = ''
    wall_s: float = 0.0
    host: str = ''
    domain: int | None = None
    pid: int | None = None
    started_at: float = 0.0
    files: bytes | None = None
    retries: int = 0
    error: str = ''
    stopped: bool = False

    def placement(self, engine: str) -> dict:
        """Where and how the run ran (the run folder's placement.json)."""
        return {'engine': engine, 'host': self.host, 'ros_domain_id': self.domain,
                'runner_pid': self.pid, 'started_at': self.started_at,
                'wall_time_s': self.wall_s, 'retries': self.retries,
                'returncode': self.returncode, 'error': self.error}


class Engine(Protocol):
    """What a study needs of an engine (thread-safe: runs come from a pool)."""

    name: str

    def slots(self, runs: int) -> int:
        """How many runs the study hands over at once."""

    def prepare(self) -> None:
        """Get ready (in the main thread) before the first run is launched."""

    def launch(self, task: RunTask) -> RunResult:
        """Run ``task`` to its end (blocking) and say what became of it."""

    def stop(self) -> int:
        """Stop (cancel) what runs or waits; returns how many were under way."""

    def describe(self) -> dict:
        """The engine's line in the study's engine.json."""


# --------------------------------------------------------------------------- kite-run


def held_domain(pid: int) -> int | None:
    """The ROS domain whose lock file names ``pid`` as its holder (DomainLock writes
    its holder's PID into ``<tmp>/kite_towing_domains/<d>.lock``)."""
    folder = Path(tempfile.gettempdir()) / 'kite_towing_domains'
    for lock in folder.glob('*.lock'):
        try:
            if lock.read_text().split()[:1] == [str(pid)]:
                return int(lock.stem)
        except (OSError, ValueError):
            continue
    return None


def default_signals() -> None:
    """(In the child, before exec) no signal blocked, SIGINT and SIGTERM at their
    defaults: a Ray worker blocks or ignores them, and a kite-run inheriting that
    would stop each node only by SIGTERM after a 10 s wait for its SIGINT."""
    signal.pthread_sigmask(signal.SIG_SETMASK, [])
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)


def start_kite(argv: list[str], env: dict[str, str] | None = None,
               cwd: Path | None = None, reset_signals: bool = False) -> subprocess.Popen:
    """Start ``kite-run argv``; it (and through it each node) ends itself when this
    process is gone, also after a kill -9 of it (KITE_PARENT_PID, ParentWatch)."""
    env = {**(os.environ if env is None else env), PARENT_PID_ENV: str(os.getpid())}
    return subprocess.Popen(kite_run_command() + list(argv), text=True, cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            stdin=subprocess.DEVNULL, env=env,
                            preexec_fn=default_signals if reset_signals else None)


def wait_kite(proc: subprocess.Popen, out: Path) -> RunResult:
    """Wait for a kite-run, noting the ROS domain it took; its output goes to
    ``out/kite-run.log``."""
    t0, started = time.monotonic(), time.time()
    found: list[int] = []
    done = threading.Event()

    def watch() -> None:
        while not done.is_set() and not found:
            d = held_domain(proc.pid)
            if d is not None:
                found.append(d)
            done.wait(0.2)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        while True:
            # (in short waits: a Ray cancel is a KeyboardInterrupt raised between
            # bytecodes, which a communicate() blocked in select would never see)
            try:
                stdout, stderr = proc.communicate(timeout=0.5)
                break
            except subprocess.TimeoutExpired:
                continue
    finally:
        done.set()
        watcher.join(timeout=2.0)
    (out / 'kite-run.log').write_text(stdout + stderr)
    return RunResult(returncode=proc.returncode, output=stdout + stderr, stderr=stderr,
                     wall_s=time.monotonic() - t0, host=socket.gethostname(),
                     domain=found[0] if found else held_domain(proc.pid), pid=proc.pid,
                     started_at=started)


def stop_kite(proc: subprocess.Popen, wait_s: float = STOP_WAIT_S) -> None:
    """SIGTERM (kite-run stops its nodes like on Ctrl-C), then SIGKILL."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def with_out(argv: tuple[str, ...] | list[str], flag: str, value: str) -> list[str]:
    """``argv`` with the value after ``flag`` replaced."""
    a = list(argv)
    a[a.index(flag) + 1] = value
    return a


# --------------------------------------------------------------------------- local


class LocalEngine:
    """Up to ``jobs`` kite-run processes at once on this machine (today's pool)."""

    name = 'local'

    def __init__(self, jobs: int = 1) -> None:
        self.jobs = jobs
        self._lock = threading.Lock()
        self._procs: set[subprocess.Popen] = set()
        self._stopping = False

    def slots(self, runs: int) -> int:
        return self.jobs

    def prepare(self) -> None:
        pass

    def launch(self, task: RunTask) -> RunResult:
        with self._lock:
            if self._stopping:
                return RunResult(stopped=True, error='the study was stopped')
            proc = start_kite(list(task.argv))
            self._procs.add(proc)
        try:
            return wait_kite(proc, task.run_dir)
        finally:
            with self._lock:
                self._procs.discard(proc)

    def stop(self) -> int:
        with self._lock:
            self._stopping = True
            running = list(self._procs)
        for proc in running:
            proc.send_signal(signal.SIGTERM)
        return len(running)

    def describe(self) -> dict:
        return {'engine': self.name, 'jobs': self.jobs}


# --------------------------------------------------------------------------- ray


def pack(folder: Path) -> bytes:
    """``folder``'s files as an uncompressed tar (the bag's MCAP is compressed already)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode='w') as tar:
        for entry in sorted(folder.iterdir()):
            tar.add(entry, arcname=entry.name)
    return buf.getvalue()


def unpack(files: bytes, run_dir: Path) -> None:
    """Put a returned run folder into ``run_dir``: each top-level entry replaces the one
    of that name (a stale bag of an earlier attempt is not mixed in), others stay."""
    incoming = Path(tempfile.mkdtemp(prefix='.incoming-', dir=run_dir))
    try:
        with tarfile.open(fileobj=io.BytesIO(files), mode='r') as tar:
            tar.extractall(incoming, filter='data')
        for entry in incoming.iterdir():
            target = run_dir / entry.name
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)
            elif target.exists() or target.is_symlink():
                target.unlink()
            entry.rename(target)
    finally:
        shutil.rmtree(incoming, ignore_errors=True)


def sweep_stale_work(root: Path | None = None) -> None:
    """Remove the temp folders of runs whose worker died (named by its PID) long ago."""
    root = Path(root or tempfile.gettempdir())
    for d in root.glob(f'{WORK_PREFIX}*'):
        try:
            pid = int(d.name[len(WORK_PREFIX):].split('-', 1)[0])
            old = time.time() - d.stat().st_mtime > STALE_WORK_S
        except (ValueError, OSError):
            continue
        if old and not Path(f'/proc/{pid}').exists():
            shutil.rmtree(d, ignore_errors=True)


def _worker_inputs(task: RunTask, work: Path) -> tuple[list[str], dict[str, str]]:
    """The argv and environment of a task's kite-run on this worker: ``--out`` in
    ``work``; a design file the same as the driver's where the driver had it (or, kept
    relative, under ``work``, the kite-run's cwd), else in ``work/designs``."""
    argv = with_out(task.argv, '--out', str(work / task.run_id))
    if task.design is not None:
        path, data = task.design
        p = Path(path)
        same = p.is_absolute() and p.is_file() and p.read_bytes() == data
        if not same:
            if p.is_absolute() or '..' in p.parts:
                p = work / 'designs' / p.name
                argv = with_out(argv, '--controller', str(p))
            else:
                p = work / p
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
    env = dict(os.environ)
    env.pop('OMP_NUM_THREADS', None)
    if task.omp_num_threads is not None:
        env['OMP_NUM_THREADS'] = task.omp_num_threads
    return argv, env


def ray_run_task(task: RunTask, attempts) -> RunResult:
    """The body of one Ray task: ``kite-run`` on this worker's host, its folder returned
    as a tarball. Each attempt is counted in ``attempts`` (an actor), so the study can
    say how many retries a lost worker cost. A cancel (KeyboardInterrupt here) stops
    the kite-run."""
    import ray
    try:
        ray.get(attempts.begin.remote(task.run_id, socket.gethostname(), os.getpid()))
    except Exception:   # (the counter is for reporting only; the run goes on)
        pass
    sweep_stale_work()
    work = Path(tempfile.mkdtemp(prefix=f'{WORK_PREFIX}{os.getpid()}-{task.run_id}-'))
    try:
        out = work / task.run_id
        out.mkdir()
        argv, env = _worker_inputs(task, work)
        proc = start_kite(argv, env, cwd=work, reset_signals=True)
        try:
            result = wait_kite(proc, out)
        except BaseException:
            stop_kite(proc)
            raise
        result.host = f'{socket.gethostname()} ({ray.util.get_node_ip_address()})'
        result.files = pack(out)
        return result
    finally:
        shutil.rmtree(work, ignore_errors=True)


class Attempts:
    """Ray actor: the attempts each run's task made (a retried task counts twice)."""

    def __init__(self) -> None:
        self.log: dict[str, list[tuple[str, int]]] = {}

    def begin(self, run_id: str, host: str, pid: int) -> int:
        self.log.setdefault(run_id, []).append((host, pid))
        return len(self.log[run_id])

    def attempts(self, run_id: str) -> list[tuple[str, int]]:
        return list(self.log.get(run_id, []))


#: Ray 2.60 makes a loopback node address this machine's external one
#: (``services.resolve_ip_for_localhost``) unless this variable is 0, read when ray is
#: imported.
LOOPBACK_ENV = 'RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER'


def _connect_options(address: str) -> dict:
    """ray.init's options for ``address``: a loopback cluster gets a loopback driver
    (Ray would else look for a node on this machine's external address)."""
    host = address.removeprefix('ray://').rsplit(':', 1)[0]
    opts: dict = {'address': address, 'log_to_driver': False, 'logging_level': 'warning'}
    if host in ('127.0.0.1', 'localhost') and not address.startswith('ray://'):
        opts['_node_ip_address'] = '127.0.0.1'
    return opts


def _import_ray(address: str):
    """``ray``, imported for a driver of the cluster at ``address``."""
    if '_node_ip_address' in _connect_options(address) and 'ray' not in sys.modules:
        os.environ.setdefault(LOOPBACK_ENV, '0')
    import ray
    return ray


@dataclass
class RayEngine:
    """Each run one Ray task on a running cluster (``address``: ``auto``,
    ``host:port`` or ``ray://host:10001``); it never starts a cluster of its own.

    CPUs per task (:func:`~kite_control.experiments.study.run_cpus`): 1 for a nominal
    design, 2 for a multi-stage one. Not ``expected_cost`` (8x for 8 scenarios): the
    solve is single-threaded (IPOPT with MUMPS), so more CPUs would idle; the second
    one keeps a run of up to an hour from sharing its core with another run's solver
    while its own plant, monitor and recorder work. Capped at the largest node's CPUs,
    so that every task can be placed.
    A task lost with its worker is retried once (``max_retries=1``); a kite-run that
    fails is a result, not an exception, so it is not retried."""

    address: str = 'auto'
    name: str = 'ray'
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _refs: set = field(default_factory=set)
    _stopping: bool = False
    _ray: object = None
    _remote: object = None
    _attempts: object = None
    _cap: int = 1

    def slots(self, runs: int) -> int:
        return max(1, runs)

    def prepare(self) -> None:
        """Connect once, in the main thread, when a run is left to do (a resumed
        study needs no cluster)."""
        with self._lock:
            if self._ray is None:
                self._connect()

    def _connect(self) -> None:
        ray = _import_ray(self.address)
        if not ray.is_initialized():
            ray.init(**_connect_options(self.address))
            # ray.init puts its own SIGTERM handler in (an abort, which would leave the
            # tasks running): back to the study's, a KeyboardInterrupt that cancels them.
            if threading.current_thread() is threading.main_thread():
                stop_signals_as_interrupt()
        cpus = [n['Resources'].get('CPU', 0) for n in ray.nodes() if n.get('Alive')]
        self._cap = max(1, int(max(cpus, default=1)))
        self._remote = ray.remote(max_retries=1, retry_exceptions=False)(ray_run_task)
        self._attempts = ray.remote(num_cpus=0)(Attempts).remote()
        self._ray = ray

    def launch(self, task: RunTask) -> RunResult:
        with self._lock:
            if self._stopping:
                return RunResult(stopped=True, error='the study was stopped')
            if self._ray is None:
                self._connect()
            ref = self._remote.options(num_cpus=min(task.cpus, self._cap),
                                       name=f'kite-run {task.run_id}').remote(
                                           task, self._attempts)
            self._refs.add(ref)
        try:
            result = self._get(ref)
        finally:
            with self._lock:
                self._refs.discard(ref)
        result.retries = self._retries(task.run_id)
        return result

    def _get(self, ref) -> RunResult:
        from ray.exceptions import RayError, TaskCancelledError
        try:
            return self._ray.get(ref)
        except TaskCancelledError:
            return RunResult(stopped=True, error='the study was stopped (task cancelled)')
        except RayError as err:
            text = str(err).strip().splitlines()
            return RunResult(error=f'{type(err).__name__}: {text[0] if text else ""}'[:500])

    def _retries(self, run_id: str) -> int:
        try:
            return max(0, len(self._ray.get(self._attempts.attempts.remote(run_id),
                                            timeout=30)) - 1)
        except Exception:
            return 0

    def stop(self) -> int:
        """Cancel every outstanding task: a running one gets a KeyboardInterrupt and
        stops its kite-run (which stops its nodes); a queued one never starts."""
        with self._lock:
            self._stopping = True
            refs = list(self._refs)
        for ref in refs:
            try:
                self._ray.cancel(ref)
            except Exception:
                pass
        return len(refs)

    def describe(self) -> dict:
        info: dict = {'engine': self.name, 'address': self.address}
        if self._ray is not None:
            try:
                info['nodes'] = sorted(n['NodeManagerAddress'] for n in self._ray.nodes()
                                       if n.get('Alive'))
            except Exception:
                pass
        return info


def make_engine(name: str, jobs: int = 1, address: str | None = None) -> Engine:
    """The engine a ``kite-study --engine`` names."""
    if name == 'ray':
        return RayEngine(address=address or os.environ.get('RAY_ADDRESS') or 'auto')
    return LocalEngine(jobs)

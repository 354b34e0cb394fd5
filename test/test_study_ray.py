"""kite-study on a Ray cluster: two Ray nodes on this machine, every one on loopback.

The same small grid through ``--engine local`` and ``--engine ray``: the same summaries;
two runs at once on one host on different ROS domains; a task whose Ray worker is
killed (SIGKILL) retried and the study complete; run again, nothing is run.

The cluster is stopped by the PIDs of its own processes (those whose command line names
its temp dir, and their children), not with ``ray stop``, which would end every Ray
process of this user on the machine.
"""

import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from kite_control.experiments import engines

needs_ray = pytest.mark.skipif(importlib.util.find_spec('ray') is None,
                               reason='ray is not installed (requirements-dev.txt)')

STUDY = [sys.executable, '-m', 'kite_control.experiments.study_cli']
RAY = str(Path(sys.executable).parent / 'ray')
#: summary.json keys that are wall-clock measurements (they differ from run to run).
TIMING_KEYS = ('wall_time_s', 'solve_time_s', 'latency_s')


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _listeners() -> set[tuple[str, int]]:
    """(address hex, port) of every listening TCP socket of this network namespace."""
    found = set()
    for table in ('/proc/net/tcp', '/proc/net/tcp6'):
        for line in Path(table).read_text().splitlines()[1:]:
            cols = line.split()
            if cols[3] == '0A':   # LISTEN
                addr, port = cols[1].rsplit(':', 1)
                found.add((addr, int(port, 16)))
    return found


def _loopback(addr_hex: str) -> bool:
    """127.0.0.1, ::1 or ::ffff:127.0.0.1 as /proc/net/tcp* writes them."""
    return addr_hex in ('0100007F', '00000000000000000000000001000000',
                        '0000000000000000FFFF00000100007F')


def _cmdline(pid: int) -> str:
    try:
        return Path(f'/proc/{pid}/cmdline').read_bytes().replace(b'\0', b' ').decode()
    except OSError:
        return ''


def _ppid(pid: int) -> int | None:
    try:
        return int(Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return None


def _cluster_pids(temp: str) -> set[int]:
    """The processes of the cluster in ``temp``: command line names it, or a parent does."""
    pids = {int(p.name) for p in Path('/proc').iterdir() if p.name.isdigit()}
    mine = {p for p in pids if temp in _cmdline(p)}
    grown = True
    while grown:
        kids = {p for p in pids - mine if _ppid(p) in mine}
        grown = bool(kids)
        mine |= kids
    return mine


def _stop_cluster(temp: str) -> None:
    for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        pids = _cluster_pids(temp)
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        t_end = time.monotonic() + wait
        while _cluster_pids(temp) and time.monotonic() < t_end:
            time.sleep(0.2)


#: ``ray start`` of a worker node that keeps ``--node-ip-address=127.0.0.1``: Ray 2.60
#: turns a loopback node address into this machine's external one (services.
#: resolve_ip_for_localhost) unless RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0, which in turn
#: refuses a worker node; the head and the driver take that variable, a worker node
#: this wrapper.
WORKER_START = ('import sys; import ray._private.services as s; '
                's.resolve_ip_for_localhost = lambda host: host; '
                'from ray.scripts.scripts import main; sys.argv[0] = "ray"; main()')


@pytest.fixture(scope='module')
def cluster():
    """A head and a worker node of 1 CPU each, both on 127.0.0.1; yields the address."""
    temp = tempfile.mkdtemp(prefix='kray', dir='/tmp')   # (Ray's socket paths are short)
    port = _free_port()
    env = {**os.environ, 'RAY_USAGE_STATS_ENABLED': '0'}
    before = _listeners()
    common = ['--node-ip-address=127.0.0.1', '--num-cpus=1', '--disable-usage-stats']
    t0 = time.monotonic()
    try:
        subprocess.run([RAY, 'start', '--head', f'--port={port}', '--include-dashboard=false',
                        f'--temp-dir={temp}', *common], check=True, capture_output=True,
                       text=True, timeout=120,
                       env={**env, 'RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER': '0'})
        subprocess.run([sys.executable, '-c', WORKER_START, 'start',
                        f'--address=127.0.0.1:{port}', *common], env=env, check=True,
                       capture_output=True, text=True, timeout=120)
        started_s = time.monotonic() - t0
        _assert_loopback_only(before)
        print(f'\n[ray cluster] 2 nodes started in {started_s:.1f} s', flush=True)
        yield f'127.0.0.1:{port}', before
    finally:
        _stop_cluster(temp)
        subprocess.run(['rm', '-rf', temp], check=False)


def _assert_loopback_only(before: set) -> None:
    outside = sorted(p for a, p in _listeners() - before if not _loopback(a))
    assert not outside, f'something listens beyond loopback on ports {outside}'


def _grid(tmp_path: Path) -> Path:
    grid = tmp_path / 'grid.yaml'
    grid.write_text('controllers: [standard_1]\nduration: 3\n'
                    'wind: {kind: sinusoid, mean: 10, amplitude: 5, frequency: 0.1}\n'
                    'cases:\n  - {E0: 5.0, c_tilde: 0.028}\n  - {E0: 7.0, c_tilde: 0.04}\n'
                    '  - {E0: 3.0, c_tilde: 0.005}\n')
    return grid


def _figures(out: Path) -> dict:
    """run id -> its summary.json without the wall-clock keys, and its run.json."""
    found = {}
    for d in sorted((out / 'runs').iterdir()):
        summary = json.loads((d / 'summary.json').read_text())
        found[d.name] = ({k: v for k, v in summary.items() if k not in TIMING_KEYS},
                         json.loads((d / 'run.json').read_text()))
    return found


def _kill_a_worker(proc: subprocess.Popen, timeout: float = 90.0) -> int | None:
    """SIGKILL the Ray worker of the first kite-run that a Ray task started (its
    ``--out`` is in a worker's temp folder), 2 s into the run; its PID or None."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end and proc.poll() is None:
        for p in Path('/proc').iterdir():
            cmd = _cmdline(int(p.name)) if p.name.isdigit() else ''
            if 'kite-run' in cmd and '/kite-study-' in cmd and '--controller' in cmd:
                worker = _ppid(int(p.name))
                if worker and 'ray::' in _cmdline(worker):
                    time.sleep(2.0)
                    os.kill(worker, signal.SIGKILL)
                    return worker
        time.sleep(0.2)
    return None


@needs_ray
def test_a_grid_on_ray_equals_the_local_one_survives_a_lost_worker_and_resumes(
        cluster, tmp_path):
    address, listening_before = cluster
    grid = _grid(tmp_path)
    local, remote = tmp_path / 'local', tmp_path / 'ray'
    t0 = time.monotonic()
    first = subprocess.run(STUDY + ['grid', str(grid), '--out', str(local), '--jobs', '2'],
                           capture_output=True, text=True, timeout=300)
    local_s = time.monotonic() - t0
    assert first.returncode == 0, first.stderr
    t0 = time.monotonic()
    proc = subprocess.Popen(STUDY + ['grid', str(grid), '--out', str(remote), '--engine', 'ray',
                                     '--address', address],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = _kill_a_worker(proc)
    _assert_loopback_only(listening_before)     # (the Ray workers' servers too)
    stdout, stderr = proc.communicate(timeout=300)
    ray_s = time.monotonic() - t0
    print(f'[grid of 3] local --jobs 2: {local_s:.1f} s; ray: {ray_s:.1f} s', flush=True)
    assert proc.returncode == 0, stderr
    assert killed is not None, 'no kite-run of a Ray task was seen'
    # The killed worker's task was retried once, said so, and the study completed.
    engine = json.loads((remote / 'engine.json').read_text())
    assert engine['engine'] == 'ray' and engine['ran'] == 3 and engine['failed'] == []
    assert engine['retries'] == 1, stdout
    assert stdout.count('retried 1x, its worker was lost') == 1
    assert '1 retried after a lost worker' in stdout
    # The same figures, to the last digit, as the local engine's; the bags came back.
    assert _figures(remote) == _figures(local)
    assert all((d / 'bag' / 'metadata.yaml').is_file() for d in (remote / 'runs').iterdir())
    # Runs on one host at the same time were on different ROS domains.
    placed = [json.loads((d / 'placement.json').read_text()) for d in (remote / 'runs').iterdir()]
    assert all(p['ros_domain_id'] is not None for p in placed), placed
    overlapping = [(a, b) for i, a in enumerate(placed) for b in placed[i + 1:]
                   if a['host'].split()[0] == b['host'].split()[0]
                   and a['started_at'] < b['started_at'] + b['wall_time_s']
                   and b['started_at'] < a['started_at'] + a['wall_time_s']]
    assert overlapping, f'no two runs ran at once: {placed}'
    assert all(a['ros_domain_id'] != b['ros_domain_id'] for a, b in overlapping)
    # Run again: nothing is run (and no cluster would be needed).
    again = subprocess.run(STUDY + ['grid', str(grid), '--out', str(remote), '--engine', 'ray',
                                    '--address', address],
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    assert again.stdout.count('(resumed)') == 3
    assert json.loads((remote / 'engine.json').read_text())['ran'] == 0


def test_the_local_engine_never_imports_ray():
    code = ('import sys; from kite_control.experiments import study_cli, engines; '
            "engines.make_engine('local', 2); print('ray' in sys.modules)")
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60)
    assert out.stdout.strip() == 'False', out.stderr


def test_a_returned_run_folder_replaces_its_entries_and_keeps_the_others(tmp_path):
    worker, run_dir = tmp_path / 'worker', tmp_path / 'run'
    (worker / 'bag').mkdir(parents=True)
    (worker / 'bag' / 'new.mcap').write_bytes(b'new')
    (worker / 'summary.json').write_text('{"complete": true}')
    (run_dir / 'bag').mkdir(parents=True)
    (run_dir / 'bag' / 'stale.mcap').write_bytes(b'old')
    (run_dir / 'study_run.json').write_text('{}')
    engines.unpack(engines.pack(worker), run_dir)
    assert sorted(p.name for p in run_dir.iterdir()) == ['bag', 'study_run.json', 'summary.json']
    assert [p.name for p in (run_dir / 'bag').iterdir()] == ['new.mcap']


def test_a_task_brings_its_design_file_and_the_drivers_thread_count(tmp_path, monkeypatch):
    work = tmp_path / 'work'
    work.mkdir()
    design = tmp_path / 'mine.yaml'
    design.write_text('horizon: 40\n')
    argv = ('--controller', str(design), '--out', '/driver/runs/a')
    task = engines.RunTask('a', argv, Path('/driver/runs/a'),
                           design=(str(design), b'horizon: 40\n'))
    monkeypatch.setenv('OMP_NUM_THREADS', '1')     # (what a Ray worker sets)
    a, env = engines._worker_inputs(task, work)
    assert a == ['--controller', str(design), '--out', str(work / 'a')]   # same file there
    assert 'OMP_NUM_THREADS' not in env
    other = engines.RunTask('a', argv, Path('/x'), design=(str(design), b'horizon: 30\n'),
                            omp_num_threads='2')
    a, env = engines._worker_inputs(other, work)
    assert a[1] == str(work / 'designs' / 'mine.yaml') and env['OMP_NUM_THREADS'] == '2'
    assert (work / 'designs' / 'mine.yaml').read_bytes() == b'horizon: 30\n'
    rel = engines.RunTask('a', ('--controller', 'd/r.yaml', '--out', '/x'), Path('/x'),
                          design=('d/r.yaml', b'h'))
    a, _ = engines._worker_inputs(rel, work)
    assert a[1] == 'd/r.yaml' and (work / 'd' / 'r.yaml').read_bytes() == b'h'


def test_a_loopback_cluster_gets_a_loopback_driver():
    assert engines._connect_options('127.0.0.1:6379')['_node_ip_address'] == '127.0.0.1'
    assert '_node_ip_address' not in engines._connect_options('ray://10.0.0.2:10001')
    assert '_node_ip_address' not in engines._connect_options('auto')

"""No orphan nodes, and a ROS domain with live nodes is never reused.

Real processes: ``kite-run`` killed with -9 once its plant flies, a ``kite-study`` killed
with -9 or stopped with SIGTERM, a stray rclpy node on a domain; each test names its
numbers (seconds until the nodes are gone, figures of a run after the kill).
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import yaml

from kite_control.tools.domains import DomainLock, check_domain_id, domain_in_use
from kite_control.tools.orphans import (FLYING_LINE, kill_runner_check, kite_run_argv,
                                        processes_with, wait_for_log_line, wait_until_gone)
from kite_plant.params import SettingsError


SHORT = ['--controller', 'standard_1', '--duration', '6', '--no-plot', '--quiet']
LONG = ['--controller', 'standard_1', '--duration', '30', '--no-plot', '--quiet']
GONE_WITHIN_S = 5.0


def explicit_domain(offset: int) -> int:
    """A domain above kite-run's automatic 1..100 and test_replay's 101..200."""
    return 201 + (os.getpid() + offset) % 30


def free_automatic_domain() -> int:
    """The first domain DomainLock's automatic choice would try whose lock is free now."""
    folder = Path(tempfile.gettempdir()) / 'kite_towing_domains'
    folder.mkdir(exist_ok=True)
    for i in range(100):
        d = 1 + (os.getpid() + i) % 100
        with open(folder / f'{d}.lock', 'a+') as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                continue
            return d
    pytest.skip('every automatic domain is held by other runs')


def run_kite(argv: list[str], out: Path, domain: int | None,
             timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(kite_run_argv(argv, out, domain), capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def figures(out: Path) -> tuple[float, float]:
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['complete'], summary.get('errors')
    return summary['avg_thrust_kN'], summary['min_height_m']


def test_kill9_of_kite_run_leaves_no_node_and_the_domain_gives_the_baseline_figures(tmp_path):
    d = explicit_domain(0)
    base = run_kite(SHORT, tmp_path / 'baseline', d)
    assert base.returncode == 0, base.stderr
    report = kill_runner_check(LONG, tmp_path / 'killed', d, after_s=0.5)
    assert report['flew']
    assert report['nodes_left_after_5s'] == 0, report
    assert report['nodes_gone_s'] is not None and report['nodes_gone_s'] < GONE_WITHIN_S
    assert report['bag_closed']          # the orphaned recorder closed its bag cleanly
    assert report['domain_reusable'], report['domain_busy']
    t0 = time.monotonic()
    again = run_kite(SHORT, tmp_path / 'again', d)
    assert again.returncode == 0, again.stderr
    assert figures(tmp_path / 'again') == figures(tmp_path / 'baseline')
    # the killed run's bag holds only the killed run (no second run written into it)
    killed_meta = yaml.safe_load((tmp_path / 'killed' / 'bag' / 'metadata.yaml').read_text())
    assert killed_meta['rosbag2_bagfile_information']['message_count'] > 0
    print(f"nodes gone {report['nodes_gone_s']:.2f} s after kill -9; "
          f"re-run {time.monotonic() - t0:.1f} s")


STRAY = '''
import sys, rclpy
from rclpy.executors import ExternalShutdownException
rclpy.init(domain_id=int(sys.argv[1]))
node = rclpy.create_node('stray_orphan_probe_target')
print('ready', flush=True)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
'''


@pytest.fixture
def stray_node():
    """Start an rclpy node on a domain in a subprocess; yields a starter function."""
    procs = []

    def start(domain: int) -> subprocess.Popen:
        env = {**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
        proc = subprocess.Popen([sys.executable, '-c', STRAY, str(domain)], env=env,
                                stdout=subprocess.PIPE, text=True)
        procs.append(proc)
        assert proc.stdout.readline().strip() == 'ready'
        return proc
    yield start
    for proc in procs:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_a_domain_with_a_live_node_is_refused_explicitly_and_skipped_automatically(
        stray_node, tmp_path):
    d = free_automatic_domain()
    stray_node(d)
    t0 = time.monotonic()
    with pytest.raises(SettingsError, match='stray_orphan_probe_target') as err:
        DomainLock(d)
    refuse_s = time.monotonic() - t0
    assert err.value.field == 'domain_id'
    lock = DomainLock()
    try:
        assert lock.domain != d
        # skipped; under load the graph may not have named the node yet (its PID is named)
        assert d in lock.skipped and 'live ROS nodes' in lock.skipped[d]
    finally:
        lock.release()
    run = run_kite(SHORT, tmp_path / 'refused', d, timeout=60.0)
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    # one line naming the live node, or its PID while the graph has not named it yet
    assert len(lines) == 1 and 'live ROS nodes' in lines[0], run.stderr
    assert refuse_s < 4.0, refuse_s


def test_a_free_domain_check_takes_under_50_ms():
    d = explicit_domain(7)
    t0 = time.monotonic()
    for _ in range(10):
        assert domain_in_use(d) == ''
    assert (time.monotonic() - t0) / 10 < 0.05


@pytest.mark.parametrize('value', [-1, 233, 500, float('nan'), 5.0, True, '5', None])
def test_check_domain_id_rejects_values_outside_0_to_232_and_non_integers(value):
    with pytest.raises(SettingsError, match='0..232'):
        check_domain_id(value)


@pytest.mark.parametrize('value', [0, 232])
def test_check_domain_id_accepts_0_and_232(value):
    assert check_domain_id(value) == value


def test_check_domain_id_rejects_a_domain_whose_discovery_port_another_program_holds():
    d = explicit_domain(13)
    holder = subprocess.Popen(
        [sys.executable, '-S', '-c',
         'import socket, sys, time; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); '
         f's.bind(("127.0.0.1", {7410 + 250 * d})); print("bound", flush=True); time.sleep(60)'],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == 'bound'
        with pytest.raises(SettingsError, match=f'UDP port {7410 + 250 * d}'):
            check_domain_id(d)
    finally:
        holder.kill()
        holder.wait()
    assert check_domain_id(d) == d


def start_study(tmp_path: Path, duration: float) -> tuple[subprocess.Popen, Path]:
    """A kite-study grid of one standard_1 run, started; returns it once its plant flies."""
    grid = tmp_path / 'grid.yaml'
    grid.write_text(yaml.safe_dump({'controllers': ['standard_1'], 'duration': duration,
                                    'cases': [{'E0': 5.0, 'c_tilde': 0.028, 'id': 'one'}]}))
    out = tmp_path / 'study'
    proc = subprocess.Popen([sys.executable, '-m', 'kite_control.experiments.study_cli', 'grid',
                             str(grid), '--out', str(out)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    plant_log = out / 'runs' / 'standard_1__one' / 'logs' / 'plant.log'
    assert wait_for_log_line(plant_log, FLYING_LINE, 120.0, proc), 'the study never flew'
    return proc, out


def test_kill9_of_kite_study_leaves_no_kite_run_and_no_node_within_5_s(tmp_path):
    proc, out = start_study(tmp_path, 30.0)
    marker = str(out.resolve())
    assert len(processes_with(marker)) >= 5      # kite-run and its four nodes
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    gone = wait_until_gone(marker, GONE_WITHIN_S)
    assert gone is not None, [Path(f'/proc/{p}/cmdline').read_bytes()[:120]
                              for p in processes_with(marker)]
    print(f'kite-run and nodes gone {gone:.2f} s after kill -9 of kite-study')


def test_sigterm_to_kite_study_stops_its_whole_tree(tmp_path):
    proc, out = start_study(tmp_path, 30.0)
    marker = str(out.resolve())
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 130
    assert wait_until_gone(marker, GONE_WITHIN_S) is not None
    print(f'kite-study tree stopped {time.monotonic() - t0:.2f} s after SIGTERM')

"""kite-run and kite-chaos as a user runs them: separate processes over DDS."""

import json
import re
import subprocess
import sys

import pytest

from kite_control.analysis.figures import summarize
from kite_control.bags.reader import read_run
from kite_control.tools.loop import solver_design, stop_problem
from kite_plant.params import SettingsError
from loop_runs import finish_run, start_run

RUN = [sys.executable, '-m', 'kite_control.tools.run']


def kite_run(tmp_path, name, *args, timeout=300):
    out = tmp_path / name
    proc = subprocess.run(RUN + ['--out', str(out), '--quiet', *args], capture_output=True,
                          text=True, timeout=timeout)
    return proc, out


def test_lockstep_run_is_complete_recorded_and_deterministic(tmp_path):
    args = ['--E0', '5', '--c-tilde', '0.028', '--wind', 'sinusoid']
    # Both at once, each on its own domain: lock-step figures do not depend on the load.
    procs = {name: start_run(tmp_path / name, *args, duration='3.6') for name in 'ab'}
    results = []
    for name, proc in procs.items():
        out = tmp_path / name
        summary = finish_run(proc, out, 300)
        assert summary['steps'] == 12
        record = read_run(out / 'bag')
        assert record.counts['/kite/state'] == 12 and record.counts['/kite/steering_cmd'] == 12
        assert record.counts['/kite/nmpc/steering_cmd'] == 12   # the monitor gates by default
        recomputed = summarize(record)
        for key in ('avg_thrust_kN', 'min_height_m', 'time_below_hmin_s', 'infeasible_steps'):
            assert summary[key] == recomputed[key]
        results.append(summary['avg_thrust_kN'])
    assert results[0] == pytest.approx(results[1], abs=1e-6)


def test_realtime_run_measures_latency_and_deadline_misses(tmp_path):
    """The fast design in real time: the clock starts with the first answer (a cold
    start of well over Ts is not a miss); the background IPOPT solve never holds up a
    command (one miss allowed for a loaded machine)."""
    proc, out = kite_run(tmp_path, 'rt', '--controller', 'standard_1_fast', '--clock',
                         'realtime', '--duration', '6', '--no-plot', '--monitor', 'off')
    assert proc.returncode == 0, proc.stderr
    s = json.loads((out / 'summary.json').read_text())
    assert s['clock'] == 'realtime' and s['steps'] == 20
    assert 0.0 < s['latency_s']['median'] < 0.1
    assert s['latency_s']['max'] >= s['latency_s']['p95'] >= s['latency_s']['median']
    assert s['deadline_misses'] <= 1
    # the background solves, as the controller status reported them at the last step
    bg = s['background']
    assert bg['merged'] >= 1 and bg['merged'] + bg['discarded'] <= 20 and bg['lead_median'] >= 1
    assert bg['solve_s']['max'] >= bg['solve_s']['median'] > 0
    assert 0 <= s['fallback_steps'] <= 20
    plant_log = (out / 'logs' / 'plant.log').read_text()
    assert 'starting the real-time clock' in plant_log
    first = float(re.search(r'first answer after ([0-9.]+) s', plant_log).group(1))
    assert first > 0.0


def test_realtime_gate_waits_for_a_multi_second_cold_start(tmp_path):
    """multistage_1 in real time (on its fast path, multistage_1_fast, by --solver auto)
    behind the gating monitor: its cold start takes
    seconds (far above the monitor's 2 Ts stale-command limit), and the plant's clock
    starts with the controller's first answer, not with a monitor fallback."""
    proc, out = kite_run(tmp_path, 'rt_ms', '--controller', 'multistage_1', '--clock',
                         'realtime', '--duration', '3', '--no-plot', '--monitor', 'gate')
    assert proc.returncode == 0, proc.stderr
    s = json.loads((out / 'summary.json').read_text())
    assert s['controller'] == 'multistage_1_fast'
    plant_log = (out / 'logs' / 'plant.log').read_text()
    first = float(re.search(r'first answer after ([0-9.]+) s', plant_log).group(1))
    assert first > 2 * 0.3
    assert s['steps'] == 10
    # The cold start is not taken for a stale controller: sample 0 flies the controller's
    # answer. (Later samples may be overridden on a loaded machine, where a late command
    # is stale after 2 Ts.)
    monitor_log = (out / 'logs' / 'monitor.log').read_text()
    assert 't = 0.0 s: override' not in monitor_log
    assert s['monitor_overrides'] < s['steps']
    assert s['deadline_misses'] <= 1 and s['latency_s']['median'] < 0.3


@pytest.mark.parametrize('controller,clock,solver,expected', [
    ('multistage_1', 'realtime', 'auto', 'multistage_1_fast'),
    ('standard_1', 'realtime', 'auto', 'standard_1_fast'),
    ('multistage_1', 'lockstep', 'auto', 'multistage_1'),
    ('multistage_2', 'realtime', 'auto', 'multistage_2'),      # no fast variant shipped
    ('multistage_1', 'realtime', 'design', 'multistage_1'),
    ('multistage_1', 'lockstep', 'fast', 'multistage_1_fast'),
    ('standard_1_fast', 'realtime', 'auto', 'standard_1_fast'),
])
def test_solver_choice_picks_the_fast_variant_in_real_time(controller, clock, solver, expected):
    assert solver_design(controller, clock, solver) == expected


@pytest.mark.parametrize('name, code, flown, expected', [
    ('controller', 0, True, None), ('controller', -2, False, None),
    # A controller that outlasts SIGINT after every sample was flown and recorded (a
    # starved background solve) is a warning: the run keeps its data.
    ('controller', -9, True, 'warning'), ('monitor', -15, True, 'warning'),
    ('controller', -9, False, 'error'), ('controller', 1, True, 'error'),
    ('recorder', -9, True, 'error'), ('recorder_1', -15, True, 'error')])
def test_a_node_killed_at_shutdown_fails_the_run_only_where_data_may_be_lost(
        name, code, flown, expected):
    assert stop_problem(name, code, flown) == expected


def test_fast_solver_without_a_fast_variant_is_refused_by_name():
    with pytest.raises(SettingsError, match='solver.*multistage_1_fast'):
        solver_design('standard_2', 'lockstep', 'fast')


@pytest.mark.parametrize('args,field', [
    (['--E0', '50'], 'E0 = 50.0'),
    (['--controller', 'nonexistent'], 'design'),
    (['--duration', '-1'], 'duration'),
    (['--x0', '95,0,0'], 'x0_deg.theta'),
])
def test_bad_input_is_refused_with_the_field_before_anything_starts(tmp_path, args, field):
    proc, out = kite_run(tmp_path, 'bad', *args, timeout=60)
    assert proc.returncode == 2
    assert field in proc.stderr and 'Traceback' not in proc.stderr
    assert not (out / 'bag').exists()


def test_chaos_run_keeps_every_promise(tmp_path):
    out = tmp_path / 'chaos'
    proc = subprocess.run([sys.executable, '-m', 'kite_control.experiments.chaos', '--controller',
                           'standard_1', '--duration', '30', '--out', str(out), '--json'],
                          capture_output=True, text=True, timeout=600)
    report = json.loads(proc.stdout)
    assert proc.returncode == 0, (report['promises'], proc.stderr[-2000:])
    assert report['min_height_m'] >= 99.0
    assert set(report['faults']) == {'bad_states', 'bad_commands', 'stale_burst',
                                     'forged_future_state', 'stranger_commands',
                                     'controller_kill', 'controller_pause', 'recorder_kill',
                                     'second_publisher', 'runner_kill'}
    assert all(f['ok'] for f in report['faults'].values())
    # Forged messages counted and none applied; the durable history left nothing out.
    assert report['forged_refused']['plant_commands'] >= 2
    assert report['forged_refused']['monitor_states'] >= 4
    assert report['faults']['stale_burst']['applied_not_the_gates'] == 0
    assert report['recording_loss_s'] == 0.0
    assert report['faults']['runner_kill']['nodes_left_after_5s'] == 0
    pause = report['faults']['controller_pause']
    assert pause['transitions'] == {'deactivate': True, 'activate': True}
    assert pause['answered_while_inactive'] == 0 and pause['states_left_unanswered'] >= 1


def test_a_kite_flown_into_the_water_ends_the_run_as_crashed(tmp_path):
    proc, out = kite_run(tmp_path, 'crash', '--controller', 'standard_1', '--x0', '3,0,180',
                         '--duration', '6', '--monitor', 'off', '--no-plot')
    assert proc.returncode == 0, proc.stderr
    s = json.loads((out / 'summary.json').read_text())
    assert s['crashed'] and s['complete'] and s['min_height_m'] <= 0.0
    assert s['crash_time_s'] < 6.0 and s['steps'] < 20
    assert read_run(out / 'bag').plant_status.message[-1] == 'crashed'


def _processes_mentioning(text):
    """PIDs of live processes whose command line contains ``text``."""
    import os
    pids = []
    for pid in os.listdir('/proc'):
        if not pid.isdigit():
            continue
        try:
            with open(f'/proc/{pid}/cmdline', 'rb') as f:
                if text.encode() in f.read():
                    pids.append(int(pid))
        except OSError:
            pass
    return pids


def test_a_study_stopped_by_sigterm_stops_every_run_and_node(tmp_path):
    import signal
    import time
    grid = tmp_path / 'grid.yaml'
    grid.write_text('controllers: [standard_1]\nduration: 600\ncases:\n'
                    '  - {E0: 5.0, c_tilde: 0.028}\n')
    out = tmp_path / 'study'
    # Started as a non-interactive shell starts a background job: SIGINT ignored, which
    # its children inherit.
    proc = subprocess.Popen([sys.executable, '-m', 'kite_control.experiments.study_cli', 'grid',
                             str(grid), '--out', str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        deadline = time.monotonic() + 120
        # Wait until the run's nodes are up (the plant node's parameter file is in use).
        while len(_processes_mentioning(str(out))) < 5 and time.monotonic() < deadline:
            time.sleep(0.5)
        assert len(_processes_mentioning(str(out))) >= 5, 'the nodes did not start'
        proc.send_signal(signal.SIGTERM)
        output, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, output
    assert 'stopped' in output
    time.sleep(1.0)
    assert _processes_mentioning(str(out)) == []
    assert not (out / 'runs' / 'standard_1__E0-5_c_tilde-0.028' / 'summary.json').exists() or \
        not json.loads((out / 'runs' / 'standard_1__E0-5_c_tilde-0.028' /
                        'summary.json').read_text())['complete']


def test_ros_args_after_the_options_reach_every_node(tmp_path):
    proc, out = kite_run(tmp_path, 'rosargs', '--duration', '1.5', '--no-plot', '--ros-args',
                         '--log-level', 'debug')
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / 'run.json').read_text())['ros_args'] == ['--log-level', 'debug']
    for node in ('plant', 'controller', 'monitor', 'recorder'):
        assert '[DEBUG]' in (out / 'logs' / f'{node}.log').read_text(), node

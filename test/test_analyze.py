"""kite-analyze: the run's figures from its bag alone (against a real kite-run), topic
counts and rates, gaps and lost messages, solver statistics, CSV export and plots."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kite_control.analysis.figures import bag_figures, summarize
from kite_control.analysis.plots import SERIES, plot_runs
from kite_control.bags.info import gap_report, solver_stats
from kite_control.bags.reader import RunRecord, read_run
from kite_control.bags.writer import BagWriter
from kite_control.solvers.nmpc import softened_status
from kite_control.tools.analyze_cli import analyze, main
from kite_plant import topics as T
from kite_plant.ros import messages as m
from test_recording import run_messages, to_cdr, write_run

REPO = Path(__file__).resolve().parents[1]
MONITOR_STATUS = '/kite/monitor/status'
#: summary.json keys that describe the run's configuration or processes, not the bag.
NOT_IN_THE_BAG = {'controller', 'true', 'clock', 'wall_time_s', 'monitor', 'auth',
                  'compute_slowdown', 'complete',
                  'errors'}


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = 0
    try:
        main(list(argv))
    except SystemExit as exit_info:
        code = exit_info.code
    out, err = capsys.readouterr()
    return code, out, err


def assert_same(a, b, path=''):
    """Equal structures, numbers to 1e-9 relative."""
    if isinstance(b, dict):
        assert isinstance(a, dict) and set(a) == set(b), (path, a, b)
        for k in b:
            assert_same(a[k], b[k], f'{path}.{k}')
    elif isinstance(b, float) and not isinstance(b, bool):
        assert isinstance(a, (int, float)) and a == pytest.approx(b, rel=1e-9, abs=0), (path, a, b)
    else:
        assert a == b, (path, a, b)


# ----------------------------------------------------------------------------- kite-run

@pytest.fixture(scope='module')
def kite_run(tmp_path_factory):
    """One real closed loop of 10 samples (kite-run: recorder, controller, plant as
    processes)."""
    out = tmp_path_factory.mktemp('kite_run') / 'run'
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, '-m', 'kite_control.tools.run', '--controller',
                           'standard_1', '--duration', '3', '--out', str(out), '--no-plot',
                           '--quiet'],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_kite_analyze_reproduces_every_figure_of_the_summary_of_a_kite_run(kite_run, capsys):
    summary = json.loads((kite_run / 'summary.json').read_text())
    code, out, err = run_cli(capsys, str(kite_run / 'bag'), '--json', '--quiet')
    assert code == 0, err
    (run,) = json.loads(out)['runs']
    figures = {k: v for k, v in summary.items() if k not in NOT_IN_THE_BAG}
    assert set(figures) <= set(run['summary']), 'summary.json has figures kite-analyze lacks'
    assert figures['steps'] == 10
    for key, value in figures.items():
        assert_same(run['summary'][key], value, key)
    assert run['gaps']['total_missing'] == 0 and run['solver']['solves'] == 10
    assert run['label'] == kite_run.name  # the run folder's name for .../bag


def test_the_run_folder_and_the_mcap_file_name_the_same_bag(kite_run, capsys):
    results = []
    for target in (kite_run, next((kite_run / 'bag').glob('*.mcap'))):
        code, out, _ = run_cli(capsys, str(target), '--json', '--quiet')
        assert code == 0
        results.append(json.loads(out)['runs'][0])
    assert results[0]['bag'] == results[1]['bag'] == str(kite_run / 'bag')
    assert results[0]['summary'] == results[1]['summary']


def test_the_kite_run_bag_decodes_whole_without_this_package(kite_run):
    """The real recorder's bag, read by rosbags and mcap where neither this package nor
    rclpy nor the ROS message packages can be imported (see test_bag_cli)."""
    import tempfile

    from test_bag_cli import FOREIGN_READER
    env = {k: v for k, v in os.environ.items() if k != 'PYTHONPATH'}
    with tempfile.TemporaryDirectory() as cwd:
        proc = subprocess.run([sys.executable, '-c', FOREIGN_READER, str(kite_run / 'bag')],
                              cwd=cwd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    counts = json.loads((kite_run / 'summary.json').read_text())['messages']
    for reader in ('rosbags', 'mcap'):
        assert len(out[reader][T.STATE]) == counts['state'] == 10
        assert len(out[reader][T.STEERING_CMD]) == counts['command']
        assert set(T.RECORDED_TOPICS) <= set(out[reader])
    assert out['rosbags'] == out['mcap'] and out['loaded'] == []


# ----------------------------------------------------------------------------- synthetic

def write_steps(path: Path, steps: int, Ts: float = 0.3, skip=(), drop=None, status=None,
                topics=T.RECORDED_TOPICS, extra=None) -> None:
    """A synthetic run: step k at t = k Ts, except ``skip`` (no message at all);
    ``drop``: {topic: steps without that topic's message}; ``status(k)`` -> keyword
    values of the controller status of step k; ``extra(k)`` -> {topic: message}."""
    drop = drop or {}
    types = {t: T.TOPIC_TYPES.get(t, 'diagnostic_msgs/msg/DiagnosticArray') for t in topics}
    with BagWriter(path, types) as writer:
        for k in range(steps):
            if k in skip:
                continue
            msgs = run_messages(k, Ts)
            if status is not None:
                msgs[T.CONTROLLER_STATUS] = controller_status(k, Ts, **status(k))
            if extra is not None:
                msgs.update(extra(k))
            for topic, msg in msgs.items():
                if topic in types and k not in drop.get(topic, ()):
                    writer.write(topic, int(round(k * Ts * 1e9)), to_cdr(msg))


def controller_status(k: int, Ts: float, iterations: int, solve: float,
                      message: str = 'Solve_Succeeded', success: bool = True,
                      infeasible: bool = False, fallback: bool = False):
    level = 'OK' if success else ('WARN' if fallback else 'ERROR')
    return m.status_array(m.time_msg(k * Ts), 'kite_nmpc', level, message, {
        'step': k, 'u': 0.0, 'success': success, 'infeasible': infeasible,
        'fallback': fallback, 'iterations': iterations, 'solve_time_s': solve,
        'predicted_min_height_m': 100.0, 'predicted_avg_thrust_kN': 250.0})


def test_figures_of_a_synthetic_bag_are_summarize_plus_message_counts(tmp_path, capsys):
    write_steps(tmp_path / 'run', 12, drop={T.STEERING_CMD: {11}})
    record = read_run(tmp_path / 'run')
    figures = bag_figures(record)
    extra = ('messages', 'crashed', 'fallback_steps', 'recording_gaps', 'recording_loss_s',
             'refused_inputs', 'heartbeat_waits')
    assert {k: v for k, v in figures.items() if k not in extra} == summarize(record)
    assert figures['refused_inputs'] == {}   # the synthetic statuses have no such keys
    assert figures['recording_loss_s'] == 0  # no run length: up to the last sample
    assert figures['recording_gaps'][T.STATE]['missing_samples'] == 0
    assert figures['messages'] == {'state': 12, 'command': 11}
    assert figures['fallback_steps'] == 0 and 'background' not in figures  # IPOPT path
    assert 'monitor_overrides' not in figures  # no monitor status recorded
    assert figures['crashed'] is False and 'crash_time_s' not in figures
    code, out, _ = run_cli(capsys, str(tmp_path / 'run'), '--json', '--quiet')
    assert code == 0 and json.loads(out)['runs'][0]['summary'] == json.loads(json.dumps(figures))


def test_a_crash_is_the_last_command_source_and_its_stamp(tmp_path):
    def crash(k):
        msg = run_messages(k)[T.PLANT_STATUS]
        if k == 5:
            msg.status[0].values[6].value = 'crashed'  # command_source
        return {T.PLANT_STATUS: msg}
    write_steps(tmp_path / 'run', 6, extra=crash)
    figures = bag_figures(read_run(tmp_path / 'run'))
    assert figures['crashed'] is True and figures['crash_time_s'] == pytest.approx(1.5)


@pytest.mark.skipif('monitor_status' not in RunRecord.__dataclass_fields__,
                    reason='read_run does not read the monitor status')
def test_monitor_overrides_count_the_status_messages_with_override_true(tmp_path):
    def monitor(k):
        return {MONITOR_STATUS: m.status_array(m.time_msg(0.3 * k), 'kite_monitor', 'OK', 'x',
                                               {'override': k % 3 == 0, 'overrides': k // 3})}
    write_steps(tmp_path / 'run', 10, topics=T.RECORDED_TOPICS + (MONITOR_STATUS,),
                extra=monitor)
    assert bag_figures(read_run(tmp_path / 'run'))['monitor_overrides'] == 4  # k = 0, 3, 6, 9


def test_topic_counts_and_rates(tmp_path):
    write_steps(tmp_path / 'run', 11, Ts=0.25, drop={T.WIND: {3, 4}})
    run, _ = analyze(tmp_path / 'run')
    topics = {t['name']: t for t in run['topics']}
    assert topics[T.STATE]['count'] == 11 and topics[T.WIND]['count'] == 9
    assert topics[T.STATE]['rate_hz'] == pytest.approx(4.0)  # 10 intervals in 2.5 s
    assert topics[T.WIND]['rate_hz'] == pytest.approx(8 / 2.5)
    assert topics[T.STATE]['first_ns'] == 0 and topics[T.STATE]['last_ns'] == 2_500_000_000
    assert run['bag_info']['message_count'] == 75
    assert run['bag_info']['duration_s'] == pytest.approx(2.5)


def test_gaps_find_missing_steps_unanswered_states_lost_messages_and_stamp_gaps(tmp_path):
    # step 7 is not recorded at all (a 0.6 s stamp gap > 1.5 Ts), step 4 has no plant
    # status or thrust, the state of step 5 got no answer
    write_steps(tmp_path / 'run', 12, skip={7},
                drop={T.PLANT_STATUS: {4}, T.THRUST: {4}, T.STEERING_CMD: {5}})
    gaps = gap_report(read_run(tmp_path / 'run'))
    assert gaps['Ts_s'] == 0.3 and gaps['samples'] == 11
    assert gaps['missing_steps'] == [4, 7] and gaps['duplicate_steps'] == []
    assert gaps['unanswered_states'] == pytest.approx([1.5])
    assert gaps['answers_without_state'] == []
    assert gaps['lost'] == {T.THRUST: 1, T.PLANT_STATUS: 1, T.STEERING_CMD: 1}
    skipped, around_4, around_5 = [1.8, 2.4], [0.9, 1.5], [1.2, 1.8]
    expected_gaps = {T.STATE: [skipped], T.POSITION: [skipped], T.WIND: [skipped],
                     T.THRUST: [around_4, skipped], T.PLANT_STATUS: [around_4, skipped],
                     T.STEERING_CMD: [around_5, skipped], T.CONTROLLER_STATUS: [skipped]}
    assert set(gaps['stamp_gaps']) == set(expected_gaps)
    for topic, spans in expected_gaps.items():
        assert np.allclose(gaps['stamp_gaps'][topic], spans), topic
    assert gaps['stamps_backwards'] == {}
    assert gaps['command_sources'] == {'controller': 10}
    assert gaps['total_missing'] == 2 + 1 + 3 + 10  # steps, unanswered, lost, gaps
    clean = gap_report(read_run(_clean(tmp_path)))
    assert clean['total_missing'] == 0 and clean['stamp_gaps'] == {} and clean['lost'] == {}


def _clean(tmp_path: Path) -> Path:
    write_run(tmp_path / 'clean', 8)
    return tmp_path / 'clean'


def test_solver_statistics_from_the_controller_status(tmp_path):
    iterations = [10, 12, 30, 11, 50, 13, 14, 15, 16, 17]
    solve = [0.10, 0.12, 0.30, 0.11, 0.50, 0.13, 0.14, 0.15, 0.16, 0.17]

    def status(k):
        if k == 2:
            return {'iterations': 30, 'solve': 0.30, 'message': 'Infeasible_Problem_Detected',
                    'success': False, 'infeasible': True, 'fallback': True}
        if k == 4:
            return {'iterations': 50, 'solve': 0.50, 'message': 'Maximum_Iterations_Exceeded',
                    'success': False, 'fallback': True}
        return {'iterations': iterations[k], 'solve': solve[k]}
    write_steps(tmp_path / 'run', 10, status=status)
    s = solver_stats(read_run(tmp_path / 'run'))
    assert s['solves'] == 10
    assert s['status'] == {'Solve_Succeeded': 8, 'Infeasible_Problem_Detected': 1,
                           'Maximum_Iterations_Exceeded': 1}
    assert s['levels'] == {'OK': 8, 'WARN': 2}
    assert (s['success'], s['infeasible'], s['failed'], s['fallbacks']) == (8, 1, 1, 2)
    assert bag_figures(read_run(tmp_path / 'run'))['fallback_steps'] == 2
    assert s['iterations']['total'] == 188 and s['iterations']['max'] == 50.0
    assert s['iterations']['median'] == 14.5 and s['iterations']['min'] == 10.0
    st = s['solve_time_s']
    assert st['median'] == pytest.approx(0.145) and st['mean'] == pytest.approx(0.188)
    assert st['p90'] == pytest.approx(0.32)   # 0.30 + 0.1 * (0.50 - 0.30), linear
    assert st['p95'] == pytest.approx(0.41) and st['p99'] == pytest.approx(0.482)
    assert (st['min'], st['max']) == (pytest.approx(0.10), pytest.approx(0.50))
    empty = solver_stats(RunRecord(path=Path('empty')))
    assert empty['solves'] == 0 and empty['solve_time_s']['median'] is None


def test_softened_steps_are_counted_under_one_status_with_their_depth(tmp_path, capsys):
    """The NMPC names how far below h_min a softened plan goes; the counts group those
    steps under one status and report the depths, not one status per figure."""
    depth = {3: 0.00823, 5: 0.0785, 6: 0.0226}

    def status(k):
        if k in depth:
            return {'iterations': 20, 'solve': 0.2, 'success': False, 'infeasible': True,
                    'fallback': True,
                    'message': softened_status('Solve_Succeeded', depth[k])}
        if k == 7:
            return {'iterations': 30, 'solve': 0.3, 'success': False, 'infeasible': True,
                    'fallback': True, 'message': 'ipopt_fallback(qp):' + softened_status(
                        'Solve_Succeeded', 0.178)}
        return {'iterations': 10, 'solve': 0.1}
    write_steps(tmp_path / 'run', 9, status=status)
    s = solver_stats(read_run(tmp_path / 'run'))
    assert s['status'] == {'Solve_Succeeded': 5, 'Solve_Succeeded; height softened': 3,
                           'ipopt_fallback(qp):Solve_Succeeded; height softened': 1}
    soft = s['height_softened_m']
    assert soft['steps'] == 4 and soft['max'] == pytest.approx(0.178)
    assert soft['min'] == pytest.approx(0.00823)
    assert soft['median'] == pytest.approx((0.0226 + 0.0785) / 2)
    assert s['infeasible'] == 4
    code, out, _ = run_cli(capsys, str(tmp_path / 'run'), '--quiet')
    assert code == 0
    assert 'height softened [m below h_min]: 4 steps, median 0.05055, max 0.178' in out
    assert solver_stats(read_run(_clean(tmp_path)))['height_softened_m']['steps'] == 0


def test_csv_export_writes_one_file_per_topic_with_the_values(tmp_path, capsys):
    write_steps(tmp_path / 'run', 5)
    code, out, _ = run_cli(capsys, str(tmp_path / 'run'), '--csv', str(tmp_path / 'csv'),
                           '--json', '--quiet')
    assert code == 0
    written = json.loads(out)['runs'][0]['csv']
    assert {Path(v['path']).name for v in written.values()} == {
        'kite_state.csv', 'kite_position.csv', 'kite_wind.csv', 'kite_thrust.csv',
        'kite_plant_status.csv', 'kite_steering_cmd.csv', 'kite_controller_status.csv'}

    def rows(name):
        with open(tmp_path / 'csv' / name, newline='') as f:
            return list(csv.DictReader(f))
    state = rows('kite_state.csv')
    assert list(state[0]) == ['log_time_ns', 'stamp_s', 'frame_id', 'position.theta',
                              'position.phi', 'position.psi']
    assert [float(r['position.theta']) for r in state] == [0.5 + 0.01 * k for k in range(5)]
    assert [int(r['log_time_ns']) for r in state] == [round(k * 0.3e9) for k in range(5)]
    thrust = rows('kite_thrust.csv')
    assert [float(r['wrench.force.x']) for r in thrust] == [1000.0 * k for k in range(5)]
    assert float(rows('kite_position.csv')[2]['point.z']) == pytest.approx(
        400 * math.sin(0.52) * math.cos(0.3 * math.sin(0.4)))
    cs = rows('kite_controller_status.csv')
    assert [r['level'] for r in cs] == ['ERROR', 'OK', 'OK', 'OK', 'OK']
    assert [float(r['solve_time_s']) for r in cs] == [0.01 * (k + 1) for k in range(5)]
    assert cs[0]['success'] == 'false' and cs[1]['message'] == 'Solve_Succeeded'
    assert [float(r['position.steering']) for r in rows('kite_steering_cmd.csv')] == [
        0.25 * k for k in range(5)]


def test_csv_export_flattens_any_other_message_type(tmp_path):
    from rosbags.typesys import Stores, get_typestore

    from kite_control.bags.to_csv import export_csv
    store = get_typestore(Stores.ROS2_JAZZY)
    Arr = store.types['std_msgs/msg/Float64MultiArray']
    Layout, Dim = store.types['std_msgs/msg/MultiArrayLayout'], store.types[
        'std_msgs/msg/MultiArrayDimension']
    with BagWriter(tmp_path / 'bag', {'/arr': Arr.__msgtype__}) as writer:
        for n in (3, 40):
            msg = Arr(layout=Layout(dim=[Dim(label='i', size=n, stride=n)], data_offset=0),
                      data=np.arange(n, dtype=np.float64))
            writer.write('/arr', n, store.serialize_cdr(msg, Arr.__msgtype__))
    written = export_csv(tmp_path / 'bag', tmp_path / 'csv')
    assert written['/arr']['rows'] == 2
    with open(written['/arr']['path'], newline='') as f:
        short, long = list(csv.DictReader(f))
    assert (short['layout.dim.0.label'], short['layout.dim.0.size']) == ('i', '3')
    assert [float(short[f'data.{i}']) for i in range(3)] == [0.0, 1.0, 2.0]
    assert json.loads(long['data']) == list(range(40)) and long['data.0'] == ''


def test_plots_show_every_series_and_overlay_several_runs(tmp_path, capsys):
    write_steps(tmp_path / 'a', 8)
    write_steps(tmp_path / 'b', 6, Ts=0.5)
    records = [read_run(tmp_path / 'a'), read_run(tmp_path / 'b')]
    both = plot_runs(records, None, ['a', 'b'])  # the figure only: the CLI below draws
    assert all(both['axes'][name].has_data() for name in SERIES)
    assert both['phi_theta'].collections  # the region under h_min
    assert len(both['phi_theta'].get_lines()) == 1 + 2 * 2  # boundary; trajectory + start
    for name in ('theta', 'phi', 'psi', 'thrust', 'wind', 'solve_time'):
        assert len(both['axes'][name].get_lines()) == 2, name
    assert len(both['axes']['height'].get_lines()) == 3  # two runs and h_min
    code, out, _ = run_cli(capsys, str(tmp_path / 'a'), str(tmp_path / 'b'), '--plots',
                           str(tmp_path / 'plots'), '--json', '--quiet')
    assert code == 0
    result = json.loads(out)
    assert Path(result['plot']) == tmp_path / 'plots' / 'comparison.png'
    assert sorted(p.name for p in (tmp_path / 'plots').iterdir()) == ['comparison.png']
    assert result['plot'] and Path(result['plot']).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    code, out, _ = run_cli(capsys, str(tmp_path / 'a'), '--plots', str(tmp_path / 'one'),
                           '--json', '--quiet')
    assert code == 0 and json.loads(out)['plot'] == str(tmp_path / 'one' / 'a.png')
    assert (tmp_path / 'one' / 'a.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_two_bags_give_a_side_by_side_table(tmp_path, capsys):
    write_steps(tmp_path / 'a', 8)
    write_steps(tmp_path / 'b', 6, skip={3})
    code, text, _ = run_cli(capsys, str(tmp_path / 'a'), str(tmp_path / 'b'), '--quiet',
                            '--csv', str(tmp_path / 'csv'))
    assert code == 0
    table = text[text.index('2 runs: '):].splitlines()
    header = next(line for line in table if line.strip().startswith('figures'))
    assert header.split() == ['figures', 'a', 'b']
    row = {line.split()[0]: line.split()[1:] for line in table if line.strip()}
    assert row['steps'] == ['8', '5']
    assert row['avg_thrust_kN'] == ['3.5', '2.4']    # mean of 1000 k N over the steps
    assert row['missing_steps'] == ['0', '1']
    assert row['/kite/state'] == ['8', '5'] and row['solves'] == ['8', '5']
    assert (tmp_path / 'csv' / 'a' / 'kite_state.csv').is_file()
    assert (tmp_path / 'csv' / 'b' / 'kite_state.csv').is_file()


def test_the_human_report_of_one_bag_names_its_sections(tmp_path, capsys):
    write_steps(tmp_path / 'run', 12, skip={7})
    code, text, err = run_cli(capsys, str(tmp_path / 'run'))
    assert code == 0 and f'reading {tmp_path / "run"}' in err  # progress on stderr
    for section in ('figures', 'topics', 'gaps and losses (Ts 0.3 s, 11 samples)',
                    'solver (11 solves)'):
        assert f'\n{section}\n' in text
    assert '  missing steps: 1: 7' in text
    assert '/kite/state 1 (first 1.8 -> 2.4 s)' in text


def test_kite_analyze_gives_one_line_errors(tmp_path, capsys):
    write_run(tmp_path / 'run', 3)
    (tmp_path / 'plain').mkdir()
    (tmp_path / 'killed').mkdir()
    (tmp_path / 'killed' / 'killed.mcap').write_bytes(b'\x89MCAP0\r\n')
    (tmp_path / 'file').write_text('x')
    cases = [((str(tmp_path / 'missing'),), 'does not exist'),
             ((str(tmp_path / 'plain'),), 'is not a rosbag2 directory (no metadata.yaml)'),
             ((str(tmp_path / 'killed'),), "run 'kite-bag recover"),
             ((str(tmp_path / 'run'), '--csv', str(tmp_path / 'file')),
              "--csv '%s' exists and is not a directory" % (tmp_path / 'file')),
             ((), 'the following arguments are required: BAG'),
             ((str(tmp_path / 'run'), '--frobnicate'), 'unrecognized arguments: --frobnicate')]
    for argv, message in cases:
        code, out, err = run_cli(capsys, *argv)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1, (argv, err)
        assert lines[0].startswith('kite-analyze: ') and message in lines[0], (argv, err)
    code, out, _ = run_cli(capsys, '--help')
    assert code == 0 and all(o in out for o in ('--json', '--csv', '--plots'))

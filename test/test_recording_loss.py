"""Nothing recorded is lost silently: the gap function over one or several bags, the
recorder's log times for history messages, and a real closed loop whose recorder is
killed and restarted (durable: the history fills the hole; volatile: the hole is
reported with its range)."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from kite_control.bags.gaps import index_ranges, recording_gaps
from kite_control.bags.info import offered_qos
from kite_control.bags.reader import (PositionSeries, RunRecord, StateSeries, StatusSeries,
                                      ThrustSeries, WindSeries, merge_runs, read_run)
from kite_plant import topics as T
from test_recording import write_run

TS = 0.3
PLANT_TOPICS = (T.STATE, T.POSITION, T.WIND, T.THRUST, T.PLANT_STATUS)


def record(ks, Ts: float = TS, crash_at: int | None = None) -> RunRecord:
    """A hand-made record with the plant's samples ``ks`` on every plant topic (a crash
    at ``crash_at``: its state, height 0, and a ``crashed`` status, no thrust)."""
    ks = np.asarray(sorted(ks), dtype=float)
    t = ks * Ts
    z = np.full(len(t), 150.0)
    sources = ['controller'] * len(t)
    thrust_t = t
    if crash_at is not None:
        t, z = np.r_[t, crash_at * Ts], np.r_[z, 0.0]
        sources.append('crashed')
        thrust_t = t[:-1]
    ones = np.ones(len(t))
    status = StatusSeries(t=t, message=np.array(sources, dtype=object),
                          level=np.zeros(len(t), dtype=int),
                          values={'Ts_s': Ts * ones, 'command_source': np.array(sources, object)})
    return RunRecord(path=Path('hand_made'), state=StateSeries(t, ones, ones, ones),
                     position=PositionSeries(t, ones, ones, z), wind=WindSeries(t, ones),
                     thrust=ThrustSeries(thrust_t, np.ones(len(thrust_t))), plant_status=status)


# ----------------------------------------------------------------------------- unit

def test_a_hole_of_16_samples_is_one_range_of_4_8_s():
    # 200 samples; 135..150 (40.5 .. 45.0 s) not recorded
    gaps = recording_gaps([record(set(range(200)) - set(range(135, 151)))], TS, 200)
    for topic in PLANT_TOPICS:
        g = gaps.topics[topic]
        assert g.expected == 200 and g.missing_samples == 16
        assert g.ranges == [(40.5, 45.0)] and g.missing_s == pytest.approx(4.8)
    assert gaps.loss_s == pytest.approx(4.8) and len(gaps.missing) == 16
    fields = gaps.summary_fields()
    assert fields['recording_loss_s'] == pytest.approx(4.8)
    assert fields['recording_gaps'][T.STATE]['ranges'] == [[40.5, 45.0]]
    assert '40.5-45 s' in gaps.describe() and '4.8 s' in gaps.describe()


def test_two_bags_whose_union_is_complete_have_no_gap_and_duplicates_count_once():
    first, second = record(range(0, 140)), record(range(120, 200))  # 20 samples in both
    gaps = recording_gaps([first, second], TS, 200)
    assert gaps.loss_s == 0 and gaps.missing == ()
    assert all(g.missing_samples == 0 for g in gaps.topics.values())
    assert gaps.describe() == 'recording gaps: none'
    alone = recording_gaps([second], TS, 200)
    assert alone.topics[T.STATE].ranges == [(0.0, 35.7)] and alone.loss_s == pytest.approx(36.0)


def test_a_tail_lost_is_seen_only_against_the_run_length_and_a_crash_ends_the_run():
    short = record(range(0, 90))
    assert recording_gaps([short], TS, 100).topics[T.STATE].ranges == [(27.0, 29.7)]
    assert recording_gaps([short], TS).loss_s == 0  # no run length: up to the last sample
    crashed = record(range(0, 30), crash_at=30)  # the kite hit the water at sample 30
    gaps = recording_gaps([crashed], TS, 100)
    assert gaps.crash_step == 30 and gaps.loss_s == 0
    assert gaps.topics[T.THRUST].expected == 30 and gaps.topics[T.STATE].expected == 31
    assert recording_gaps([], TS, 10).loss_s == pytest.approx(3.0)  # nothing recorded
    assert recording_gaps([short]).Ts_s == TS  # Ts from the plant status
    assert index_ranges([1, 2, 3, 7, 9, 10]) == [(1, 3), (7, 7), (9, 10)]


def test_merge_runs_sorts_by_stamp_and_keeps_a_message_in_both_bags_once(tmp_path):
    write_run(tmp_path / 'a', steps=12)
    write_run(tmp_path / 'b', steps=20)  # steps 0..11 again, then 12..19
    a, b = read_run(tmp_path / 'a'), read_run(tmp_path / 'b')
    merged = merge_runs([b, a])
    assert np.allclose(merged.state.t, TS * np.arange(20))
    assert np.array_equal(merged.thrust.T_F, 1000.0 * np.arange(20))
    assert list(merged.plant_status['step']) == list(range(20))
    assert merged.counts[T.STATE] == 20 and len(merged.controller_status) == 20
    assert recording_gaps([a, b], steps=20).loss_s == 0
    assert recording_gaps([a], steps=20).topics[T.STATE].ranges == [(3.6, 5.7)]


def test_a_history_message_is_logged_at_its_publication_never_after_now():
    from kite_control.nodes.recorder_node import cdr_stamp_ns, log_time_ns
    from test_recording import to_cdr
    from kite_plant.ros import messages as m
    assert cdr_stamp_ns(to_cdr(m.state_msg(40.5, [0.1, 0.2, 0.3]))) == 40_500_000_000
    live = {'source_timestamp': 1_000_000, 'received_timestamp': 2_000_000}
    late = {'source_timestamp': 1_000_000, 'received_timestamp': 3_000_000_000}
    assert log_time_ns(45_000_000_000, live, 44_700_000_000, sim_time=True) == 45_000_000_000
    assert log_time_ns(45_000_000_000, late, 40_500_000_000, sim_time=True) == 40_500_000_000
    # held until the first /clock: its stamp, if not after now (a wall-time stamp is)
    assert log_time_ns(45_000_000_000, live, 40_500_000_000, True, held=True) == 40_500_000_000
    assert log_time_ns(45_000_000_000, late, 1_797_713_725 * 10 ** 9, True) == 45_000_000_000
    assert log_time_ns(0, late, 40_500_000_000, sim_time=True) == 0
    assert log_time_ns(5_000_000_000, late, None, sim_time=False) == 1_000_000  # wall time
    assert log_time_ns(5_000_000_000, late, 99 * 10 ** 9, sim_time=True) == 5_000_000_000


def test_transient_local_offers_read_as_names_from_old_and_new_metadata():
    v8 = ('- history: 1\n  depth: 1000\n  reliability: 1\n  durability: 1\n'
          '  deadline: {sec: 0, nsec: 0}\n  lifespan: {sec: 0, nsec: 0}\n  liveliness: 1\n'
          '  liveliness_lease_duration: {sec: 0, nsec: 0}\n'
          '  avoid_ros_namespace_conventions: false')
    (q,) = offered_qos(v8)
    assert (q['durability'], q['reliability'], q['history'], q['depth']) == (
        'transient_local', 'reliable', 'keep_last', 1000)
    assert offered_qos([q]) == [q] and offered_qos(None) == []


# ----------------------------------------------------------------------------- ROS

@pytest.fixture(scope='module')
def killed_recorder_run(tmp_path_factory):
    """A lock-step closed loop (standard_1, 60 s: about 6 s of wall time in flight) whose
    recorder is SIGKILLed at t = 6 s; 2 s of wall time later a durable recorder
    (``recorder_2``) and a volatile one (``recorder_3``, ``durable: false``) start."""
    from kite_control.bags.recover import recover
    from kite_control.nodes.recorder_node import MATCHED_TEXT
    from kite_control.tools.loop import ClosedLoop, RunConfig
    out = tmp_path_factory.mktemp('loss') / 'run'
    # The controller is paused while the new recorders start (each start waits for its
    # node to be ready): the plant waits for its command meanwhile, so the flight cannot
    # end before they record. The command timeout (30 s) outlasts the pause.
    loop = ClosedLoop(RunConfig(controller='standard_1', out=out, duration=60.0, quiet=True,
                                plot=False))
    bags = {'durable': out / 'bag_durable', 'volatile': out / 'bag_volatile'}
    volatile = out / 'params' / 'recorder_3.yaml'
    volatile.write_text(yaml.safe_dump({'kite_recorder': {'ros__parameters': {
        'output': str(bags['volatile'].resolve()), 'topics': loop.recorded,
        'use_sim_time': True, 'durable': False}}}))
    state: dict = {'progress': 0, 'killed': None, 'restarted': None}
    on_line = loop._on_line

    def watch(name: str, line: str) -> None:
        if name == 'plant' and 'progress' in line:
            state['progress'] += 1
        on_line(name, line)
    loop._on_line = watch

    def tick() -> None:
        if state['killed'] is None and state['progress'] >= 1:
            loop.expected_exits.update({'recorder', 'recorder_1'})
            loop.procs['recorder'].signal(signal.SIGKILL)
            loop.procs['recorder'].wait(10.0)
            loop.procs['recorder_1'] = loop.procs.pop('recorder')
            state['killed'] = time.monotonic()
        elif state['killed'] and not state['restarted'] \
                and time.monotonic() - state['killed'] > 2.0:
            state['restarted'] = time.monotonic()
            controller = loop.procs['controller']
            controller.signal(signal.SIGSTOP)
            try:
                started = [loop.start_node('recorder_2',
                                           loop.recorder_params(bags['durable'], 'recorder_2')),
                           loop.start_node('recorder_3', volatile)]
                state['ready_s'] = time.monotonic() - state['restarted']
                # Discovery of the busy plant can outlast the rest of the flight (seen on
                # 2 loaded cores): resume once both recorders receive from every publisher
                # of the plant and the monitor.
                t_end = time.monotonic() + 20.0
                for proc in started:
                    for topic in (*PLANT_TOPICS, T.STEERING_CMD, T.MONITOR_STATUS):
                        proc.wait_for_line(f'{topic}: {MATCHED_TEXT}',
                                           max(0.0, t_end - time.monotonic()))
                state['matched_s'] = time.monotonic() - state['restarted']
                state['unmatched'] = [
                    f'{proc.name} {topic}' for proc in started
                    for topic in (*PLANT_TOPICS, T.STEERING_CMD, T.MONITOR_STATUS)
                    if not any(f'{topic}: {MATCHED_TEXT}' in line for line in proc.lines)]
                time.sleep(0.5)   # for the publishers to match them too
            finally:
                controller.signal(signal.SIGCONT)
    loop.run(tick)
    assert not loop.errors, loop.errors
    assert state['restarted'], 'the run ended before the recorders were restarted'
    assert not state['unmatched'], f"not matched within 20 s: {state['unmatched']}"
    report = recover(loop.bag)
    return loop, bags, report, state


def test_a_restarted_durable_recorder_gets_every_sample_it_missed(killed_recorder_run):
    loop, bags, report, _ = killed_recorder_run
    assert not report.intact and report.messages > 0
    first, second = read_run(loop.bag), read_run(bags['durable'])
    assert len(first.state.t) < loop.steps  # the kill lost the rest of the first bag
    gaps = recording_gaps([first, second], loop.cfg.Ts, loop.steps)
    assert {t: g.missing_samples for t, g in gaps.topics.items()} == dict.fromkeys(
        PLANT_TOPICS, 0)
    assert gaps.loss_s == 0
    merged = merge_runs([first, second])
    assert len(merged.state.t) == loop.steps == len(merged.thrust.t)
    # the history overlaps the first bag: counted once, every stamp once
    assert len(np.unique(merged.state.t)) == len(merged.state.t)
    # log times follow the stamps: history messages at their sample's simulation time
    from rosbags.highlevel import AnyReader
    with AnyReader([bags['durable']]) as reader:
        conn = [c for c in reader.connections if c.topic == T.STATE]
        logs = [t for _, t, _ in reader.messages(connections=conn)]
    assert logs == sorted(logs) and logs[0] <= 1e9 * second.state.t[0] + 1
    log = (loop.out / 'logs' / 'recorder_2.log').read_text()
    assert "from the publishers' history" in log


def test_a_recorder_without_history_leaves_a_hole_that_is_reported(killed_recorder_run):
    loop, bags, _, _ = killed_recorder_run
    from kite_control.tools.run import run_summary
    first, third = read_run(loop.bag), read_run(bags['volatile'])
    assert len(third.state.t) > 0, 'the recorder started late recorded no state'
    gaps = recording_gaps([first, third], loop.cfg.Ts, loop.steps)
    g = gaps.topics[T.STATE]
    assert g.missing_samples > 0 and len(g.ranges) == 1
    assert g.ranges[0][0] == pytest.approx(first.state.t.max() + loop.cfg.Ts)
    assert g.ranges[0][1] == pytest.approx(third.state.t.min() - loop.cfg.Ts)
    assert g.missing_s == pytest.approx(g.missing_samples * loop.cfg.Ts)
    assert gaps.loss_s >= g.missing_s and 'recording gaps' in gaps.describe()
    # kite-run's summary of the first bag alone names the tail it lacks
    summary = run_summary(loop)
    assert summary['recording_loss_s'] > 0
    assert summary['recording_gaps'][T.STATE]['ranges'][-1][1] == pytest.approx(
        (loop.steps - 1) * loop.cfg.Ts)


def test_kite_analyze_reports_the_samples_a_run_folder_bag_lacks(tmp_path, capsys):
    import json

    from kite_control.tools.analyze_cli import main
    from test_analyze import write_steps
    run = tmp_path / 'run'
    write_steps(run / 'bag', 12, skip={4, 5})  # the run had 15 samples: 12..14 lost too
    (run / 'run.json').write_text(json.dumps({'duration_s': 4.5, 'Ts_s': TS}))
    main([str(run), '--quiet'])
    text = capsys.readouterr().out
    assert 'samples not recorded: 1.5 s: /kite/state 5 (1.2-1.5 s, 3.6-4.2 s)' in text
    main([str(run), '--json', '--quiet'])
    summary = json.loads(capsys.readouterr().out)['runs'][0]['summary']
    assert summary['recording_loss_s'] == pytest.approx(1.5)
    assert summary['recording_gaps'][T.THRUST]['ranges'] == [[1.2, 1.5], [3.6, 4.2]]

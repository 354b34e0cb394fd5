"""Replay of a recording: the ROS-free schedule (rate, start offset, filters, remaps,
loop, /clock time, QoS) and kite-replay publishing into real subscribers."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, \
    QosTime

from kite_control.bags.replay import (DEFAULT_DEPTH, BagMessage, Playback, Recording,
                                      ReplayOptions, TopicInfo, adapt_qos, build_schedule,
                                      load_recording, parse_remap)
from kite_control.bags.writer import DEFAULT_QOS, BagWriter
from kite_plant import topics as T
from kite_plant.params import SettingsError
from kite_plant.ros import messages as m
from test_recording import run_messages, to_cdr

REPO = Path(__file__).resolve().parents[1]
#: Log time of the first recorded message [s] (not 0, so that bag time is visible).
T0 = 1000.0


def domain(offset: int) -> int:
    return 101 + (os.getpid() + offset) % 100  # kite-run's DomainLock holds 1..100


def write_bag(path: Path, log_times_s, topics=T.RECORDED_TOPICS, qos_source=None) -> None:
    """One step of the synthetic run (one message per topic) at each log time."""
    with BagWriter(path, {t: T.TOPIC_TYPES[t] for t in topics}, qos_source=qos_source) as w:
        for k, t in enumerate(log_times_s):
            for topic, msg in run_messages(k).items():
                if topic in topics:
                    w.write(topic, int(round((T0 + t) * 1e9)), to_cdr(msg))


def fake_recording(times_s, topics=('/a', '/b')) -> Recording:
    """A Recording of std_msgs/String-typed topics, message i on topics[i % n]."""
    msgs = tuple(BagMessage(int(round(t * 1e9)), topics[i % len(topics)], bytes([i]))
                 for i, t in enumerate(times_s))
    info = {t: TopicInfo(t, 'std_msgs/msg/String', (DEFAULT_QOS,),
                         sum(1 for x in msgs if x.topic == t)) for t in topics}
    return Recording(Path('fake'), info, msgs)


# ----------------------------------------------------------------------------- core

def test_schedule_offsets_are_log_time_differences_divided_by_rate():
    rec = fake_recording([10.0, 10.5, 10.5, 11.5, 13.0])
    s = build_schedule(rec, ReplayOptions(rate=2.0))
    assert [x.offset_s for x in s.messages] == pytest.approx([0.0, 0.25, 0.25, 0.75, 1.5])
    assert [x.raw for x in s.messages] == [bytes([i]) for i in range(5)]  # ties keep file order
    assert s.period_s == pytest.approx(1.5) and s.start_ns == 10_000_000_000
    assert s.counts() == {'/a': 3, '/b': 2}


def test_start_offset_skips_the_first_seconds_and_starts_there():
    rec = fake_recording([10.0, 10.5, 11.0, 11.5, 13.0])
    s = build_schedule(rec, ReplayOptions(start_offset=0.75))
    assert [x.log_time_ns for x in s.messages] == [11_000_000_000, 11_500_000_000,
                                                   13_000_000_000]
    assert [x.offset_s for x in s.messages] == pytest.approx([0.25, 0.75, 2.25])
    with pytest.raises(SettingsError, match=r"--start-offset = 3\.5 .*\[0, 3\]"):
        build_schedule(rec, ReplayOptions(start_offset=3.5))


def test_topic_filters_keep_the_included_and_drop_the_excluded_topics():
    rec = fake_recording([0, 1, 2, 3, 4, 5], topics=('/a', '/b', '/c'))
    only = build_schedule(rec, ReplayOptions(topics=('/a', '/c')))
    assert [x.topic for x in only.messages] == ['/a', '/c', '/a', '/c']
    assert only.messages[0].offset_s == 0.0 and only.messages[1].offset_s == 2.0  # bag time kept
    excl = build_schedule(rec, ReplayOptions(exclude_topics=('/b',)))
    assert set(excl.topics) == {'/a', '/c'} and len(excl.messages) == 4
    both = build_schedule(rec, ReplayOptions(topics=('/a', '/b'), exclude_topics=('/a',)))
    assert [x.topic for x in both.messages] == ['/b', '/b']
    with pytest.raises(SettingsError, match=r"--topics = '/nope'.*a topic of the bag"):
        build_schedule(rec, ReplayOptions(topics=('/nope',)))
    with pytest.raises(SettingsError, match='--exclude-topics'):
        build_schedule(rec, ReplayOptions(exclude_topics=('/nope',)))


def test_remap_publishes_a_recorded_topic_under_a_new_name():
    rec = fake_recording([0, 1, 2, 3])
    s = build_schedule(rec, ReplayOptions(remaps={'/a': '/x/a'}))
    assert [x.topic for x in s.messages] == ['/x/a', '/b', '/x/a', '/b']
    assert s.topics['/x/a'].sources == ('/a',) and s.topics['/x/a'].type_name == \
        'std_msgs/msg/String'
    merged = build_schedule(rec, ReplayOptions(remaps={'/a': '/b'}))  # same type: merged
    assert list(merged.topics) == ['/b'] and len(merged.messages) == 4
    assert parse_remap('/kite/state:=/replayed/state') == ('/kite/state', '/replayed/state')
    for bad in ('/a:/b', 'a:=/b', '/a:=', '/a:=/b c'):
        with pytest.raises(SettingsError, match='--remap'):
            parse_remap(bad)
    clash = Recording(Path('x'), {**rec.topics, '/c': TopicInfo('/c', 'std_msgs/msg/Int32')},
                      rec.messages)
    with pytest.raises(SettingsError, match='--remap.*std_msgs/msg/String'):
        build_schedule(clash, ReplayOptions(remaps={'/c': '/a'}))


def test_playback_gives_due_messages_once_and_loops_with_the_period():
    s = build_schedule(fake_recording([0.0, 1.0, 2.0]), ReplayOptions())
    once = Playback(s)
    assert [x.raw for x in once.pop_due(0.0)] == [b'\x00']
    assert once.pop_due(0.99) == [] and once.next_due() == 1.0
    assert [x.raw for x in once.pop_due(5.0)] == [b'\x01', b'\x02']
    assert once.finished and once.passes == 1 and once.published == {'/a': 2, '/b': 1}
    loop = Playback(s, loop=True)
    got = loop.pop_due(4.5)  # period 2 s: passes at 0, 2, 4
    assert [x.raw[0] for x in got] == [0, 1, 2, 0, 1, 2, 0]
    assert loop.passes == 2 and not loop.finished and loop.next_due() == pytest.approx(5.0)


def test_bag_time_follows_the_elapsed_wall_time_times_the_rate():
    s = build_schedule(fake_recording([100.0, 101.0, 104.0]), ReplayOptions(rate=4.0))
    p = Playback(s)
    assert p.bag_time_ns(0.0) == 100_000_000_000
    assert p.bag_time_ns(0.5) == 102_000_000_000
    assert p.bag_time_ns(9.0) == 104_000_000_000  # held at the end
    looped = Playback(s, loop=True)
    assert looped.bag_time_ns(1.25) == 101_000_000_000  # period 1 s: 0.25 s into pass 2


def test_options_refuse_bad_values_naming_the_option_and_its_range():
    cases = [({'rate': 0}, r"--rate = 0 is invalid: allowed a real number in \(0, 10000\]"),
             ({'rate': -2.0}, '--rate'), ({'rate': math.nan}, '--rate'),
             ({'rate': 1e5}, '--rate'),
             ({'start_offset': -1.0}, r"--start-offset = -1.0 .*\[0, "),
             ({'clock_hz': 0.0}, r"--clock = 0.0 .*\(0, 10000\]"),
             ({'topics': ('kite/state',)}, '--topics'),
             ({'remaps': {'/a': 'b'}}, '--remap')]
    for kwargs, message in cases:
        with pytest.raises(SettingsError, match=message):
            ReplayOptions(**kwargs)


def test_clock_option_drops_a_recorded_clock_topic():
    rec = fake_recording([0, 1, 2, 3], topics=('/clock', '/a'))
    assert set(build_schedule(rec, ReplayOptions()).topics) == {'/clock', '/a'}
    assert set(build_schedule(rec, ReplayOptions(clock_hz=40.0)).topics) == {'/a'}
    with pytest.raises(SettingsError, match='--remap'):
        build_schedule(rec, ReplayOptions(clock_hz=40.0, remaps={'/a': '/clock'}))


def _qos(reliability, durability=QosDurability.VOLATILE, depth=0, history=QosHistory.UNKNOWN,
         deadline=QosTime(9223372036, 854775807)):
    inf = QosTime(9223372036, 854775807)
    return Qos(history=history, depth=depth, reliability=reliability, durability=durability,
               deadline=deadline, lifespan=inf, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=inf, avoid_ros_namespace_conventions=False)


def test_replay_qos_is_adapted_from_the_offers_like_rosbag2():
    rel, be = QosReliability.RELIABLE, QosReliability.BEST_EFFORT
    q = adapt_qos([_qos(rel)])  # as discovery reports it: history unknown, depth 0
    assert (q.reliable, q.transient_local, q.depth, q.deadline_ns) == (True, False,
                                                                       DEFAULT_DEPTH, 0)
    assert not adapt_qos([_qos(rel), _qos(be)]).reliable  # one best-effort offer
    assert adapt_qos([_qos(rel, QosDurability.TRANSIENT_LOCAL)]).transient_local
    assert not adapt_qos([_qos(rel, QosDurability.TRANSIENT_LOCAL), _qos(rel)]).transient_local
    assert adapt_qos([_qos(rel, depth=7, history=QosHistory.KEEP_LAST)]).depth == 7
    assert adapt_qos([_qos(rel, deadline=QosTime(0, 5_000_000))]).deadline_ns == 5_000_000
    assert adapt_qos([_qos(rel, deadline=QosTime(2147483647, 4294967295))]).deadline_ns == 0
    assert adapt_qos([]).reliable and adapt_qos([]).depth == DEFAULT_DEPTH


def test_load_recording_reads_topics_qos_and_raw_messages(tmp_path):
    write_bag(tmp_path / 'bag', [0.0, 0.3, 0.6])
    rec = load_recording(tmp_path / 'bag')
    assert set(rec.topics) == set(T.RECORDED_TOPICS) and len(rec.messages) == 21
    assert rec.start_ns == 1000_000_000_000 and rec.duration_s == pytest.approx(0.6)
    assert rec.topics[T.STATE].type_hash.startswith('RIHS01_')
    assert rec.topics[T.STATE].offered_qos[0].depth == 1000
    assert rec.messages[0].raw == to_cdr(run_messages(0)[T.STATE])


# ----------------------------------------------------------------------------- ROS

def _env(offset: int) -> dict[str, str]:
    return dict(os.environ, ROS_DOMAIN_ID=str(domain(offset)), PYTHONPATH=str(REPO),
                ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')


def replay(bag: Path, *args: str, offset: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, '-m', 'kite_control.nodes.replay_node', str(bag),
                             *args], cwd=REPO, env=_env(offset), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


class Listener:
    """An in-process node on its own context that records every message it hears:
    (topic, raw bytes, DDS receive time [ns], node clock [ns], DDS source time [ns])."""

    def __init__(self, domain_id: int, topics: dict[str, str], use_sim_time: bool = False,
                 qos_overrides: dict | None = None) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter import Parameter
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('listener', context=self.context, parameter_overrides=[
            Parameter('use_sim_time', value=use_sim_time)])
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.heard: list[tuple[str, bytes, int, int, int]] = []
        for topic, type_name in topics.items():
            qos = (qos_overrides or {}).get(topic) or QoSProfile(
                depth=1000, reliability=ReliabilityPolicy.RELIABLE)
            self.node.create_subscription(m.message_class(type_name), topic,
                                          self._callback(topic), qos, raw=True)

    def _callback(self, topic: str):
        def on_message(raw: bytes, info) -> None:
            received = info.get('received_timestamp') or time.time_ns()
            self.heard.append((topic, raw, received, self.node.get_clock().now().nanoseconds,
                               info.get('source_timestamp', 0)))
        return on_message

    def spin_until(self, proc: subprocess.Popen, timeout: float = 30.0) -> tuple[str, str]:
        deadline = time.monotonic() + timeout
        while proc.poll() is None and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.005)
        for _ in range(20):  # anything still in flight
            self.executor.spin_once(timeout_sec=0.005)
        if proc.poll() is None:
            proc.kill()
        out, err = proc.communicate(timeout=10)
        return out, err

    def close(self) -> None:
        import rclpy
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def dds_padded(raw: bytes) -> bytes:
    """The bytes a DDS subscriber receives for ``raw``: RTPS pads a serialized payload
    with zeros to a multiple of 4 bytes (a recording made from DDS is padded already;
    the synthetic bags here are not)."""
    return raw + b'\0' * (-len(raw) % 4)


def _recorded(bag: Path) -> list[tuple[int, str, bytes]]:
    """(log time [ns], topic, raw as delivered over DDS) of every message of a bag."""
    with AnyReader([bag]) as reader:
        return [(t, c.topic, dds_padded(bytes(raw))) for c, t, raw in reader.messages()]


def test_replay_at_rate_10_delivers_every_message_in_order_with_the_scaled_timing(tmp_path):
    bag = tmp_path / 'bag'
    steps_s = [0.0, 4.0, 9.0, 13.0, 19.0, 23.0, 28.0]  # 400 .. 600 ms apart at rate 10
    write_bag(bag, steps_s)
    listener = Listener(domain(10), {t: T.TOPIC_TYPES[t] for t in T.RECORDED_TOPICS})
    try:
        proc = replay(bag, '--rate', '10', '--wait-for-subscribers', '1', '--json', offset=10)
        out, err = listener.spin_until(proc)
    finally:
        listener.close()
    assert proc.returncode == 0, err
    report = json.loads(out)
    assert report['messages'] == 49 and report['passes'] == 1 and not report['stopped']
    recorded = _recorded(bag)
    for topic in T.RECORDED_TOPICS:  # every message, in the recorded order, byte for byte
        assert [raw for tp, raw, *_ in listener.heard if tp == topic] == \
            [raw for _, tp, raw in recorded if tp == topic]
    # across topics: every message of a step arrives before any of the next step
    step_of = {(tp, raw): k for k, (_, tp, raw) in enumerate(recorded)}
    order = [step_of[(tp, raw)] // len(T.RECORDED_TOPICS) for tp, raw, *_ in listener.heard]
    assert order == sorted(order)
    # the state messages' intervals, as received (DDS receive time) and as sent (DDS
    # source time, which leaves out the subscriber's own scheduling delays)
    received = [rx for tp, _, rx, _, _ in listener.heard if tp == T.STATE]
    sent = [tx for tp, _, _, _, tx in listener.heard if tp == T.STATE]
    for k in range(1, len(steps_s)):
        expected = (steps_s[k] - steps_s[k - 1]) / 10
        for times in (received, sent):
            measured = (times[k] - times[k - 1]) * 1e-9
            assert abs(measured - expected) <= 0.05 * expected, (k, measured, expected)


def test_replay_clock_drives_a_sim_time_recorder_to_the_bag_time(tmp_path):
    """kite-replay --clock into the recorder node with use_sim_time: the node's clock
    follows the bag time, so the re-recorded bag has the same messages per topic,
    logged at the original log times (to the /clock resolution and the recorder's
    processing delay, both in bag time)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from kite_control.nodes.recorder_node import RecorderNode

    topics = (T.STATE, T.WIND, T.THRUST)
    bag, again = tmp_path / 'bag', tmp_path / 'again'
    write_bag(bag, [0.3 * k for k in range(10)], topics=topics)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain(11))
    executor = SingleThreadedExecutor(context=ctx)
    recorder = RecorderNode(context=ctx, parameter_overrides=[
        Parameter('output', value=str(again)), Parameter('use_sim_time', value=True),
        Parameter('topics', value=list(topics))])
    executor.add_node(recorder)
    clock_before = recorder.get_clock().now().nanoseconds
    try:
        proc = replay(bag, '--rate', '2', '--clock', '100', '--wait-for-subscribers', '1',
                      '--json', offset=11)
        deadline = time.monotonic() + 30
        while proc.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.005)
        for _ in range(20):
            executor.spin_once(timeout_sec=0.005)
        clock_at_end = recorder.get_clock().now().nanoseconds
        out, err = proc.communicate(timeout=10)
    finally:
        executor.shutdown()
        recorder.destroy_node()  # closes the new bag
        rclpy.try_shutdown(context=ctx)
    assert proc.returncode == 0, err
    assert clock_before == 0  # sim time: nothing before the replay's /clock
    assert json.loads(out)['clock_messages'] >= 100  # 1.35 s at 100 Hz and one per step
    assert clock_at_end == 1002_700_000_000  # the last /clock is the bag's last log time
    original, replayed = _recorded(bag), _recorded(again)
    for topic in topics:
        assert [raw for _, tp, raw in replayed if tp == topic] == \
            [raw for _, tp, raw in original if tp == topic]
    # The recorder logs a message at its clock when it takes the message: the message's
    # own log time (published on /clock just before it), or the tick before it (100 Hz
    # wall at rate 2: 0.02 s of bag time earlier), or later when the test process is
    # slow to take it (twice its delay in wall time).
    logged_at = {(tp, raw): t for t, tp, raw in original}
    lags = np.array([(t - logged_at[(tp, raw)]) * 1e-9 for t, tp, raw in replayed])
    assert np.all((lags >= -0.02) & (lags <= 0.5)), lags
    assert np.median(np.abs(lags)) <= 0.005, lags


def test_replay_options_topics_remap_start_offset_and_recorded_qos(tmp_path):
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    best_effort = Qos(history=QosHistory.KEEP_LAST, depth=5,
                      reliability=QosReliability.BEST_EFFORT, durability=QosDurability.VOLATILE,
                      deadline=QosTime(0, 0), lifespan=QosTime(0, 0),
                      liveliness=QosLiveliness.AUTOMATIC,
                      liveliness_lease_duration=QosTime(0, 0),
                      avoid_ros_namespace_conventions=False)
    bag = tmp_path / 'bag'
    write_bag(bag, [0.5 * k for k in range(8)], topics=(T.STATE, T.WIND, T.THRUST),
              qos_source=lambda topic: [best_effort] if topic == T.WIND else [])
    topics = {T.STATE: T.TOPIC_TYPES[T.STATE], '/replayed/wind': T.TOPIC_TYPES[T.WIND],
              T.WIND: T.TOPIC_TYPES[T.WIND], T.THRUST: T.TOPIC_TYPES[T.THRUST]}
    be = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
    listener = Listener(domain(12), topics, qos_overrides={'/replayed/wind': be})
    try:
        # waits for 1 subscriber on /kite/state and /replayed/wind, the only replayed topics,
        # and at the end for the acknowledgement of the reliable /kite/state messages
        proc = replay(bag, '--rate', '20', '--topics', T.STATE, T.WIND, '--remap',
                      f'{T.WIND}:=/replayed/wind', '--start-offset', '1.5',
                      '--wait-for-subscribers', '1', '--delay', '0.3', '--wait-for-all-acked',
                      '5000', '--json', offset=12)
        deadline = time.monotonic() + 30
        while not listener.heard and proc.poll() is None and time.monotonic() < deadline:
            listener.executor.spin_once(timeout_sec=0.005)

        def graph():   # while it is playing
            return {t: listener.node.get_publishers_info_by_topic(t)
                    for t in (T.STATE, '/replayed/wind')}
        pubs = graph()
        # The graph learns a participant's node name after its endpoints (on a loaded
        # machine a while after): ask again while the replay runs.
        while (any(i.node_name == '_NODE_NAME_UNKNOWN_' for v in pubs.values() for i in v)
               and proc.poll() is None and time.monotonic() < deadline):
            listener.executor.spin_once(timeout_sec=0.01)
            pubs = graph()
        out, err = listener.spin_until(proc)
    finally:
        listener.close()
    assert proc.returncode == 0, err
    assert json.loads(out)['published'] == {T.STATE: 5, '/replayed/wind': 5}
    assert 'not every message was acknowledged' not in err
    heard = [tp for tp, *_ in listener.heard]
    assert set(heard) == {T.STATE, '/replayed/wind'}  # not /kite/wind, not /kite/thrust
    recorded = _recorded(bag)
    wind = [raw for t, tp, raw in recorded if tp == T.WIND and t >= 1001_500_000_000]
    assert [raw for tp, raw, *_ in listener.heard if tp == '/replayed/wind'] == wind  # steps 3..7
    (state_pub,), (wind_pub,) = pubs[T.STATE], pubs['/replayed/wind']
    assert state_pub.node_name == wind_pub.node_name == 'kite_replay'
    assert state_pub.qos_profile.reliability == ReliabilityPolicy.RELIABLE  # the default offer
    assert wind_pub.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT  # as recorded


def test_replay_loop_with_exclude_runs_until_sigint_and_stops_cleanly(tmp_path):
    bag = tmp_path / 'bag'
    write_bag(bag, [0.1 * k for k in range(5)], topics=(T.STATE, T.THRUST))
    listener = Listener(domain(13), {T.STATE: T.TOPIC_TYPES[T.STATE],
                                     T.THRUST: T.TOPIC_TYPES[T.THRUST]})
    try:
        proc = replay(bag, '--loop', '--rate', '4', '--exclude-topics', T.THRUST,
                      '--wait-for-subscribers', '1', '--json', offset=13)
        deadline = time.monotonic() + 30
        while (sum(1 for h in listener.heard if h[0] == T.STATE) < 12
               and time.monotonic() < deadline and proc.poll() is None):
            listener.executor.spin_once(timeout_sec=0.01)
        proc.send_signal(signal.SIGINT)
        out, err = listener.spin_until(proc, timeout=15)
    finally:
        listener.close()
    assert proc.returncode == 0, err
    report = json.loads(out)
    assert report['stopped'] and report['passes'] >= 2 and 'Traceback' not in err
    states = [raw for tp, raw, *_ in listener.heard if tp == T.STATE]
    assert len(states) >= 12 and T.THRUST not in {h[0] for h in listener.heard}
    one_pass = [dds_padded(to_cdr(run_messages(k)[T.STATE])) for k in range(5)]
    assert states[:10] == one_pass + one_pass  # pass after pass, in order


def test_kite_replay_gives_one_line_errors_for_bad_input(tmp_path, capsys):
    bag = tmp_path / 'bag'
    write_bag(bag, [0.0, 0.3])
    (tmp_path / 'empty').mkdir()
    killed = tmp_path / 'killed'
    killed.mkdir()
    (killed / 'killed.mcap').write_bytes(b'\x89MCAP0\r\n')
    cases = [
        ([str(bag), '--rate', '0'],
         "--rate = 0.0 is invalid: allowed a real number in (0, 10000]"),
        ([str(bag), '--rate', 'fast'], "argument -r/--rate: invalid float value: 'fast'"),
        ([str(bag), '--clock', '0'], '--clock = 0.0 is invalid'),
        ([str(bag), '--start-offset', '9'], '--start-offset = 9.0 is invalid: allowed a real '
                                            'number in [0, 0.3]'),
        ([str(bag), '--topics', '/nope'], "--topics = '/nope' is invalid"),
        ([str(bag), '--remap', '/kite/state=/x'], "--remap = '/kite/state=/x' is invalid"),
        ([str(bag), '--wait-for-subscribers', '-1'], '--wait-for-subscribers = -1 is invalid'),
        ([str(bag), '--wait-for-all-acked', '-5'], '--wait-for-all-acked = -5.0 is invalid'),
        ([str(bag), '--delay', '-1'], '--delay = -1.0 is invalid'),
        ([str(tmp_path / 'missing')], 'does not exist'),
        ([str(tmp_path / 'empty')], 'is not a rosbag2 directory: no metadata.yaml'),
        ([str(killed)], "kite-bag recover"),
    ]
    from kite_control.nodes.replay_node import main
    for argv, message in cases:
        with pytest.raises(SystemExit) as exit_info:
            main(argv)  # each fails before ROS starts
        out, err = capsys.readouterr()
        assert exit_info.value.code == 2, (argv, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith('kite-replay: '), (argv, err)
        assert message in lines[0], (argv, err)
    with pytest.raises(SystemExit) as exit_info:
        main(['--help'])
    assert exit_info.value.code == 0
    help_text = capsys.readouterr().out
    for option in ('--rate', '--loop', '--topics', '--exclude-topics', '--start-offset',
                   '--clock', '--remap', '--delay', '--wait-for-subscribers',
                   '--wait-for-all-acked', '--json'):
        assert option in help_text

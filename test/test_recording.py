"""Bag writing, chunk bound, crash recovery, reading back, and the recorder node."""

from __future__ import annotations

import array
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from kite_control.bags.reader import BagReadError, read_run
from kite_control.bags.recover import recover
from kite_control.bags.writer import (BagWriter, OutputExistsError, OutputNotWritableError,
                                      UnknownMessageTypeError, UnknownTopicError,
                                      parse_topic_specs)
from kite_plant import topics as T
from kite_plant.ros import messages as m
from kite_plant.status import status_values

STORE = get_typestore(Stores.ROS2_JAZZY)
REPO = Path(__file__).resolve().parents[1]


def to_cdr(msg) -> bytes:
    """Exact CDR of an rclpy message, via the rosbags serializer.

    rclpy.serialization.serialize_message returns the rmw's estimated buffer length,
    here 8 bytes longer than the message (uninitialised tail), which rosbags refuses
    ("CDR message size mismatch"); DDS delivers the exact bytes."""
    return bytes(STORE.serialize_cdr(_to_rosbags(msg), _type_name(msg)))


def _type_name(msg) -> str:
    pkg, sub = type(msg).__module__.split('.')[:2]
    return f'{pkg}/{sub}/{type(msg).__name__}'


def _to_rosbags(msg):
    fields = {}
    for name in msg.get_fields_and_field_types():
        value = getattr(msg, name)
        if hasattr(value, 'get_fields_and_field_types'):
            value = _to_rosbags(value)
        elif isinstance(value, list) and value and hasattr(value[0], 'get_fields_and_field_types'):
            value = [_to_rosbags(v) for v in value]
        elif isinstance(value, array.array):
            value = np.array(value)
        elif isinstance(value, bytes) and len(value) == 1:
            value = value[0]
        fields[name] = value
    return STORE.types[_type_name(msg)](**fields)


def run_messages(k: int, Ts: float = 0.3) -> dict[str, object]:
    """The rclpy messages of step k of a synthetic run (one per recorded topic)."""
    t = k * Ts
    x = [0.5 + 0.01 * k, 0.3 * math.sin(0.2 * k), 0.1 * k]
    stamp = m.time_msg(t)
    return {
        T.STATE: m.state_msg(t, x),
        T.POSITION: m.position_msg(t, x, 400.0),
        T.WIND: m.wind_msg(t, 10.0 + 0.5 * k),
        T.THRUST: m.thrust_msg(t, 1000.0 * k),
        T.PLANT_STATUS: m.status_array(stamp, 'kite_plant', 'OK', 'applied', {
            'step': k, 'Ts_s': Ts, 'h_min_m': 100.0, 'E0': 5.0, 'c_tilde': 0.028,
            'u_applied': 0.25 * k, 'command_source': 'controller',
            'command_latency_s': 0.001 * k, 'timeouts': k // 10}),
        T.STEERING_CMD: m.steering_msg(stamp, 0.25 * k),
        T.CONTROLLER_STATUS: m.status_array(
            stamp, 'kite_nmpc', 'OK' if k % 7 else 'ERROR',
            'Solve_Succeeded' if k % 7 else 'Infeasible_Problem_Detected', {
                'step': k, 'u': 0.25 * k, 'success': bool(k % 7), 'infeasible': not k % 7,
                'fallback': False, 'iterations': 10 + k, 'solve_time_s': 0.01 * (k + 1),
                'predicted_min_height_m': 100.0 + k, 'predicted_avg_thrust_kN': 250.0 + k}),
    }


def write_run(path: Path, steps: int, Ts: float = 0.3, **kwargs) -> dict[str, int]:
    """A bag of ``steps`` synthetic steps on every recorded topic; returns the counts."""
    topics = {topic: T.TOPIC_TYPES[topic] for topic in T.RECORDED_TOPICS}
    with BagWriter(path, topics, **kwargs) as writer:
        for k in range(steps):
            for topic, msg in run_messages(k, Ts).items():
                writer.write(topic, int(round(k * Ts * 1e9)), to_cdr(msg))
    return writer.counts


def test_to_cdr_is_what_rclpy_deserializes():
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    msg = run_messages(3)[T.STATE]
    back = deserialize_message(to_cdr(msg), JointState)
    assert list(back.name) == list(msg.name)
    assert list(back.position) == list(msg.position)


def test_every_message_decodes_with_rosbags_and_mcap_with_its_values(tmp_path):
    bag = tmp_path / 'run'
    steps = 25
    counts = write_run(bag, steps)
    assert counts == {topic: steps for topic in T.RECORDED_TOPICS}

    # rosbags AnyReader: counts per topic and values
    seen: dict[str, list] = {topic: [] for topic in T.RECORDED_TOPICS}
    with AnyReader([bag]) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == counts
        for conn, t_ns, raw in reader.messages():
            seen[conn.topic].append((t_ns, reader.deserialize(raw, conn.msgtype)))
    for k in range(steps):
        t_ns, state = seen[T.STATE][k]
        assert t_ns == round(k * 0.3e9)
        assert list(state.position) == pytest.approx(list(run_messages(k)[T.STATE].position),
                                                     abs=0)
        assert seen[T.THRUST][k][1].wrench.force.x == 1000.0 * k
        status = seen[T.CONTROLLER_STATUS][k][1].status[0]
        assert status_values(status)['iterations'] == 10 + k
        assert status.level == (0 if k % 7 else 2)

    # mcap reader + ROS 2 decoder: every message decodes, same values
    n = dict.fromkeys(T.RECORDED_TOPICS, 0)
    with open(bag / 'run.mcap', 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages():
            k = n[channel.topic]
            n[channel.topic] += 1
            assert message.log_time == round(k * 0.3e9)
            if channel.topic == T.WIND:
                assert decoded.vector.x == 10.0 + 0.5 * k
            elif channel.topic == T.PLANT_STATUS:
                assert decoded.status[0].values[6].value == 'controller'
            elif channel.topic == T.STEERING_CMD:
                assert list(decoded.position) == [0.25 * k]
    assert n == counts


def test_metadata_lists_counts_and_offered_qos(tmp_path):
    counts = write_run(tmp_path / 'run', 3)
    meta = yaml.safe_load((tmp_path / 'run' / 'metadata.yaml').read_text())
    info = meta['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['message_count'] == 21
    for entry in info['topics_with_message_count']:
        topic = entry['topic_metadata']
        assert entry['message_count'] == counts[topic['name']] == 3
        assert topic['type'] == T.TOPIC_TYPES[topic['name']]
        (qos,) = topic['offered_qos_profiles']
        assert (qos['reliability'], qos['durability'], qos['history'], qos['depth']) == (
            'reliable', 'volatile', 'keep_last', 1000)


def test_writer_refuses_existing_output_and_unwritable_path(tmp_path):
    (tmp_path / 'full').mkdir()
    (tmp_path / 'full' / 'x').write_text('x')
    topics = {T.STATE: T.TOPIC_TYPES[T.STATE]}
    with pytest.raises(OutputExistsError, match='full'):
        BagWriter(tmp_path / 'full', topics)
    (tmp_path / 'file').write_text('x')
    with pytest.raises(OutputExistsError, match='file'):
        BagWriter(tmp_path / 'file', topics)
    with pytest.raises(OutputNotWritableError, match='file/bag'):
        BagWriter(tmp_path / 'file' / 'bag', topics)  # parent is a file
    (tmp_path / 'empty').mkdir()
    BagWriter(tmp_path / 'empty', topics).close()  # an empty directory is fine
    assert (tmp_path / 'empty' / 'metadata.yaml').is_file()
    with pytest.raises(UnknownMessageTypeError, match='nope_msgs'):
        BagWriter(tmp_path / 'other', {'/x': 'nope_msgs/msg/Nope'})
    with BagWriter(tmp_path / 'third', topics) as writer:
        with pytest.raises(UnknownTopicError, match='/kite/thrust'):
            writer.write(T.THRUST, 0, b'')


def test_topic_specs_take_table_types_or_explicit_types():
    assert parse_topic_specs([T.STATE, '/x:std_msgs/msg/Float64']) == {
        T.STATE: 'sensor_msgs/msg/JointState', '/x': 'std_msgs/msg/Float64'}
    with pytest.raises(UnknownTopicError, match='/unknown'):
        parse_topic_specs(['/unknown'])
    with pytest.raises(UnknownTopicError, match='pkg/msg/Type'):
        parse_topic_specs(['/x:Float64'])


def _chunk_indexes(mcap_file: Path):
    with open(mcap_file, 'rb') as f:
        return sorted(make_reader(f).get_summary().chunk_indexes,
                      key=lambda c: c.chunk_start_offset)


def test_chunks_span_less_than_max_chunk_seconds_of_message_time(tmp_path):
    write_run(tmp_path / 'run', steps=20, Ts=0.3)  # 0 .. 5.7 s of message time
    chunks = _chunk_indexes(tmp_path / 'run' / 'run.mcap')
    spans = [(c.message_end_time - c.message_start_time) * 1e-9 for c in chunks]
    # a chunk starting at t closes before the first message at >= t + 1 s: 4 steps each
    assert len(chunks) == 5 and spans == pytest.approx([0.9] * 5)
    assert [c.message_start_time for c in chunks] == [round(k * 1.2e9) for k in range(5)]
    write_run(tmp_path / 'small', steps=20, max_chunk_bytes=2000)
    assert all(c.uncompressed_size < 2000 + 400 for c in _chunk_indexes(
        tmp_path / 'small' / 'small.mcap'))


KILLED_WRITER = textwrap.dedent('''
    import sys, time
    from kite_control.bags.writer import BagWriter
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    W = store.types['geometry_msgs/msg/WrenchStamped']
    H, Tm = store.types['std_msgs/msg/Header'], store.types['builtin_interfaces/msg/Time']
    V, Wr = store.types['geometry_msgs/msg/Vector3'], store.types['geometry_msgs/msg/Wrench']
    writer = BagWriter(sys.argv[1], {'/kite/thrust': 'geometry_msgs/msg/WrenchStamped'})
    for k in range(500):  # 100 Hz for 5 s of message time
        msg = W(header=H(stamp=Tm(sec=k // 100, nanosec=(k % 100) * 10_000_000), frame_id='ship'),
                wrench=Wr(force=V(x=float(k), y=0.0, z=0.0), torque=V(x=0.0, y=0.0, z=0.0)))
        writer.write('/kite/thrust', k * 10_000_000, store.serialize_cdr(msg, W.__msgtype__))
    print('written', flush=True)
    time.sleep(60)
''')


def test_sigkill_loses_at_most_the_last_second_and_recover_rebuilds_the_bag(tmp_path):
    bag = tmp_path / 'killed'
    env = dict(os.environ.items())
    proc = subprocess.Popen([sys.executable, '-c', KILLED_WRITER, str(bag)], cwd=REPO,
                            stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout.readline().strip() == 'written'
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    assert not (bag / 'metadata.yaml').exists()
    with pytest.raises(FileNotFoundError, match='metadata'):
        AnyReader([bag]).open()
    with pytest.raises(BagReadError, match='recover'):
        read_run(bag)

    report = recover(bag)
    assert not report.intact and report.original == bag / 'killed.mcap.truncated'
    kept = report.counts['/kite/thrust']
    # chunks of 1 s of message time: 0 .. 0.99 s, ..., 3 .. 3.99 s are complete; only the
    # pending chunk 4 .. 4.99 s (the last second) is lost
    assert kept == 400
    with AnyReader([bag]) as reader:
        values = [(t, reader.deserialize(raw, c.msgtype).wrench.force.x)
                  for c, t, raw in reader.messages()]
    assert values == [(k * 10_000_000, float(k)) for k in range(kept)]
    record = read_run(bag)
    assert np.array_equal(record.thrust.T_F, np.arange(kept, dtype=float))
    assert np.allclose(record.thrust.t, np.arange(kept) * 0.01)
    assert recover(bag).intact  # a second recover leaves it alone


def test_flush_hands_the_pending_chunk_to_the_file_while_open(tmp_path):
    with BagWriter(tmp_path / 'open', {T.THRUST: T.TOPIC_TYPES[T.THRUST]}) as writer:
        for k in range(3):  # 0.2 s of message time: below the chunk bound
            writer.write(T.THRUST, k * 100_000_000, to_cdr(m.thrust_msg(0.1 * k, 1.0 + k)))
        (tmp_path / 'copy').mkdir()
        shutil.copy(writer.mcap_path, tmp_path / 'copy' / 'copy.mcap')
        assert recover(tmp_path / 'copy').counts == {T.THRUST: 0}  # still in memory
        writer.flush()
        shutil.rmtree(tmp_path / 'copy')
        (tmp_path / 'copy').mkdir()
        shutil.copy(writer.mcap_path, tmp_path / 'copy' / 'copy.mcap')
    assert recover(tmp_path / 'copy').counts == {T.THRUST: 3}
    assert list(read_run(tmp_path / 'copy').thrust.T_F) == [1.0, 2.0, 3.0]


def test_recover_keeps_exactly_the_complete_chunks_of_a_torn_file(tmp_path):
    write_run(tmp_path / 'run', steps=20)  # 5 chunks of 4 steps (7 messages per step)
    chunks = _chunk_indexes(tmp_path / 'run' / 'run.mcap')
    torn = tmp_path / 'torn'
    torn.mkdir()
    data = (tmp_path / 'run' / 'run.mcap').read_bytes()
    cut = chunks[3].chunk_start_offset + chunks[3].chunk_length // 2
    (torn / 'torn.mcap').write_bytes(data[:cut])
    report = recover(torn, keep_original=False)
    assert report.counts == dict.fromkeys(T.RECORDED_TOPICS, 12)  # chunks 0..2
    assert report.truncated_bytes > 0 and report.original is None
    assert sorted(p.name for p in torn.iterdir()) == ['metadata.yaml', 'torn.mcap']
    record = read_run(torn)
    assert np.array_equal(record.controller_status['step'], np.arange(12))
    with open(torn / 'torn.mcap', 'rb') as f:
        decoded = list(make_reader(f, decoder_factories=[DecoderFactory()])
                       .iter_decoded_messages())
    assert len(decoded) == 12 * 7


def test_read_run_gives_arrays_per_topic_and_empty_arrays_for_missing_topics(tmp_path):
    write_run(tmp_path / 'run', steps=10)
    record = read_run(tmp_path / 'run')
    k = np.arange(10)
    assert np.allclose(record.state.t, k * 0.3)
    assert np.allclose(record.state.theta, 0.5 + 0.01 * k)
    assert np.allclose(record.position.z, 400 * np.sin(0.5 + 0.01 * k)
                       * np.cos(0.3 * np.sin(0.2 * k)))
    assert np.allclose(record.wind.v0, 10 + 0.5 * k)
    assert np.array_equal(record.thrust.T_F, 1000.0 * k)
    assert np.allclose(record.steering.u, 0.25 * k)
    ps = record.plant_status
    assert ps['step'].dtype == np.int64 and np.array_equal(ps['timeouts'], k // 10)
    assert list(ps['command_source']) == ['controller'] * 10
    cs = record.controller_status
    assert cs['success'].dtype == bool and list(np.flatnonzero(~cs['success'])) == [0, 7]
    assert list(cs.message[[0, 1]]) == ['Infeasible_Problem_Detected', 'Solve_Succeeded']
    assert np.allclose(cs['solve_time_s'], 0.01 * (k + 1))

    with BagWriter(tmp_path / 'only_wind', {T.WIND: T.TOPIC_TYPES[T.WIND]}) as writer:
        writer.write(T.WIND, 0, to_cdr(m.wind_msg(0.0, 7.0)))
    sparse = read_run(tmp_path / 'only_wind')
    assert list(sparse.wind.v0) == [7.0]
    assert sparse.thrust.T_F.shape == (0,) and sparse.state.theta.shape == (0,)
    assert sparse.controller_status['solve_time_s'].shape == (0,)


# ----------------------------------------------------------------------------- node

def test_recorder_node_records_published_messages(tmp_path):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from geometry_msgs.msg import WrenchStamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from kite_control.nodes.recorder_node import RecorderNode

    bag = tmp_path / 'node_bag'
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=101 + os.getpid() % 100)  # kite-run holds 1..100
    executor = SingleThreadedExecutor(context=context)
    nodes = []
    try:
        recorder = RecorderNode(context=context, parameter_overrides=[
            Parameter('output', value=str(bag)), Parameter('use_sim_time', value=True),
            Parameter('topics', value=[T.STATE, T.THRUST, '/no_publisher:std_msgs/msg/Float64'])])
        nodes.append(recorder)
        source = rclpy.create_node('synthetic_plant', context=context)
        nodes.append(source)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        pub_state = source.create_publisher(JointState, T.STATE, qos)
        pub_thrust = source.create_publisher(WrenchStamped, T.THRUST, qos)
        pub_clock = source.create_publisher(Clock, T.CLOCK, qos)
        executor.add_node(recorder)
        executor.add_node(source)
        deadline = time.monotonic() + 10
        while (pub_state.get_subscription_count() == 0 or pub_thrust.get_subscription_count() == 0
               or pub_clock.get_subscription_count() == 0) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        for k in range(20):
            sim_ns = 100_000_000_000 + k * 300_000_000  # lock-step: the clock, then the data
            pub_clock.publish(Clock(clock=m.time_msg(sim_ns * 1e-9)))
            while (recorder.get_clock().now().nanoseconds != sim_ns
                   and time.monotonic() < deadline):
                executor.spin_once(timeout_sec=0.01)
            pub_state.publish(m.state_msg(0.3 * k, [0.4, 0.01 * k, 0.0]))
            pub_thrust.publish(m.thrust_msg(0.3 * k, 100.0 * k))
            while sum(recorder.counts.values()) < 2 * (k + 1) and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.01)
        counts = recorder.counts
    finally:
        executor.shutdown()
        for node in nodes:
            node.destroy_node()  # the recorder closes its bag here
        rclpy.try_shutdown(context=context)

    assert counts == {T.STATE: 20, T.THRUST: 20, '/no_publisher': 0}
    record = read_run(bag)
    assert np.allclose(record.state.phi, 0.01 * np.arange(20))
    assert np.array_equal(record.thrust.T_F, 100.0 * np.arange(20))
    with AnyReader([bag]) as reader:
        log_times = [t for _, t, _ in reader.messages()]
        qos_of = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    # log time = the node's sim-time clock when each message arrived
    assert log_times == sorted(100_000_000_000 + k * 300_000_000 for k in range(20)
                               for _ in range(2))
    assert qos_of[T.STATE][0].reliability.name == 'RELIABLE'  # the publisher's offer
    assert qos_of['/no_publisher'][0].depth == 1000  # no publisher: the suite's default


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_recorder_process_closes_the_bag_on_signal(tmp_path, sig):
    bag = tmp_path / 'sig_bag'
    env = dict(os.environ, ROS_DOMAIN_ID=str(101 + (os.getpid() + 1) % 100))
    proc = subprocess.Popen(
        [sys.executable, '-m', 'kite_control.nodes.recorder_node', '--ros-args',
         '-p', f'output:={bag}'], cwd=REPO, env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == 'kite_recorder ready'
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert 'closed' in err and '/kite/state 0' in err
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert {e['topic_metadata']['name'] for e in meta['topics_with_message_count']} == set(
        T.RECORDED_TOPICS)
    shutil.rmtree(bag)

"""A loop under a namespace: ``kite-run --namespace boat1`` (or ``-r __ns:=/boat1``) puts
every node, topic and the clock under /boat1, so two loops share a ROS domain without
meeting. The end-to-end test flies two namespaced lock-step loops on one domain at once
and compares their figures with each loop flown alone."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader

from kite_control.bags.reader import read_run
from kite_control.bags.writer import UnknownTopicError, parse_topic_specs
from kite_control.tools.domains import DomainLock
from kite_control.tools.loop import RunConfig
from kite_control.tools.loop_nodes import loop_nodes
from kite_control.tools.run import take_namespace
from kite_plant import topics
from kite_plant.params import SettingsError
from loop_runs import finish_run, start_run


@pytest.mark.parametrize('bad', ['1boat', 'boat-1', 'boat//1', 'boat1/', '~boat', 3])
def test_a_bad_namespace_is_refused_naming_the_field(bad):
    with pytest.raises(SettingsError, match='namespace') as err:
        topics.check_namespace(bad)
    assert err.value.field == 'namespace'


def test_names_under_a_namespace():
    assert topics.check_namespace('/fleet/boat_1') == 'fleet/boat_1'
    assert topics.relative(topics.STATE) == 'kite/state'
    assert topics.relative(topics.CLOCK) == '/clock'
    assert topics.resolved(topics.STATE, 'boat1') == '/boat1/kite/state'
    assert topics.resolved(topics.STATE) == '/kite/state'
    assert topics.clock_remapping('boat1') == (('/clock', '/boat1/clock'),)
    assert topics.clock_remapping('') == ()
    assert topics.table_name('/fleet/b1/kite/monitor/status') == topics.MONITOR_STATUS
    assert topics.table_name('/kite/nmpc/steering_cmd') == topics.NMPC_COMMAND
    assert topics.table_name('/9x/kite/state') is None
    assert topics.bag_namespace(['/diagnostics', '/b2/kite/state']) == 'b2'
    assert topics.bag_namespace(['/kite/state']) == ''


def test_the_recorder_takes_table_topics_under_a_namespace_and_refuses_others():
    assert parse_topic_specs(['/boat1/kite/state', '/boat1/clock']) == {
        '/boat1/kite/state': 'sensor_msgs/msg/JointState',
        '/boat1/clock': 'rosgraph_msgs/msg/Clock'}
    with pytest.raises(UnknownTopicError, match='under a namespace'):
        parse_topic_specs(['/boat1/kite/stat'])


def test_kite_run_takes_the_namespace_from_the_option_or_the_remapping():
    assert take_namespace(['--log-level', 'debug'], 'boat1') == (
        ['--log-level', 'debug'], 'boat1')
    assert take_namespace(['-r', '__ns:=/boat2', '--log-level', 'info'], '') == (
        ['--log-level', 'info'], 'boat2')
    assert take_namespace(['--remap', '__ns:=/boat2'], 'boat2') == ([], 'boat2')
    with pytest.raises(SettingsError, match='one namespace'):
        take_namespace(['-r', '__ns:=/boat2'], 'boat1')
    with pytest.raises(SettingsError, match='namespace'):
        take_namespace(['-r', '__ns:=/2boat'], '')


def test_every_node_of_a_namespaced_loop_is_under_it_with_its_own_clock(tmp_path):
    cfg = RunConfig(out=tmp_path, namespace='boat1', monitor='gate')
    nodes = loop_nodes(cfg, tmp_path / 'bag', '')
    assert {spec.full_name for spec in nodes.values()} == {
        '/boat1/kite_recorder', '/boat1/kite_monitor', '/boat1/kite_nmpc', '/boat1/kite_plant',
        '/boat1/kite_lifecycle_manager'}
    for spec in nodes.values():
        assert ('/clock', '/boat1/clock') in spec.remappings
    recorder = nodes['recorder'].parameters
    assert all(t.startswith('/boat1/') for t in recorder['topics'])
    assert '/boat1/kite/state:plant' in recorder['signers']
    assert ('kite/steering_cmd', 'kite/nmpc/steering_cmd') in nodes['controller'].remappings


def test_a_namespaced_node_keeps_the_time_of_its_own_loops_clock(tmp_path):
    """A sim-time node started with its loop's remappings follows /boat1/clock and not
    the /clock of a loop without a namespace on the same domain."""
    import rclpy
    from rclpy.context import Context
    from rclpy.qos import QoSDurabilityPolicy, QoSProfile
    from rosgraph_msgs.msg import Clock

    spec = loop_nodes(RunConfig(out=tmp_path, namespace='boat1'), tmp_path / 'bag', '')
    remap = [a for src, dst in spec['monitor'].remappings for a in ('-r', f'{src}:={dst}')]
    d = 201 + (os.getpid() + 17) % 30
    ctx = Context()
    rclpy.init(args=['--ros-args', '-r', '__ns:=/boat1', *remap, '-p', 'use_sim_time:=true'],
               context=ctx, domain_id=d)
    try:
        node = rclpy.create_node('kite_monitor', context=ctx)
        other = rclpy.create_node('other', context=ctx, use_global_arguments=False)
        qos = QoSProfile(depth=1, durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
        pubs = {'/boat1/clock': (other.create_publisher(Clock, '/boat1/clock', qos), 100),
                '/clock': (other.create_publisher(Clock, '/clock', qos), 7)}
        executor = rclpy.executors.SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        executor.add_node(other)
        t_end = time.monotonic() + 10.0
        while time.monotonic() < t_end and node.get_clock().now().nanoseconds != 100 * 10**9:
            for pub, sec in pubs.values():
                msg = Clock()
                msg.clock.sec = sec
                pub.publish(msg)
            executor.spin_once(timeout_sec=0.05)
        for _ in range(20):   # the loop without a namespace keeps publishing
            pubs['/clock'][0].publish(Clock())
            executor.spin_once(timeout_sec=0.01)
        assert node.get_clock().now().nanoseconds == 100 * 10**9
    finally:
        rclpy.shutdown(context=ctx)


def test_two_namespaces_share_an_explicit_domain_and_one_namespace_does_not():
    d = 201 + os.getpid() % 30
    a = DomainLock(d, 'boat1')
    try:
        b = DomainLock(d, 'boat2')
        b.release()
        with pytest.raises(SettingsError, match='under /boat1'):
            DomainLock(d, 'boat1')
    finally:
        a.release()


def _figures(proc, out: Path) -> tuple[float, float, int]:
    s = finish_run(proc, out, 180)
    return s['avg_thrust_kN'], s['min_height_m'], s['monitor_overrides']


def test_two_namespaced_lock_step_loops_on_one_domain_fly_as_each_alone(tmp_path):
    """boat1 (E0 5, 12 s) and boat2 (E0 4, 6 s, started 4 s later, so the two clocks
    differ) at once on one domain, then each alone on a domain of its own (boat1 without
    a namespace): the same figures to the last digit; each bag holds its own loop's
    topics only."""
    d = 201 + (os.getpid() + 11) % 30
    boat1 = start_run(tmp_path / 'b1', '--namespace', 'boat1', '--domain-id', str(d),
                      duration='12')
    time.sleep(4.0)
    boat2 = start_run(tmp_path / 'b2', '--E0', '4', '--domain-id', str(d),
                      '--ros-args', '-r', '__ns:=/boat2')
    shared = {'boat2': _figures(boat2, tmp_path / 'b2'),
              'boat1': _figures(boat1, tmp_path / 'b1')}
    # Each alone: both at once, each on a domain of its own.
    procs = (start_run(tmp_path / 'a1', duration='12'),
             start_run(tmp_path / 'a2', '--E0', '4', '--namespace', 'boat2'))
    alone1, alone2 = (_figures(p, tmp_path / f'a{i}') for i, p in enumerate(procs, 1))
    assert shared['boat1'] == alone1
    assert shared['boat2'] == alone2
    assert alone1[0] != alone2[0]      # the two plants differ, so crossing would show
    for folder, ns, samples in (('b1', 'boat1', 40), ('b2', 'boat2', 20)):
        with AnyReader([tmp_path / folder / 'bag']) as reader:
            names = {c.topic for c in reader.connections}
        assert names and all(n.startswith(f'/{ns}/') for n in names), names
        record = read_run(tmp_path / folder / 'bag')
        assert record.namespace == ns and len(record.state.t) == samples
        run = json.loads((tmp_path / folder / 'run.json').read_text())
        assert run['namespace'] == ns and '__ns:=/boat2' not in run['ros_args']
    # kite-run drove the managed nodes' transitions: all configured, then all activated
    log = (tmp_path / 'a1' / 'logs' / 'manager.log').read_text().splitlines()
    done = [line.split(' done in ')[0].split(']: ')[-1] for line in log if ' done in ' in line]
    assert done == ['kite_monitor: configure', 'kite_nmpc: configure', 'kite_plant: configure',
                    'kite_monitor: activate', 'kite_nmpc: activate', 'kite_plant: activate']
    for role in ('controller', 'monitor', 'plant'):
        text = (tmp_path / 'a1' / 'logs' / f'{role}.log').read_text()
        assert 'waiting for the lifecycle manager' in text

"""Managed nodes: the controller builds its NLP in on_configure and answers only while
active; the lifecycle manager takes the loop's nodes through configure and activate in
order, names a node that fails, and brings a restarted node up again. In-process rclpy
on a domain of its own (kite-run's own bring-up is checked in test_namespace.py)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time

import pytest
import rclpy
from lifecycle_msgs.msg import State
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from kite_control.nodes.lifecycle_manager import LifecycleManager
from kite_control.nodes.nmpc_node import NMPCNode
from kite_plant import topics
from kite_plant.params import SettingsError
from kite_plant.ros import messages
from kite_plant.ros.lifecycle import SUCCESS, ManagedNode
from kite_plant.ros.qos import SAMPLE_QOS

STATE = [math.radians(30.0), 0.0, 0.0]


@pytest.fixture
def ctx():
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=201 + (os.getpid() + 23) % 30)
    yield context
    rclpy.shutdown(context=context)


def _spin(executor, until, timeout=20.0):
    t_end = time.monotonic() + timeout
    while not until() and time.monotonic() < t_end:
        executor.spin_once(timeout_sec=0.02)
    return until()


def _state_id(node) -> int:
    return node._state_machine.current_state[0]


def test_the_controller_builds_on_configure_and_answers_only_while_active(ctx):
    node = NMPCNode(context=ctx, parameter_overrides=[
        Parameter('autostart', value=False), Parameter('design', value='standard_1'),
        Parameter('status_subscribers', value=0)])
    peer = rclpy.create_node('peer', context=ctx)
    answers = []
    peer.create_subscription(JointState, topics.relative(topics.STEERING_CMD),
                             lambda m: answers.append(m), SAMPLE_QOS)
    pub = peer.create_publisher(JointState, topics.relative(topics.STATE), 10)
    executor = SingleThreadedExecutor(context=ctx)
    for n in (node, peer):
        executor.add_node(n)
    try:
        assert _state_id(node) == State.PRIMARY_STATE_UNCONFIGURED and node.controller is None
        assert node.trigger_configure() == SUCCESS and node.controller is not None
        assert node.configure_s > 0.0
        node.trigger_activate()
        assert _spin(executor, lambda: node.sub_state is not None)
        assert _spin(executor, lambda: pub.get_subscription_count() >= 1)
        pub.publish(messages.state_msg(0.0, STATE))
        assert _spin(executor, lambda: len(answers) == 1)
        node.trigger_deactivate()
        assert _state_id(node) == State.PRIMARY_STATE_INACTIVE
        pub.publish(messages.state_msg(0.3, STATE))
        assert _spin(executor, lambda: node.inactive_states == 1)
        _spin(executor, lambda: False, timeout=0.5)
        assert len(answers) == 1            # the inactive controller answered nothing
        node.trigger_activate()
        pub.publish(messages.state_msg(0.6, STATE))
        assert _spin(executor, lambda: len(answers) == 2)
        assert messages.stamp_seconds(answers[-1].header.stamp) == pytest.approx(0.6)
    finally:
        executor.shutdown()
        node.destroy_node()
        peer.destroy_node()


class _Part(ManagedNode):
    """A managed node that records its transitions (and can fail its configure)."""

    def __init__(self, name, log, fail=False, **kw):
        super().__init__(name, **kw)
        self.log, self.fail = log, fail
        self.autostart_if_asked()

    def configure(self):
        if self.fail:
            raise SettingsError('design', 'broken', 'a design that builds')
        self.log.append(('configure', self.get_name()))

    def activate(self):
        self.log.append(('activate', self.get_name()))


def _manager(ctx, names):
    return LifecycleManager(context=ctx, parameter_overrides=[
        Parameter('node_names', value=names), Parameter('transition_timeout_s', value=10.0)])


def test_the_manager_configures_all_then_activates_all_in_order_and_restores_a_restart(ctx):
    log = []
    names = ['part_a', 'part_b', 'part_c']
    parts = {n: _Part(n, log, context=ctx, parameter_overrides=[
        Parameter('autostart', value=False)]) for n in names}
    manager = _manager(ctx, names)
    executor = SingleThreadedExecutor(context=ctx)
    for n in (*parts.values(), manager):
        executor.add_node(n)
    try:
        assert _spin(executor, lambda: manager.all_active)
        assert log == [('configure', n) for n in names] + [('activate', n) for n in names]
        # idle once all are active: the fast timer stops (supervision goes on)
        assert _spin(executor, lambda: manager.timer.is_canceled())
        # part_b restarted (a new process would come up unconfigured): brought up again
        executor.remove_node(parts['part_b'])
        parts['part_b'].destroy_node()
        parts['part_b'] = _Part('part_b', log, context=ctx, parameter_overrides=[
            Parameter('autostart', value=False)])
        executor.add_node(parts['part_b'])
        assert _spin(executor, lambda: parts['part_b'].active)
        assert manager.restarts == 1 and log[-2:] == [('configure', 'part_b'),
                                                      ('activate', 'part_b')]
        assert _spin(executor, lambda: manager.all_active and manager.timer.is_canceled())
        assert not manager.finished and manager.exit_code == 0
    finally:
        executor.shutdown()
        for n in (*parts.values(), manager):
            n.destroy_node()


def test_a_node_that_fails_to_configure_ends_the_manager_naming_it(ctx, capsys):
    log = []
    good = _Part('part_a', log, context=ctx, parameter_overrides=[
        Parameter('autostart', value=False)])
    bad = _Part('part_b', log, fail=True, context=ctx, parameter_overrides=[
        Parameter('autostart', value=False)])
    manager = _manager(ctx, ['part_a', 'part_b'])
    executor = SingleThreadedExecutor(context=ctx)
    for n in (good, bad, manager):
        executor.add_node(n)
    try:
        assert _spin(executor, lambda: manager.finished)
        assert manager.exit_code == 2 and not good.active
        assert 'part_b: transition configure failed' in capsys.readouterr().err
    finally:
        executor.shutdown()
        for n in (good, bad, manager):
            n.destroy_node()


def test_a_node_alone_still_autostarts_and_a_bad_design_still_ends_it_with_one_line():
    proc = subprocess.run([sys.executable, '-m', 'kite_control.nodes.nmpc_node', '--ros-args',
                           '-p', 'design:=no_such_design'], capture_output=True, text=True,
                          timeout=60, env={**os.environ, 'ROS_DOMAIN_ID': '230'})
    assert proc.returncode == 2 and 'design' in proc.stderr and 'Traceback' not in proc.stderr


@pytest.mark.parametrize('make', ['plant', 'monitor', 'estimator'])
def test_each_managed_node_goes_through_its_states_and_back(ctx, make):
    """unconfigured -> inactive -> active -> inactive -> active -> finalized; cleanup
    is refused with the node left inactive."""
    from kite_control.nodes.estimator_node import EstimatorNode
    from kite_control.nodes.monitor_node import MonitorNode
    from kite_plant.ros.plant_node import PlantNode
    cls = {'plant': PlantNode, 'monitor': MonitorNode, 'estimator': EstimatorNode}[make]
    node = cls(context=ctx, parameter_overrides=[Parameter('autostart', value=False)])
    try:
        seen = [_state_id(node)]
        assert node.trigger_configure() == SUCCESS
        seen.append(_state_id(node))
        assert node.trigger_cleanup() != SUCCESS
        assert _state_id(node) == State.PRIMARY_STATE_INACTIVE
        for step in (node.trigger_activate, node.trigger_deactivate, node.trigger_activate):
            step()
            seen.append(_state_id(node))
        assert node.active and node.activations == 2
        node.trigger_shutdown()
        seen.append(_state_id(node))
        assert seen == [State.PRIMARY_STATE_UNCONFIGURED, State.PRIMARY_STATE_INACTIVE,
                        State.PRIMARY_STATE_ACTIVE, State.PRIMARY_STATE_INACTIVE,
                        State.PRIMARY_STATE_ACTIVE, State.PRIMARY_STATE_FINALIZED]
    finally:
        node.destroy_node()

"""The monitor node's bookkeeping of states and commands (callbacks called directly)."""

import math

import pytest
import rclpy
from rclpy.parameter import Parameter

from kite_control.nodes.monitor_node import MonitorNode
from kite_plant.ros import messages

# 257 m high, flying up: safe under every parameter of the box.
SAFE = [math.radians(40.0), 0.0, 0.0]


@pytest.fixture
def observer():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=231)
    node = MonitorNode(context=ctx, parameter_overrides=[
        Parameter('mode', value='observe'), Parameter('clock_mode', value='lockstep')])
    yield node
    node.destroy_node()
    rclpy.shutdown(context=ctx)


def test_lockstep_observer_judges_each_state_with_its_own_command_when_the_next_state_comes_first(
        observer):
    """Observing, the monitor hears the command when the plant does: the plant's next
    state can arrive before that command. That state waits; the pending one is judged
    with its command (healthy, no override) and then the next is taken up."""
    decided = []
    observer.answer = (lambda orig: lambda u, healthy, certified=False: (
        decided.append((observer.pending[1], u, healthy)), orig(u, healthy, certified)))(
        observer.answer)
    s0, s1, s2 = (messages.state_msg(0.3 * k, SAFE) for k in range(3))
    observer.on_state(s0)
    observer.on_state(s1)          # before the command for t = 0
    assert decided == [] and observer.deferred == [s1]
    observer.on_command(messages.steering_msg(s0.header.stamp, 1.5))
    assert decided == [(0.0, 1.5, True)]
    assert observer.deferred == [] and observer.pending[1] == pytest.approx(0.3)
    observer.on_command(messages.steering_msg(s1.header.stamp, -2.0))
    observer.on_state(s2)
    observer.on_command(messages.steering_msg(s2.header.stamp, 0.5))
    assert [(round(t, 6), u, ok) for t, u, ok in decided] == [
        (0.0, 1.5, True), (0.3, -2.0, True), (0.6, 0.5, True)]
    # A command for a state still waiting its turn is kept for it, not dropped.
    s3, s4 = (messages.state_msg(0.3 * k, SAFE) for k in (3, 4))
    observer.on_state(s3)
    observer.on_state(s4)
    observer.on_command(messages.steering_msg(s4.header.stamp, -1.0))
    assert len(decided) == 3
    observer.on_command(messages.steering_msg(s3.header.stamp, 1.0))
    assert [(round(t, 6), u, ok) for t, u, ok in decided[3:]] == [(0.9, 1.0, True),
                                                                  (1.2, -1.0, True)]
    assert observer.deferred == [] and observer.early == {}
    assert observer.monitor.overrides == 0


def test_gating_monitor_does_not_hold_states_back():
    """In the loop (gate) the plant cannot step before the monitor answers: a state
    arriving with one pending means the controller did not answer; it is judged
    unhealthy at once, not held back."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=232)
    node = MonitorNode(context=ctx, parameter_overrides=[Parameter('mode', value='gate')])
    try:
        s0, s1 = (messages.state_msg(0.3 * k, SAFE) for k in range(2))
        node.on_state(s0)
        node.on_state(s1)
        assert node.deferred == [] and node.pending[1] == pytest.approx(0.3)
        assert node.last is not None and node.last.values['controller_healthy'] is False
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_a_command_that_overtakes_its_state_is_kept_for_it():
    """The controller's command and the plant's state reach the monitor on two paths with
    no order between them: a command for the coming state is kept, not dropped (dropped,
    the state waited out the answer timeout and the recovery law flew)."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=230)
    node = MonitorNode(context=ctx, parameter_overrides=[Parameter('mode', value='gate')])
    try:
        published = []
        node.publish_command = lambda u: published.append(u)
        s0, s1 = (messages.state_msg(0.3 * k, SAFE) for k in range(2))
        node.on_command(messages.steering_msg(s0.header.stamp, 1.5))   # before its state
        node.on_state(s0)
        assert published == [1.5] and node.last.values['controller_healthy'] is True
        node.on_command(messages.steering_msg(s1.header.stamp, -2.0))
        node.on_state(s1)
        assert published == [1.5, -2.0] and node.monitor.overrides == 0
        far = messages.steering_msg(messages.time_msg(30.0), 3.0)       # no state is near
        node.on_command(far)
        assert round(30.0, 6) not in node.early
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_the_measured_wind_is_taken_up_one_sample_late_in_lockstep_whatever_its_order(observer):
    """A wind reading widens the worst case's v0 range (here 17 m/s, beyond the box's
    15). In lock-step a decision uses the readings of the samples before its state, so
    whether this sample's reading came before the state or after it does not matter."""
    seen = []
    observer.answer = (lambda orig: lambda u, healthy, certified=False: (
        orig(u, healthy, certified), seen.append(observer.last.values['v0_high'])))(
        observer.answer)
    for k, v in enumerate((10.0, 17.0, 17.0)):
        state = messages.state_msg(0.3 * k, SAFE)
        wind = messages.wind_msg(0.3 * k, v)
        if k == 1:
            observer.on_state(state)       # this sample's reading after its state
            observer.on_wind(wind)
        else:
            observer.on_wind(wind)
            observer.on_state(state)
        observer.on_command(messages.steering_msg(state.header.stamp, 0.0))
    assert seen[0] == 15.0 and seen[1] == 15.0          # 10 m/s: inside the box
    assert seen[2] == pytest.approx(17.0 + 0.5 + 7.0 / 0.3)   # 17 m/s, rising 7 m/s a sample
    assert observer.winds == [(pytest.approx(0.6), 17.0)]     # kept for the next decision


def test_in_real_time_a_held_input_that_leaves_no_time_is_overridden_on_the_state():
    """Real time: the plant flies the last command until the next one arrives. When that
    input, held any longer, leads below h_min whatever the recovery does after, the
    monitor overrides on the state's arrival instead of waiting for the controller (a
    recorded dive, its first state 1.1 deg higher: the controller's answer 0.1 s later
    was already too late)."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=229)
    node = MonitorNode(context=ctx, parameter_overrides=[
        Parameter('mode', value='gate'), Parameter('clock_mode', value='realtime')])
    try:
        published = []
        node.publish_command = lambda u: (published.append(u),
                                          setattr(node, 'applied_u', u))
        s0 = messages.state_msg(0.0, [math.radians(v) for v in (29.0, -29.48, -195.52)])
        s1 = messages.state_msg(0.3, [math.radians(v) for v in (25.24, -31.38, -198.93)])
        node.on_state(s0)
        node.on_command(messages.steering_msg(s0.header.stamp, 2.25))
        assert published == [2.25] and node.monitor.overrides == 0
        node.on_state(s1)                       # no command for it yet
        assert len(published) == 2 and node.monitor.overriding
        assert published[1] == pytest.approx(node.monitor.recovery_input(node.monitor.x))
        assert 'no time to wait' in node.last.message
        node.on_command(messages.steering_msg(s1.header.stamp, 2.66))   # too late
        assert len(published) == 2
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)

"""Declaring validated ROS parameters and running a node's main loop.

Shared by the nodes of this package; the only rclpy-dependent helpers besides the nodes.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from typing import Callable, Sequence

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterUninitializedException)
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from kite_plant import topics
from kite_plant.params import SettingsError
from kite_plant.parent_watch import NODE_LOG_ENV, ParentWatch
from kite_plant.ros.messages import guard_status, message_class

#: Exceptions that mean "bad configuration": the node stops with one line.
SETTINGS_ERRORS = (SettingsError, InvalidParameterValueException, InvalidParameterTypeException,
                   ParameterUninitializedException)


#: The parameters these helpers declare are read at start-up and fixed for the run (the
#: true plant, the design, the wiring): a set at run time would change nothing, so it is
#: refused with this reason (rclpy: "Trying to set a read-only parameter").
READ_ONLY = True


def _descriptor(description: str, runtime: bool = False, **ranges) -> ParameterDescriptor:
    return ParameterDescriptor(description=description + (' (settable at run time)'
                                                          if runtime else ''),
                               read_only=READ_ONLY and not runtime, **ranges)


def declare_float(node: Node, name: str, default: float, low: float, high: float,
                  description: str, runtime: bool = False) -> float:
    """Declare a double parameter with a FloatingPointRange, read-only unless ``runtime``
    (then the node's on-set callback applies a set); return its value."""
    desc = _descriptor(description, runtime, floating_point_range=[
        FloatingPointRange(from_value=float(low), to_value=float(high))])
    return float(node.declare_parameter(name, float(default), desc).value)


def declare_int(node: Node, name: str, default: int, low: int, high: int,
                description: str, runtime: bool = False) -> int:
    desc = _descriptor(description, runtime, integer_range=[
        IntegerRange(from_value=int(low), to_value=int(high), step=1)])
    return int(node.declare_parameter(name, int(default), desc).value)


def declare_choice(node: Node, name: str, default: str, choices: Sequence[str],
                   description: str) -> str:
    value = node.declare_parameter(
        name, default, _descriptor(f"{description} ({', '.join(choices)})")).value
    if value not in choices:
        raise SettingsError(name, value, f"one of {list(choices)}")
    return str(value)


def declare_string(node: Node, name: str, default: str, description: str) -> str:
    return str(node.declare_parameter(name, default, _descriptor(description)).value)


def declare_floats(node: Node, name: str, default: Sequence[float], description: str,
                   length: int | None = None) -> list[float]:
    value = node.declare_parameter(name, [float(v) for v in default],
                                   _descriptor(description)).value
    value = [float(v) for v in value]
    if length is not None and len(value) != length:
        raise SettingsError(name, value, f"a list of {length} numbers")
    return value


class _StopRequest:
    """Signal handler that only records the request (see :func:`run_node`)."""

    def __init__(self) -> None:
        self.requested = False

    def __call__(self, signum, frame) -> None:
        self.requested = True


def run_node(make_node: Callable[[], Node], name: str, args: list[str] | None = None,
             errors: tuple[type[BaseException], ...] = ()) -> int:
    """init, build the node, spin until SIGINT/SIGTERM or until the node sets
    ``finished``, then close it; returns the exit status.

    A bad parameter or setting ends the process with one line naming it (status 2).
    rclpy's own signal handlers shut the context down from another thread, which races
    the executor (seen here: "context is not valid" errors and a segfault when a signal
    arrives early); here the handlers only set a flag, the loop spins in steps of at
    most 0.1 s, and the node's ``close()`` runs while the context is still valid.
    ``errors``: further exception types reported the same way. A node with a
    ``ready_line`` attribute has it printed once it is built.

    A node started by a runner (``KITE_PARENT_PID``, see ``kite_plant.parent_watch.
    ParentWatch``) stops the same way once that runner is gone, also after its
    ``kill -9``, and ends itself hard if it has not stopped within the grace period
    (e.g. stuck in a solve); a runner gone before the node started ends it at once.
    """
    stop = _StopRequest()
    watch = _parent_watch(stop)
    if watch.gone():
        try:   # (stderr is a pipe to the dead parent)
            print(f"{name}: the starting process (PID {watch.parent}) is gone; not starting",
                  file=sys.stderr, flush=True)
        except OSError:
            pass
        return 1
    watch.start()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    executor = SingleThreadedExecutor()
    node = None
    code = 0
    try:
        node = make_node()
        executor.add_node(node)
        ready = getattr(node, 'ready_line', None)
        if ready:
            print(ready, flush=True)
        while (not stop.requested and executor.context.ok()
               and not getattr(node, 'finished', False)):
            executor.spin_once(timeout_sec=0.1)
    except SETTINGS_ERRORS + tuple(errors) as err:
        print(f"{name}: {err}", file=sys.stderr, flush=True)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            close = getattr(node, 'close', None)
            if close is not None and executor.context.ok():
                close()
            code = code or int(getattr(node, 'exit_code', 0))
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        watch.stop()
    if watch.fired:
        print(f"{name}: stopped because its starting process is gone", flush=True)
    return code


def _parent_watch(stop: _StopRequest):
    """A ``ParentWatch`` whose "parent gone" is a stop request to :func:`run_node`'s
    loop."""
    def gone() -> None:
        stop.requested = True
    return ParentWatch(gone, log_path=os.environ.pop(NODE_LOG_ENV, None) or None)


def table_publisher(node: Node, topic: str, qos):
    """A publisher on ``topic`` of the topic table (:mod:`kite_plant.topics`): its
    message type from the table, its name relative, so the node's namespace applies."""
    return node.create_publisher(message_class(topics.TOPIC_TYPES[topic]),
                                 topics.relative(topic), qos)


def table_subscription(node: Node, topic: str, callback, qos):
    """A subscription to ``topic`` of the topic table, as :func:`table_publisher`."""
    return node.create_subscription(message_class(topics.TOPIC_TYPES[topic]),
                                    topics.relative(topic), callback, qos)


def subscriber_nodes(node: Node, topic: str) -> int:
    """How many distinct nodes subscribe to ``topic`` (a node with two subscriptions on
    it, such as a recorder that also takes a volatile publisher's messages, counts once)."""
    return len({(i.node_namespace, i.node_name)
                for i in node.get_subscriptions_info_by_topic(topic)})


def note_refusal(node: Node, guard, reason: str, what: str) -> bool:
    """Count a refused input in ``guard`` (a :class:`kite_plant.guard.InputGuard`) and log
    it as an error the first time and every 100th time; True then (the node says it on
    /diagnostics too, whatever its level was)."""
    guard.refuse(reason, what, time.monotonic())
    n = guard.count(reason)
    if n == 1 or n % 100 == 0:
        node.get_logger().error(f"{what}: refused ({n} so far)")
        return True
    return False


class GuardDiagnostics:
    """A node's :class:`kite_plant.guard.InputGuard` on /diagnostics as the status
    ``name``: published on a change of its level and whenever forced (a refusal logged
    by :func:`note_refusal`, the node's 1 Hz look at its publishers)."""

    def __init__(self, node: Node, guard, name: str, pub) -> None:
        self.node, self.guard, self.name, self.pub = node, guard, name, pub
        self.level = 'OK'

    def publish(self, t: float, force: bool = False) -> None:
        """The guard's status stamped ``t`` [s] (the run's time), if due."""
        level, msg = guard_status(t, self.name, self.guard)
        if force or level != self.level:
            self.level = level
            self.pub.publish(msg)

    def refuse(self, reason: str, what: str, t: float) -> None:
        """Count, log and report a refused input (:func:`note_refusal`)."""
        self.publish(t, force=note_refusal(self.node, self.guard, reason, what))


def note_publishers(node: Node, guard, topics: Sequence[str]) -> None:
    """Tell ``guard`` which nodes publish each of ``topics`` now (more than one is an
    extra publisher it reports)."""
    for topic in topics:
        guard.publishers(topic, [f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                                 for i in node.get_publishers_info_by_topic(topic)])

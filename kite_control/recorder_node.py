"""``kite_recorder``: records topics as raw CDR to a rosbag2 directory (MCAP storage).

Parameters: ``output`` (bag directory, required, must not exist or be empty),
``topics`` (default: the suite's RECORDED_TOPICS; ``/topic:pkg/msg/Type`` for topics
outside the topic table), ``max_chunk_seconds`` (crash-loss bound [s], default 1.0),
``use_sim_time``. The log time of each message is the node clock's now() [ns] (the
simulation time in lock-step). ``main`` prints ``kite_recorder ready`` to stdout once
subscribed; SIGINT and SIGTERM close the bag with its metadata.
"""

from __future__ import annotations

import sys
from typing import Sequence

from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)

from kite_control.recording import (BagWriter, RecordingError, UnknownMessageTypeError,
                                    parse_topic_specs)
from kite_plant.messages import message_class
from kite_plant.params import SettingsError
from kite_plant.ros_params import run_node
from kite_plant.topics import RECORDED_TOPICS

READY_LINE = 'kite_recorder ready'

#: The subscriptions' QoS: reliable, keep last 1000, volatile.
RECORDER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)


def _qos_time(duration) -> QosTime:
    sec, nsec = divmod(int(duration.nanoseconds), 1_000_000_000)
    return QosTime(sec, nsec)


def _policy(enum, policy):
    return enum.__members__.get(policy.name, enum.UNKNOWN)


def rosbags_qos(profile: QoSProfile) -> Qos:
    """rclpy QoSProfile -> rosbags Qos (as rosbag2 stores offered_qos_profiles)."""
    return Qos(history=_policy(QosHistory, profile.history), depth=int(profile.depth),
               reliability=_policy(QosReliability, profile.reliability),
               durability=_policy(QosDurability, profile.durability),
               deadline=_qos_time(profile.deadline), lifespan=_qos_time(profile.lifespan),
               liveliness=_policy(QosLiveliness, profile.liveliness),
               liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


class RecorderNode(Node):
    """Subscribes raw to each topic and writes every message to a :class:`BagWriter`."""

    def __init__(self, **kwargs) -> None:
        super().__init__('kite_recorder', **kwargs)
        output = self.declare_parameter(
            'output', '', ParameterDescriptor(
                type=ParameterType.PARAMETER_STRING,
                description='bag directory to create (must not exist or be empty)')).value
        entries = self.declare_parameter(
            'topics', list(RECORDED_TOPICS), ParameterDescriptor(
                type=ParameterType.PARAMETER_STRING_ARRAY,
                description="topics to record; '/topic:pkg/msg/Type' outside the table")).value
        chunk_s = self.declare_parameter(
            'max_chunk_seconds', 1.0, ParameterDescriptor(
                type=ParameterType.PARAMETER_DOUBLE,
                description='a chunk holds at most this much message time [s]')).value
        if not output:
            raise SettingsError('output', output, 'a non-empty bag directory path')
        if not chunk_s > 0:
            raise SettingsError('max_chunk_seconds', chunk_s, 'a real number > 0')
        topics = parse_topic_specs(entries)
        classes = {}
        for topic, type_name in topics.items():
            try:
                classes[topic] = message_class(type_name)
            except (ImportError, AttributeError, ValueError) as err:
                raise UnknownMessageTypeError(
                    f"topic {topic!r}: message type {type_name!r} cannot be imported "
                    f"({err})") from None

        self._writer = BagWriter(output, topics, max_chunk_seconds=chunk_s,
                                 qos_source=self._offered_qos)
        try:
            for topic, cls in classes.items():
                self.create_subscription(cls, topic, self._callback(topic), RECORDER_QOS,
                                         raw=True)
            # Close chunks also when message time stalls (slow or paused simulation).
            self._flush_timer = self.create_timer(
                chunk_s, self._writer.flush, clock=Clock(clock_type=ClockType.STEADY_TIME))
        except BaseException:
            self._writer.close()
            raise
        self.get_logger().info(f"recording {len(topics)} topics to {output}")

    @property
    def counts(self) -> dict[str, int]:
        """Messages recorded so far per topic."""
        return self._writer.counts

    def _offered_qos(self, topic: str) -> list[Qos]:
        """The QoS profiles offered by the topic's publishers now (none after shutdown)."""
        if not self.context.ok():
            return []
        return [rosbags_qos(info.qos_profile)
                for info in self.get_publishers_info_by_topic(topic)]

    def _callback(self, topic: str):
        writer, clock = self._writer, self.get_clock()

        def record(raw: bytes) -> None:
            writer.write(topic, clock.now().nanoseconds, raw)
        return record

    def close(self) -> dict[str, int]:
        """Close the bag (index, footer, metadata.yaml) and log the count per topic."""
        first = not self._writer.closed
        counts = self._writer.close()
        if first:
            text = ', '.join(f"{topic} {n}" for topic, n in counts.items())
            self.get_logger().info(
                f"closed {self._writer.path}: {sum(counts.values())} messages ({text})")
        return counts

    def destroy_node(self) -> None:
        """Close the bag and destroy the node. If the context is already shut down (e.g.
        by rclpy's signal handlers) /rosout is gone: destroy first, then close and log to
        the console only."""
        if self.context.ok():
            self.close()
            super().destroy_node()
        else:
            super().destroy_node()
            self.close()


def main(args: Sequence[str] | None = None) -> None:
    """Spin the recorder until SIGINT or SIGTERM, then close the bag (see run_node: the
    signal handlers only set a flag, so a signal never interrupts a bag write)."""
    sys.exit(run_node(_make_recorder, 'kite_recorder', list(args) if args else None,
                      errors=(RecordingError,)))


def _make_recorder() -> 'RecorderNode':
    node = RecorderNode()
    node.ready_line = READY_LINE
    return node


if __name__ == '__main__':
    main()

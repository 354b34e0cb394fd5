"""``kite_recorder``: records topics as raw CDR to a rosbag2 directory (MCAP storage).

Parameters: ``output`` (bag directory, required, must not exist or be empty),
``topics`` (default: the suite's RECORDED_TOPICS; ``/topic:pkg/msg/Type`` for topics
outside the topic table), ``max_chunk_seconds`` (crash-loss bound [s], default 1.0),
``durable`` (default true: subscribe transient-local, :data:`kite_plant.ros.qos.RECORDER_QOS`,
so that a recorder started late, e.g. after a crash, receives from each transient-local
publisher's history what it missed; false: volatile, only what is published from now on),
``use_sim_time``. ``main`` prints ``kite_recorder ready`` to stdout once subscribed,
and each topic's first matched publisher is logged (``/kite/state: matched a
publisher``); SIGINT and SIGTERM close the bag with its metadata.

Log times (:func:`log_time_ns`): a message delivered live gets the node clock's now()
[ns] at its arrival (the simulation time in lock-step). A message delivered late (more
than :data:`LATE_NS` after it was published: from a publisher's history) gets the time
it was published instead, never later than now(): its header stamp under
``use_sim_time`` (the suite stamps with the simulation time), else the DDS source
timestamp (wall time, the clock of now()). Under ``use_sim_time`` a message that
arrives before the first /clock (now() = 0; a restarted recorder gets the history
first) is held until the clock runs (at most two ``max_chunk_seconds`` of wall time,
then written at now()). So each topic's log times follow its stamps and a restarted
recorder's bag starts where its history starts.

A durable subscription does not match a volatile publisher (DDS durability: offered
must be at least requested). When one appears (the incompatible-QoS event) the node logs
a warning and adds a volatile companion subscription for that topic; a message that
arrives on both (from the transient-local publishers) is written once.
"""

from __future__ import annotations

import sys
from collections import deque
from typing import Any, Callable, Sequence

from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile
from rclpy.serialization import deserialize_message
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)

from kite_control.bags.writer import (BagWriter, RecordingError, UnknownMessageTypeError,
                                      parse_topic_specs)
from kite_plant.auth import ROLES, Authenticator
from kite_plant.params import SettingsError
from kite_plant.ros import messages
from kite_plant.ros.messages import message_class
from kite_plant.ros.qos import RECORDER_QOS
from kite_plant.ros.runner import run_node
from kite_plant.topics import RECORDED_TOPICS, REFUSED_SUFFIX, SIGNERS_GATED

READY_LINE = 'kite_recorder ready'
#: Logged after a topic's name when its first publisher is matched.
MATCHED_TEXT = 'matched a publisher'

#: The volatile variant of RECORDER_QOS (``durable: false`` and the companion
#: subscriptions of volatile publishers).
VOLATILE_QOS = QoSProfile(history=RECORDER_QOS.history, depth=RECORDER_QOS.depth,
                          reliability=RECORDER_QOS.reliability,
                          durability=DurabilityPolicy.VOLATILE)

#: A message received this long after it was published [ns] came from a publisher's
#: history (live delivery takes about 1 ms, 4 ms p99 under load).
LATE_NS = 100_000_000

#: Message types whose CDR begins with a time (std_msgs/Header or builtin Time).
_STAMP_FIRST = ('std_msgs/Header', 'builtin_interfaces/Time')


def cdr_stamp_ns(raw: bytes | memoryview) -> int | None:
    """The time [ns] in the first 8 bytes after the CDR encapsulation (sec, nanosec) of a
    message whose first field is a Header or a Time; None if too short."""
    data = bytes(raw[:12])
    if len(data) < 12:
        return None
    order = 'little' if data[1] & 1 else 'big'
    sec = int.from_bytes(data[4:8], order, signed=True)
    nanosec = int.from_bytes(data[8:12], order)
    return sec * 1_000_000_000 + nanosec


def is_late(info: dict[str, Any] | None) -> bool:
    """Whether rclpy's message info says the message arrived more than LATE_NS after its
    publication (``received_timestamp`` - ``source_timestamp``, wall time [ns])."""
    return bool(info) and (int(info.get('received_timestamp', 0))
                           - int(info.get('source_timestamp', 0)) > LATE_NS)


def log_time_ns(now_ns: int, info: dict[str, Any] | None, stamp_ns: int | None,
                sim_time: bool, held: bool = False) -> int:
    """The log time [ns] of a message written at now() = ``now_ns`` (see the module
    docstring). ``info``: rclpy's message info (``source_timestamp`` and
    ``received_timestamp``, wall time [ns]); ``stamp_ns``: its header stamp [ns] or None;
    ``held``: it arrived under sim time before the first /clock and was held until now.
    A late (or held) message gets its publication time when that is known and not
    after now: under sim time its stamp (a stamp in another time base, e.g. wall time,
    is later than now and ignored), else the source timestamp."""
    if not (held or is_late(info)):
        return now_ns
    if sim_time:
        published = stamp_ns
    else:
        published = int(info['source_timestamp']) if info else None
    if published is None or not 0 <= published <= now_ns:
        return now_ns
    return published


def _parse_signers(specs: Sequence[str], topics: dict[str, str]) -> dict[str, str]:
    """``['/kite/state:plant', ...]`` -> {topic: role} for the recorded topics."""
    out = {}
    for spec in specs:
        topic, _, role = str(spec).rpartition(':')
        if role not in ROLES or not topic.startswith('/'):
            raise SettingsError('signers', spec, f"'/topic:role' with a role of {list(ROLES)}")
        if topic in topics:
            out[topic] = role
    return out


def _has_stamp(cls: type) -> bool:
    fields = list(cls.get_fields_and_field_types().values())
    return bool(fields) and fields[0] in _STAMP_FIRST


class _Seen:
    """The digests of the last ``size`` messages of a topic (duplicates from a durable
    subscription and its volatile companion)."""

    def __init__(self, size: int) -> None:
        self._order: deque[int] = deque()
        self._set: set[int] = set()
        self._size = size

    def first(self, raw: bytes | memoryview) -> bool:
        """True the first time these bytes are seen (within the window)."""
        key = hash(bytes(raw))
        if key in self._set:
            return False
        self._order.append(key)
        self._set.add(key)
        if len(self._order) > self._size:
            self._set.discard(self._order.popleft())
        return True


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
        self._durable = bool(self.declare_parameter(
            'durable', True, ParameterDescriptor(
                type=ParameterType.PARAMETER_BOOL,
                description='subscribe transient-local: receive the publishers\' history '
                            '(false: volatile)')).value)
        key_file = self.declare_parameter(
            'auth_key_file', '', ParameterDescriptor(
                type=ParameterType.PARAMETER_STRING,
                description="the run's key file: messages on signed topics that fail "
                            "their check go to <topic>/refused ('' = record as they come)")
        ).value
        signer_specs = self.declare_parameter(
            'signers', [f'{t}:{r}' for t, r in SIGNERS_GATED.items()], ParameterDescriptor(
                type=ParameterType.PARAMETER_STRING_ARRAY,
                description="'/topic:role' pairs checked with the key")).value
        self._auth = Authenticator.from_file(key_file) if key_file else None
        self._sim_time = bool(self.get_parameter('use_sim_time').value)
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

        self._signers = _parse_signers(signer_specs, topics) if self._auth else {}
        bag_topics = {**topics, **{t + REFUSED_SUFFIX: topics[t] for t in self._signers}}
        self._writer = BagWriter(output, bag_topics, max_chunk_seconds=chunk_s,
                                 qos_source=self._offered_qos)
        self._refused: dict[str, int] = {}
        self._classes = classes
        self._stamped = {topic: _has_stamp(cls) for topic, cls in classes.items()}
        self._seen: dict[str, _Seen] = {}
        self._late: dict[str, int] = {}
        # Under sim time before the first /clock: (topic, raw, info, stamp) in arrival order
        self._held: list[tuple[str, bytes, dict, int | None]] = []
        self._held_ticks = 0
        self._matched_topics: set[str] = set()
        try:
            for topic, cls in classes.items():
                events = SubscriptionEventCallbacks(
                    matched=lambda event, topic=topic: self._matched(topic, event),
                    incompatible_qos=(lambda event, topic=topic: self._incompatible(topic))
                    if self._durable else None)
                self.create_subscription(
                    cls, topic, self._callback(topic),
                    RECORDER_QOS if self._durable else VOLATILE_QOS, raw=True,
                    event_callbacks=events)
            # Close chunks also when message time stalls (slow or paused simulation).
            self._flush_timer = self.create_timer(
                chunk_s, self._flush, clock=Clock(clock_type=ClockType.STEADY_TIME))
        except BaseException:
            self._writer.close()
            raise
        self.get_logger().info(
            f"recording {len(topics)} topics to {output} "
            f"({'transient-local' if self._durable else 'volatile'} subscriptions)")

    @property
    def counts(self) -> dict[str, int]:
        """Messages recorded so far per topic."""
        return self._writer.counts

    @property
    def late_counts(self) -> dict[str, int]:
        """Messages per topic that arrived late (from the publishers' history)."""
        return dict(self._late)

    def _offered_qos(self, topic: str) -> list[Qos]:
        """The QoS profiles offered by the topic's publishers now (none after shutdown)."""
        if not self.context.ok():
            return []
        return [rosbags_qos(info.qos_profile)
                for info in self.get_publishers_info_by_topic(topic)]

    def _matched(self, topic: str, event) -> None:
        """Log a topic's first matched publisher (``TOPIC: matched a publisher``): from
        then on the recorder receives what it publishes (a volatile subscription nothing
        before; discovery of a busy publisher can take seconds)."""
        if event.current_count > 0 and topic not in self._matched_topics:
            self._matched_topics.add(topic)
            self.get_logger().info(f"{topic}: {MATCHED_TEXT}")

    def _incompatible(self, topic: str) -> None:
        """A volatile publisher on a durable topic: record it through a volatile companion
        subscription (added once per topic)."""
        if topic in self._seen:
            return
        self.get_logger().warning(
            f"{topic}: a volatile publisher does not match the transient-local "
            "subscription; adding a volatile one (its messages have no history)")
        self._seen[topic] = _Seen(4 * RECORDER_QOS.depth)
        self.create_subscription(self._classes[topic], topic, self._callback(topic),
                                 VOLATILE_QOS, raw=True)

    def _write_held(self, now_ns: int) -> None:
        """Write the messages held before the first /clock (at most one flush period)."""
        held, self._held = self._held, []
        for topic, raw, info, stamp in held:
            self._writer.write(topic, log_time_ns(now_ns, info, stamp, True, held=True), raw)

    def _flush(self) -> None:
        """The steady flush timer: close the pending chunk; write the held messages once
        the clock runs, or at the second tick without it (now() = 0)."""
        if self._held and not self._writer.closed:
            now = self.get_clock().now().nanoseconds
            if now > 0 or self._held_ticks >= 1:
                self._held_ticks = 0
                self._write_held(now)
            else:
                self._held_ticks += 1
        self._writer.flush()

    def _callback(self, topic: str) -> Callable[[bytes, dict], None]:
        writer, clock, sim, stamped = (self._writer, self.get_clock(), self._sim_time,
                                       self._stamped[topic])

        def record(raw: bytes, info: dict) -> None:
            seen = self._seen.get(topic)
            if seen is not None and not seen.first(raw):
                return
            stamp = cdr_stamp_ns(raw) if stamped else None
            if is_late(info):
                self._late[topic] = self._late.get(topic, 0) + 1
                if sum(self._late.values()) == 1:
                    self.get_logger().info(f"{topic}: receiving the publishers' history")
            now = clock.now().nanoseconds
            if sim and now <= 0:
                self._held.append((topic, bytes(raw), info, stamp))
                return
            if self._held:
                self._write_held(now)
            writer.write(self._destination(topic, raw), log_time_ns(now, info, stamp, sim),
                         raw)
        return record

    def _destination(self, topic: str, raw: bytes) -> str:
        """``topic``, or ``topic/refused`` for a message that fails its signer's check."""
        role = self._signers.get(topic)
        if role is None or self._auth is None:
            return topic
        msg = deserialize_message(bytes(raw), self._classes[topic])
        if messages.signed_by(msg, self._auth, role, topic):
            return topic
        self._refused[topic] = self._refused.get(topic, 0) + 1
        if self._refused[topic] == 1:
            self.get_logger().warning(f"{topic}: a message without a valid tag of the {role}: "
                                      f"recorded on {topic}{REFUSED_SUFFIX}")
        return topic + REFUSED_SUFFIX

    def close(self) -> dict[str, int]:
        """Close the bag (index, footer, metadata.yaml) and log the count per topic."""
        first = not self._writer.closed
        if first and self._held:
            self._write_held(self.get_clock().now().nanoseconds if self.context.ok() else 0)
        counts = self._writer.close()
        if first:
            text = ', '.join(f"{topic} {n}" for topic, n in counts.items())
            late = (f"; {sum(self._late.values())} of them from the publishers' history"
                    if self._late else '')
            self.get_logger().info(
                f"closed {self._writer.path}: {sum(counts.values())} messages ({text}){late}")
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

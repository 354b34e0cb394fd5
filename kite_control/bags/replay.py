"""Replaying a recorded run: the schedule of raw messages, ROS-free.

A :class:`Recording` is what a rosbag2 directory holds (topics with their types and
offered QoS profiles, every message as raw CDR with its log time). :func:`build_schedule`
turns it into a :class:`Schedule`, the messages to publish with their wall-time offsets
after the start of the playback, following the options of ``ros2 bag play``
(:class:`ReplayOptions`): rate, start offset, topic include/exclude filters and remaps.
:class:`Playback` walks the schedule against a clock, once or in a loop, and gives the
bag time for a synthesised /clock. The node (:mod:`kite_control.nodes.replay_node`) only
publishes what :class:`Playback` says is due.

Times: a message recorded at log time ``t`` [ns] is published ``(t - t0) / rate`` [s]
after the playback starts, where ``t0`` is the bag's first log time plus the start
offset; messages before ``t0`` are skipped. With the same log time, messages keep the
order of the recording.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosReliability

from kite_plant.params import SettingsError, check_real

#: Largest accepted --rate and --clock frequency.
MAX_RATE = 1e4
MAX_CLOCK_HZ = 1e4
#: ros2 bag play's default /clock frequency [Hz].
DEFAULT_CLOCK_HZ = 40.0
#: Shortest loop period [s] (a schedule whose messages all share one log time).
MIN_LOOP_PERIOD_S = 1e-3
#: Depth of the replay publishers when the recorded offers do not say (the suite's depth).
DEFAULT_DEPTH = 1000
CLOCK_TOPIC = '/clock'

_TOPIC_NAME = re.compile(r'^(/[A-Za-z_][A-Za-z0-9_]*)+$')


class RecordingReadError(Exception):
    """The bag cannot be opened or read."""


@dataclass(frozen=True)
class TopicInfo:
    """One recorded topic: name, type (``pkg/msg/Type``), offered QoS profiles of its
    publishers, message count and RIHS01 type hash ('' if the bag has none)."""

    name: str
    type_name: str
    offered_qos: tuple[Qos, ...] = ()
    count: int = 0
    type_hash: str = ''


@dataclass(frozen=True)
class BagMessage:
    """One recorded message: log time [ns], recorded topic, raw CDR bytes."""

    log_time_ns: int
    topic: str
    raw: bytes


@dataclass(frozen=True)
class Recording:
    """The content of a rosbag2 directory. ``messages`` are in log-time order (ties in
    the order of the file); ``start_ns`` / ``end_ns``: first and last log time [ns]."""

    path: Path
    topics: dict[str, TopicInfo]
    messages: tuple[BagMessage, ...]

    @property
    def start_ns(self) -> int:
        return self.messages[0].log_time_ns if self.messages else 0

    @property
    def end_ns(self) -> int:
        return self.messages[-1].log_time_ns if self.messages else 0

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9


def load_recording(path: str | os.PathLike[str]) -> Recording:
    """Read every message of a rosbag2 directory (raw, not decoded).

    Raises RecordingReadError with a one-line reason (no such path, no metadata.yaml:
    not a bag or a killed recording to recover first, unreadable file)."""
    path = Path(path)
    if not path.exists():
        raise RecordingReadError(f"bag {str(path)!r} does not exist")
    if not (path / 'metadata.yaml').is_file():
        hint = (" (a killed recording? run 'kite-bag recover' first)"
                if path.is_dir() and any(path.glob('*.mcap')) else '')
        raise RecordingReadError(
            f"{str(path)!r} is not a rosbag2 directory: no metadata.yaml{hint}")
    topics: dict[str, TopicInfo] = {}
    messages: list[BagMessage] = []
    try:
        with AnyReader([path]) as reader:
            for c in reader.connections:
                qos = tuple(getattr(c.ext, 'offered_qos_profiles', ()) or ())
                old = topics.get(c.topic)
                if old is not None:
                    qos = old.offered_qos + qos
                topics[c.topic] = TopicInfo(c.topic, c.msgtype, qos,
                                            (old.count if old else 0) + c.msgcount,
                                            c.digest if c.digest.startswith('RIHS01_') else '')
            for c, t_ns, raw in reader.messages():
                messages.append(BagMessage(int(t_ns), c.topic, bytes(raw)))
    except (AnyReaderError, OSError, ValueError) as err:
        raise RecordingReadError(f"cannot read bag {str(path)!r}: {err}") from err
    # AnyReader merges in log-time order; a stable sort keeps ties in file order.
    messages.sort(key=lambda m: m.log_time_ns)
    return Recording(path, topics, tuple(messages))


# ----------------------------------------------------------------------------- options

def parse_remap(text: str) -> tuple[str, str]:
    """``'/old:=/new'`` -> ('/old', '/new'); raises SettingsError naming --remap."""
    old, sep, new = text.partition(':=')
    if not sep or not _valid_topic(old) or not _valid_topic(new):
        raise SettingsError('--remap', text, "'/old:=/new' with absolute topic names")
    return old, new


def _valid_topic(name: str) -> bool:
    return bool(_TOPIC_NAME.match(name))


@dataclass(frozen=True)
class ReplayOptions:
    """Options of a replay (as ``ros2 bag play``), validated at construction.

    rate: playback speed factor (0, 1e4]; start_offset: bag time skipped [s] >= 0;
    loop: replay forever; topics: recorded topics to play (empty: all); exclude_topics:
    recorded topics not to play; remaps: {recorded topic: published topic};
    clock_hz: publish /clock from the bag time at this rate [Hz] (None: no /clock).
    """

    rate: float = 1.0
    start_offset: float = 0.0
    loop: bool = False
    topics: tuple[str, ...] = ()
    exclude_topics: tuple[str, ...] = ()
    remaps: Mapping[str, str] = field(default_factory=dict)
    clock_hz: float | None = None

    def __post_init__(self) -> None:
        check_real('--rate', self.rate, 0.0, MAX_RATE, low_open=True)
        check_real('--start-offset', self.start_offset, 0.0, 1e12)
        if self.clock_hz is not None:
            check_real('--clock', self.clock_hz, 0.0, MAX_CLOCK_HZ, low_open=True)
        for name, entries in (('--topics', self.topics),
                              ('--exclude-topics', self.exclude_topics)):
            for topic in entries:
                if not _valid_topic(topic):
                    raise SettingsError(name, topic, 'absolute topic names such as /kite/state')
        for old, new in self.remaps.items():
            if not _valid_topic(old) or not _valid_topic(new):
                raise SettingsError('--remap', f'{old}:={new}',
                                    "'/old:=/new' with absolute topic names")


# ----------------------------------------------------------------------------- schedule

@dataclass(frozen=True)
class ScheduledMessage:
    """A message to publish ``offset_s`` [s] after the playback starts, on ``topic``
    (the published name, after remapping)."""

    offset_s: float
    topic: str
    raw: bytes
    log_time_ns: int


@dataclass(frozen=True)
class OutputTopic:
    """A topic the replay publishes: published name, type, the offered QoS profiles of
    the recorded topics that map to it, and those recorded names."""

    name: str
    type_name: str
    offered_qos: tuple[Qos, ...]
    sources: tuple[str, ...]


@dataclass(frozen=True)
class Schedule:
    """The messages of one pass in publishing order.

    ``start_ns``: the bag time at offset 0 [ns]; ``period_s``: the wall time of one pass
    [s] (a loop starts the next pass then); ``rate``: the speed factor."""

    messages: tuple[ScheduledMessage, ...]
    topics: dict[str, OutputTopic]
    start_ns: int
    period_s: float
    rate: float

    def counts(self) -> dict[str, int]:
        """Messages per published topic in one pass (every topic, 0 when none)."""
        out = dict.fromkeys(self.topics, 0)
        for m in self.messages:
            out[m.topic] += 1
        return out


def _check_known(option: str, names: Iterable[str], known: Mapping[str, object]) -> None:
    for name in names:
        if name not in known:
            raise SettingsError(option, name, f"a topic of the bag {sorted(known)}")


def build_schedule(recording: Recording, options: ReplayOptions) -> Schedule:
    """The schedule of ``recording`` under ``options``. Raises SettingsError for a
    filter or remap naming a topic that is not in the bag, a start offset past the
    bag's end, or two recorded topics of different types remapped onto one name.

    With ``clock_hz`` set, a recorded /clock is not replayed (the replay publishes its
    own)."""
    known = recording.topics
    _check_known('--topics', options.topics, known)
    _check_known('--exclude-topics', options.exclude_topics, known)
    _check_known('--remap', options.remaps, known)
    duration = recording.duration_s
    if options.start_offset > duration:
        raise SettingsError('--start-offset', options.start_offset,
                            f"a real number in [0, {duration:g}] (the bag's length in s)")
    selected = [t for t in known if (not options.topics or t in options.topics)
                and t not in options.exclude_topics
                and not (options.clock_hz is not None and t == CLOCK_TOPIC)]
    outputs: dict[str, OutputTopic] = {}
    name_of: dict[str, str] = {}
    for recorded in selected:
        info = known[recorded]
        name = options.remaps.get(recorded, recorded)
        if options.clock_hz is not None and name == CLOCK_TOPIC:
            raise SettingsError('--remap', f'{recorded}:={name}',
                                'a target other than /clock when --clock is given')
        old = outputs.get(name)
        if old is not None and old.type_name != info.type_name:
            raise SettingsError('--remap', f'{recorded}:={name}',
                                f"a topic not already carrying {old.type_name} "
                                f"(from {', '.join(old.sources)})")
        outputs[name] = OutputTopic(
            name, info.type_name, (old.offered_qos if old else ()) + info.offered_qos,
            (old.sources if old else ()) + (recorded,))
        name_of[recorded] = name
    start_ns = recording.start_ns + int(round(options.start_offset * 1e9))
    rate = float(options.rate)
    scheduled = tuple(
        ScheduledMessage((m.log_time_ns - start_ns) * 1e-9 / rate, name_of[m.topic], m.raw,
                         m.log_time_ns)
        for m in recording.messages if m.topic in name_of and m.log_time_ns >= start_ns)
    last_ns = max(recording.end_ns, start_ns)
    period = max((last_ns - start_ns) * 1e-9 / rate, MIN_LOOP_PERIOD_S)
    return Schedule(scheduled, outputs, start_ns, period, rate)


# ----------------------------------------------------------------------------- playback

class Playback:
    """Walks a schedule against elapsed wall time [s] since the start of the playback.

    ``pop_due(elapsed)`` returns the messages due by then (in order) and advances;
    ``next_due()`` is the elapsed time of the next message (None when finished: never
    with ``loop`` unless the schedule is empty). ``bag_time_ns(elapsed)`` is the bag
    time that the elapsed wall time corresponds to, ``clock_ns(elapsed)`` the value to
    publish on /clock."""

    def __init__(self, schedule: Schedule, loop: bool = False) -> None:
        self.schedule = schedule
        self.loop = bool(loop)
        self._index = 0
        self._pass = 0
        self.published: dict[str, int] = dict.fromkeys(schedule.topics, 0)

    @property
    def passes(self) -> int:
        """Passes over the schedule completed so far."""
        n = len(self.schedule.messages)
        return self._pass + (1 if n and self._index >= n else 0)

    @property
    def finished(self) -> bool:
        return self.next_due() is None

    def next_due(self) -> float | None:
        messages = self.schedule.messages
        if not messages:
            return None
        if self._index >= len(messages):
            if not self.loop:
                return None
            self._index = 0
            self._pass += 1
        return self._pass * self.schedule.period_s + messages[self._index].offset_s

    def pop_due(self, elapsed: float) -> list[ScheduledMessage]:
        due: list[ScheduledMessage] = []
        while True:
            t = self.next_due()
            if t is None or t > elapsed:
                return due
            message = self.schedule.messages[self._index]
            self._index += 1
            self.published[message.topic] += 1
            due.append(message)

    def bag_time_ns(self, elapsed: float) -> int:
        period = self.schedule.period_s
        if elapsed <= 0.0:
            within = 0.0
        elif self.loop:
            within = math.fmod(elapsed, period)
        else:
            within = min(elapsed, period)
        return self.schedule.start_ns + int(round(within * self.schedule.rate * 1e9))

    def clock_ns(self, elapsed: float) -> int:
        """The /clock value at ``elapsed``: :meth:`bag_time_ns`, but never past the log
        time of the next message of the same pass, so that a subscriber's clock never
        runs ahead of a message still to come."""
        value = self.bag_time_ns(elapsed)
        due = self.next_due()
        if due is None:
            return value
        same_pass = not self.loop or self._pass == int(max(elapsed, 0.0) // self.schedule.period_s)
        if same_pass:
            value = min(value, self.schedule.messages[self._index].log_time_ns)
        return value


# ----------------------------------------------------------------------------- QoS

@dataclass(frozen=True)
class ReplayQos:
    """The QoS a replay publisher offers, adapted from the recorded offers the way
    rosbag2's player does: reliable only if every recorded publisher was reliable,
    transient local only if every one was; keep last with the largest recorded depth
    (DEFAULT_DEPTH when the offers carry none, as endpoint discovery reports depth 0);
    deadline, lifespan and liveliness lease [ns] only when every offer agrees on a finite
    value (0: the default)."""

    reliable: bool = True
    transient_local: bool = False
    depth: int = DEFAULT_DEPTH
    deadline_ns: int = 0
    lifespan_ns: int = 0
    liveliness_lease_ns: int = 0


def _finite_ns(t) -> int:
    """A recorded QoS duration in ns; 0 for 'infinite' (rmw's and rosbag2's forms)."""
    sec, nsec = int(t.sec), int(t.nsec)
    if sec >= 2147483647 or sec * 1_000_000_000 + nsec >= 2 ** 63 - 1:
        return 0
    return max(0, sec * 1_000_000_000 + nsec)


def adapt_qos(offers: Sequence[Qos]) -> ReplayQos:
    """The :class:`ReplayQos` of a topic from its recorded offered profiles."""
    if not offers:
        return ReplayQos()
    reliable = all(q.reliability == QosReliability.RELIABLE for q in offers)
    transient = all(q.durability == QosDurability.TRANSIENT_LOCAL for q in offers)
    depths = [int(q.depth) for q in offers if q.history == QosHistory.KEEP_LAST and q.depth > 0]
    depth = max(depths) if depths else DEFAULT_DEPTH

    def agreed(attr: str) -> int:
        values = {_finite_ns(getattr(q, attr)) for q in offers}
        return values.pop() if len(values) == 1 else 0
    return ReplayQos(reliable, transient, depth, agreed('deadline'), agreed('lifespan'),
                     agreed('liveliness_lease_duration'))

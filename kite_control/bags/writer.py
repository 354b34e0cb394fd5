"""Recording of raw CDR messages to a rosbag2 directory (metadata.yaml + one .mcap). ROS-free.

:class:`BagWriter` wraps the rosbags 0.11.9 writer (rosbag2 format version 9, MCAP
storage) and bounds what a crash can lose:

- rosbags keeps messages in an in-memory chunk until it exceeds 1 MiB and writes the
  chunk index, the summary and ``metadata.yaml`` only at close. Here a chunk is closed
  when the next message is ``max_chunk_seconds`` of message time newer than the chunk's
  first one, when it holds ``max_chunk_bytes``, or on :meth:`BagWriter.flush`; each
  closed chunk is flushed to the operating system at once (``fsync=True`` also syncs
  it to disk). After a SIGKILL the file therefore holds every message older than about
  ``max_chunk_seconds`` before the last one.
- Schemas and channels are written outside chunks, straight to the file, when a topic
  gets its first message, so a killed recording still carries its message definitions.
- Each channel's metadata holds ``offered_qos_profiles`` and ``topic_type_hash`` (the
  RIHS01 type description hash), as rosbag2 Jazzy's MCAP storage writes them;
  metadata.yaml holds the same hash as ``type_description_hash``.

:func:`kite_control.bags.recover.recover` turns such a killed recording (no footer, no
metadata.yaml) back into a valid rosbag2 directory with every message of the complete
chunks.

Topics are connected lazily, on their first message, so that the offered QoS profiles
of the publishers (``qos_source``) are known; topics without messages are added at
close with message count 0.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from types import TracebackType
from typing import cast

from rosbags.interfaces import (Connection, ConnectionExtRosbag2, MessageDefinitionFormat, Qos,
                                QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime)
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.rosbag2.storage_mcap import (Channel, McapWriter, Schema, write_channel, write_schema,
                                          write_string)
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from kite_plant.topics import TOPIC_TYPES, table_name

#: rosbag2 metadata format version written.
BAG_VERSION = 9
#: The ROS distribution named in metadata.yaml.
ROS_DISTRO = 'jazzy'
#: rosbags' own chunk size limit (a chunk is closed once it exceeds this) [bytes].
ROSBAGS_CHUNK_BYTES = 2 ** 20
MCAP_MAGIC = b'\x89MCAP0\r\n'

#: The QoS the suite's topics are published with, recorded when a topic has no
#: publisher to ask (reliable, volatile, keep last 1000).
DEFAULT_QOS = Qos(
    history=QosHistory.KEEP_LAST, depth=1000, reliability=QosReliability.RELIABLE,
    durability=QosDurability.VOLATILE, deadline=QosTime(0, 0), lifespan=QosTime(0, 0),
    liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=QosTime(0, 0),
    avoid_ros_namespace_conventions=False)

QosSource = Callable[[str], Sequence[Qos]]


class RecordingError(Exception):
    """Base class of the errors of this module."""


class OutputExistsError(RecordingError):
    """The output path exists and is not an empty directory."""

    def __init__(self, path: Path) -> None:
        self.path = path
        super().__init__(f"bag output {str(path)!r} exists and is not an empty directory; "
                         "choose a new path or remove it")


class OutputNotWritableError(RecordingError):
    """The output directory cannot be created or written."""

    def __init__(self, path: Path, reason: str) -> None:
        self.path = path
        super().__init__(f"cannot write bag output {str(path)!r}: {reason}")


class UnknownTopicError(RecordingError):
    """A message for a topic that the bag was not opened with, or an unparsable topic entry."""


class UnknownMessageTypeError(RecordingError):
    """A message type that the type store has no definition for."""


class RecoveryError(RecordingError):
    """A bag directory cannot be recovered."""


class RecoveryWriteError(RecoveryError):
    """The recovered bag could not be written (e.g. a full disk); the bag is unchanged."""


def parse_topic_specs(entries: Iterable[str],
                      known: Mapping[str, str] = TOPIC_TYPES) -> dict[str, str]:
    """``['/kite/state', '/other:std_msgs/msg/Float64']`` -> {topic: type name}.

    A plain entry must be a topic of ``known`` (the topic table), also under a namespace
    (``/boat1/kite/state``); ``topic:type`` gives
    the type of any other topic. Raises UnknownTopicError naming the entry.
    """
    topics: dict[str, str] = {}
    for entry in entries:
        topic, sep, type_name = entry.strip().partition(':')
        if not topic.startswith('/') or (sep and not type_name):
            raise UnknownTopicError(
                f"topic entry {entry!r} is invalid: expected '/topic' or '/topic:pkg/msg/Type'")
        if not sep:
            name = table_name(topic, known)
            if name is None:
                raise UnknownTopicError(
                    f"topic {topic!r} is not in the topic table {sorted(known)} (nor one of "
                    f"its topics under a namespace); give its type as '{topic}:pkg/msg/Type'")
            type_name = known[name]
        if type_name.count('/') != 2:
            raise UnknownTopicError(
                f"topic entry {entry!r}: type {type_name!r} is not of the form pkg/msg/Type")
        if topics.get(topic, type_name) != type_name:
            raise UnknownTopicError(f"topic {topic!r} is given twice with different types")
        topics[topic] = type_name
    if not topics:
        raise UnknownTopicError('no topics to record')
    return topics


class _BoundedMcapWriter(McapWriter):
    """rosbags' MCAP storage with chunks bounded in message time and size, flushed to
    the file when closed, and schemas/channels written outside chunks."""

    max_chunk_ns: int = 1_000_000_000
    max_chunk_bytes: int = ROSBAGS_CHUNK_BYTES
    fsync: bool = False

    def add_msgtype(self, connection: Connection) -> None:
        fmt = 'ros2msg' if connection.msgdef.format == MessageDefinitionFormat.MSG else 'ros2idl'
        self.schemas.append(Schema(len(self.schemas) + 1, connection.msgtype, fmt,
                                   connection.msgdef.data))
        write_schema(self.bio, self.schemas[-1])
        self.bio.flush()

    def add_connection(self, connection: Connection, offered_qos_profiles: str) -> None:
        # rosbag2 Jazzy's MCAP storage writes both keys (rosbags 0.11.9 only the first).
        metadata = BytesIO()
        write_string(metadata, 'offered_qos_profiles')
        write_string(metadata, offered_qos_profiles)
        write_string(metadata, 'topic_type_hash')
        write_string(metadata, connection.digest)
        ext = cast(ConnectionExtRosbag2, connection.ext)
        self.channels.append(Channel(connection.id, connection.msgtype, connection.topic,
                                     ext.serialization_format, metadata.getvalue()))
        self.channel_stats[connection.id] = 0
        write_channel(self.bio, self.channels[-1], self.schemas)
        self.bio.flush()

    def write(self, connection: Connection, timestamp: int, data: bytes | memoryview) -> None:
        if self.chunk.msgs and timestamp - self.chunk.message_start_time >= self.max_chunk_ns:
            self.close_chunk()
        super().write(connection, timestamp, data)
        if self.chunk.msgs and self.chunk.bio.tell() >= self.max_chunk_bytes:
            self.close_chunk()

    def close_chunk(self) -> None:
        super().close_chunk()
        self.bio.flush()
        if self.fsync:
            os.fsync(self.bio.fileno())

    def flush(self) -> None:
        """Close the pending chunk if it holds messages."""
        if self.chunk.msgs:
            self.close_chunk()


class _BoundedWriter(Writer):
    STORAGE_PLUGINS = {StoragePlugin.MCAP: _BoundedMcapWriter}


@dataclass
class _Topic:
    name: str
    type_name: str
    msgdef: str
    rihs01: str
    connection: Connection | None = None
    count: int = 0


class BagWriter:
    """Writes raw CDR messages to a new rosbag2 directory ``path`` (MCAP storage).

    ``topics``: {topic: type name}, e.g. ``{'/kite/state': 'sensor_msgs/msg/JointState'}``.
    ``typestore``: message definitions (default: ROS 2 Jazzy). ``qos_source(topic)``
    gives the offered QoS profiles of a topic when it is connected (first message or
    close); an empty answer or an error records ``default_qos``. A chunk holds at most
    ``max_chunk_seconds`` [s] of message time and about ``max_chunk_bytes`` [bytes]
    (rosbags closes chunks above 1 MiB regardless).

    Opens at construction; use as a context manager or call :meth:`close`. Unlike the
    rosbags writer, an exception inside the ``with`` block still closes the bag with
    index and metadata, so that what was recorded stays readable.
    """

    def __init__(self, path: str | os.PathLike[str], topics: Mapping[str, str], *,
                 max_chunk_seconds: float = 1.0, max_chunk_bytes: int = ROSBAGS_CHUNK_BYTES,
                 typestore: Typestore | None = None, qos_source: QosSource | None = None,
                 default_qos: Sequence[Qos] = (DEFAULT_QOS,), fsync: bool = False) -> None:
        self.path = Path(path)
        if not max_chunk_seconds > 0:
            raise ValueError(f"max_chunk_seconds = {max_chunk_seconds!r} must be > 0 s")
        if not max_chunk_bytes > 0:
            raise ValueError(f"max_chunk_bytes = {max_chunk_bytes!r} must be > 0 bytes")
        self._store = typestore if typestore is not None else get_typestore(Stores.ROS2_JAZZY)
        self._topics: dict[str, _Topic] = {}
        for topic, type_name in topics.items():
            self._declare(topic, type_name)
        self._qos_source = qos_source
        self._default_qos = list(default_qos)

        _prepare_output(self.path)
        self._writer = _BoundedWriter(self.path, version=BAG_VERSION,
                                      storage_plugin=StoragePlugin.MCAP)
        try:
            self._writer.open()
        except (OSError, WriterError) as err:
            raise OutputNotWritableError(self.path, str(err)) from err
        storage = cast('_BoundedMcapWriter', self._writer.storage)
        storage.max_chunk_ns = int(round(max_chunk_seconds * 1e9))
        storage.max_chunk_bytes = int(max_chunk_bytes)
        storage.fsync = fsync
        self._storage = storage
        self._closed = False

    @property
    def mcap_path(self) -> Path:
        """The .mcap file inside the bag directory."""
        return self._storage.path

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic (every topic of the bag, 0 when none)."""
        return {name: t.count for name, t in self._topics.items()}

    def _declare(self, topic: str, type_name: str) -> None:
        if type_name not in self._store.fielddefs:
            raise UnknownMessageTypeError(
                f"topic {topic!r}: message type {type_name!r} is not in the type store")
        msgdef, _ = self._store.generate_msgdef(type_name, ros_version=2)
        self._topics[topic] = _Topic(topic, type_name, msgdef,
                                     self._store.hash_rihs01(type_name))

    def add_topic(self, topic: str, type_name: str) -> None:
        """Declare one more topic (no-op if declared with the same type)."""
        if self._closed:
            raise RecordingError(f"bag {str(self.path)!r} is closed")
        if topic in self._topics:
            if self._topics[topic].type_name != type_name:
                raise UnknownTopicError(
                    f"topic {topic!r} is declared as {self._topics[topic].type_name!r}, "
                    f"not {type_name!r}")
            return
        self._declare(topic, type_name)

    def _connect(self, topic: _Topic) -> Connection:
        qos: list[Qos] = []
        if self._qos_source is not None:
            try:
                qos = list(self._qos_source(topic.name))
            except Exception:  # noqa: BLE001 - a failed QoS lookup must not lose the bag
                qos = []
        topic.connection = self._writer.add_connection(
            topic.name, topic.type_name, msgdef=topic.msgdef, rihs01=topic.rihs01,
            offered_qos_profiles=qos or self._default_qos)
        return topic.connection

    def write(self, topic: str, t_ns: int, raw: bytes | memoryview) -> None:
        """Write one serialized (CDR) message with log time ``t_ns`` [ns]."""
        if self._closed:
            raise RecordingError(f"bag {str(self.path)!r} is closed")
        try:
            entry = self._topics[topic]
        except KeyError:
            raise UnknownTopicError(
                f"topic {topic!r} is not one of the bag's topics {sorted(self._topics)}") from None
        connection = entry.connection or self._connect(entry)
        self._writer.write(connection, int(t_ns), raw)
        entry.count += 1

    def flush(self) -> None:
        """Close the pending chunk (if it holds messages) and hand it to the OS."""
        if not self._closed:
            self._storage.flush()

    def close(self) -> dict[str, int]:
        """Write the remaining chunk, index, footer and metadata.yaml; returns the counts.

        Idempotent."""
        if not self._closed:
            self._closed = True
            try:
                for entry in self._topics.values():
                    if entry.connection is None:
                        self._connect(entry)
                self._writer.close()
            except BaseException:
                self._writer.abort()
                raise
            _set_ros_distro(self.path / 'metadata.yaml')
        return self.counts

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _set_ros_distro(metadata: Path) -> None:
    """rosbags writes ``ros_distro: rosbags``; rosbag2 writes the distribution the bag was
    recorded with, which ``ros2 bag info`` shows: here Jazzy."""
    text = metadata.read_text(encoding='utf-8')
    fixed = text.replace('ros_distro: rosbags\n', f'ros_distro: {ROS_DISTRO}\n')
    if fixed != text:
        metadata.write_text(fixed, encoding='utf-8')


def _prepare_output(path: Path) -> None:
    """Refuse an existing non-empty path; remove an empty directory (rosbags creates it)."""
    if path.is_dir() and not path.is_symlink():
        if any(path.iterdir()):
            raise OutputExistsError(path)
        try:
            path.rmdir()
        except OSError as err:
            raise OutputNotWritableError(path, err.strerror or str(err)) from err
    elif path.exists() or path.is_symlink():
        raise OutputExistsError(path)


# ----------------------------------------------------------------------------- recovery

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

:func:`recover` turns such a killed recording (no footer, no metadata.yaml) back into a
valid rosbag2 directory with every message of the complete chunks.

Topics are connected lazily, on their first message, so that the offered QoS profiles
of the publishers (``qos_source``) are known; topics without messages are added at
close with message count 0.
"""

from __future__ import annotations

import os
import shutil
import struct
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, cast

import yaml
from mcap.exceptions import McapError
from mcap.records import Channel as McapChannel
from mcap.records import Message as McapMessage
from mcap.records import Schema as McapSchema
from mcap.stream_reader import StreamReader
from rosbags.interfaces import (Connection, ConnectionExtRosbag2, MessageDefinitionFormat, Qos,
                                QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)
from rosbags.rosbag2 import Reader as Rosbag2Reader
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.rosbag2.metadata import parse_qos
from rosbags.rosbag2.storage_mcap import (Channel, McapWriter, Schema, write_channel,
                                          write_schema, write_string)
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from kite_plant.topics import TOPIC_TYPES

#: rosbag2 metadata format version written.
BAG_VERSION = 9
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

    A plain entry must be a topic of ``known`` (the topic table); ``topic:type`` gives
    the type of any other topic. Raises UnknownTopicError naming the entry.
    """
    topics: dict[str, str] = {}
    for entry in entries:
        topic, sep, type_name = entry.strip().partition(':')
        if not topic.startswith('/') or (sep and not type_name):
            raise UnknownTopicError(
                f"topic entry {entry!r} is invalid: expected '/topic' or '/topic:pkg/msg/Type'")
        if not sep:
            if topic not in known:
                raise UnknownTopicError(
                    f"topic {topic!r} is not in the topic table {sorted(known)}; "
                    f"give its type as '{topic}:pkg/msg/Type'")
            type_name = known[topic]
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
        return self.counts

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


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

@dataclass
class RecoveryReport:
    """What :func:`recover` did.

    ``intact``: the bag had a readable metadata.yaml and a complete, readable .mcap,
    nothing was changed. ``damage``: what was wrong otherwise. ``counts``: messages
    kept per topic. ``truncated_bytes``: bytes after the last complete record (dropped).
    ``original``: where the damaged file was kept (None if removed or intact);
    ``original_metadata``: where the bag's own metadata.yaml was kept.
    """

    bag_dir: Path
    intact: bool
    counts: dict[str, int] = field(default_factory=dict)
    truncated_bytes: int = 0
    original: Path | None = None
    damage: str = ''
    original_metadata: Path | None = None

    @property
    def messages(self) -> int:
        return sum(self.counts.values())


def _types_from_schema(schema: McapSchema) -> dict:
    """Parse trees of a ros2msg / ros2idl schema (with its concatenated dependencies)."""
    text = schema.data.decode()
    if schema.encoding == 'ros2msg':
        return dict(get_types_from_msg(text, schema.name))
    if schema.encoding in ('ros2idl', 'omgidl'):
        sep = '=' * 80 + '\n'
        types: dict = {}
        if text.startswith(f'{sep}IDL: '):
            for part in text.split(sep)[1:]:
                types.update(get_types_from_idl(part.split('\n', 1)[1]))
        else:
            types.update(get_types_from_idl(text))
        return types
    raise RecoveryError(f"schema {schema.name!r} has unsupported encoding {schema.encoding!r}")


def _has_footer(mcap_file: Path) -> bool:
    size = mcap_file.stat().st_size
    if size < 2 * len(MCAP_MAGIC):
        return False
    with mcap_file.open('rb') as f:
        f.seek(-len(MCAP_MAGIC), os.SEEK_END)
        return f.read() == MCAP_MAGIC


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


def _metadata_problem(bag_dir: Path, source: Path) -> str | None:
    """Why ``bag_dir/metadata.yaml`` is not readable rosbag2 metadata of ``source``."""
    path = bag_dir / 'metadata.yaml'
    try:
        data = yaml.safe_load(path.read_text(encoding='utf-8'))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        return f'metadata.yaml is unreadable ({_first_line(err)})'
    info = data.get('rosbag2_bagfile_information') if isinstance(data, dict) else None
    if not isinstance(info, dict):
        return 'metadata.yaml is not rosbag2 metadata (no rosbag2_bagfile_information)'
    try:
        Rosbag2Reader(bag_dir)
    except Exception as err:  # (rosbags: ReaderError, and KeyError etc. on odd fields)
        return f'metadata.yaml is not readable rosbag2 metadata ({_first_line(err)})'
    if source.name not in (info.get('relative_file_paths') or []):
        return f'metadata.yaml does not list {source.name}'
    return None


def _mcap_problem(source: Path) -> str | None:
    """Why ``source`` is not a complete, readable MCAP file (every record, CRCs)."""
    if not _has_footer(source):
        return f'{source.name} lacks its end (a killed recording?)'
    try:
        with source.open('rb') as f:
            for _ in StreamReader(f, validate_crcs=True).records:
                pass
    except Exception as err:  # (any decoding error: the file is not readable whole)
        return f'{source.name} is unreadable ({_first_line(err)})'
    return None


def bag_damage(bag_dir: Path, source: Path) -> str | None:
    """What is wrong with a bag (None: intact)."""
    if not (bag_dir / 'metadata.yaml').exists():
        return 'no metadata.yaml'
    return _mcap_problem(source) or _metadata_problem(bag_dir, source)


class _CountingReader:
    """Binary reader that counts the bytes read (the offset of the stream)."""

    def __init__(self, f: BinaryIO) -> None:
        self._f = f
        self.pos = 0

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self.pos += len(data)
        return data


#: What a linear read of a torn MCAP file raises at the tear.
_TORN = (McapError, struct.error, ValueError)


def recover(bag_dir: str | os.PathLike[str], *, keep_original: bool = True,
            max_chunk_seconds: float = 1.0) -> RecoveryReport:
    """Rebuild a valid rosbag2 directory from a recording whose .mcap lacks its end.

    The .mcap is read linearly; every message of a complete chunk (or complete
    unchunked record) is kept, the torn tail is dropped. The schemas in the file give
    the message types; the channels give topics and offered QoS. The rebuilt
    ``<dir>.mcap`` and ``metadata.yaml`` replace the damaged file, which is kept as
    ``<file>.truncated`` unless ``keep_original`` is false. A bag with metadata.yaml and
    a complete .mcap is left alone (``intact=True``). Raises RecoveryError.
    """
    bag_dir = Path(bag_dir)
    if not bag_dir.is_dir():
        raise RecoveryError(f"bag directory {str(bag_dir)!r} does not exist")
    files = sorted(bag_dir.glob('*.mcap'))
    if len(files) != 1:
        raise RecoveryError(f"bag directory {str(bag_dir)!r} must hold exactly one .mcap file, "
                            f"found {[f.name for f in files]}")
    source = files[0]
    damage = bag_damage(bag_dir, source)
    if damage is None:
        return RecoveryReport(bag_dir, intact=True)

    work = bag_dir / '.recover'
    shutil.rmtree(work, ignore_errors=True)
    rebuilt_dir = work / bag_dir.name
    try:
        work.mkdir()
        complete, counts = _rebuild(source, rebuilt_dir, max_chunk_seconds)
        truncated_bytes = source.stat().st_size - complete if complete >= 0 else 0
    except (OSError, OutputNotWritableError, WriterError) as err:
        shutil.rmtree(work, ignore_errors=True)
        reason = getattr(err, 'strerror', None) or _first_line(err)
        raise RecoveryWriteError(
            f"cannot write the recovered bag next to {str(source)!r}: {reason}; "
            "the bag is left as it was") from err
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    original, old_metadata = _swap_in(bag_dir, source, rebuilt_dir, keep_original,
                                      torn=complete >= 0)
    shutil.rmtree(work, ignore_errors=True)
    return RecoveryReport(bag_dir, intact=False, counts=counts,
                          truncated_bytes=truncated_bytes, original=original, damage=damage,
                          original_metadata=old_metadata)


def _rebuild(source: Path, rebuilt_dir: Path, max_chunk_seconds: float
             ) -> tuple[int, dict[str, int]]:
    """Rewrite the readable records of ``source`` into the bag ``rebuilt_dir``."""
    with source.open('rb') as f:
        counting = _CountingReader(f)
        records = StreamReader(cast('BinaryIO', counting), skip_magic=False,
                               validate_crcs=True).records
        try:
            next(records)  # the header record
        except _TORN as err:
            raise RecoveryError(f"{str(source)!r} is not an MCAP file: {err}") from err
        return _rewrite(records, counting, rebuilt_dir, max_chunk_seconds, source)


def _swap_in(bag_dir: Path, source: Path, rebuilt_dir: Path, keep_original: bool,
             torn: bool) -> tuple[Path | None, Path | None]:
    """Put the rebuilt .mcap and metadata.yaml in place of the damaged ones (kept as
    ``<file>.truncated`` / ``.damaged`` and ``metadata.yaml.orig`` unless
    ``keep_original`` is false); returns where they were kept."""
    original: Path | None = None
    old_metadata: Path | None = None
    metadata = bag_dir / 'metadata.yaml'
    if keep_original:
        original = source.with_name(source.name + ('.truncated' if torn else '.damaged'))
        source.replace(original)
        if metadata.exists():
            old_metadata = metadata.with_name('metadata.yaml.orig')
            metadata.replace(old_metadata)
    else:
        source.unlink()
    (rebuilt_dir / f'{bag_dir.name}.mcap').replace(bag_dir / f'{bag_dir.name}.mcap')
    (rebuilt_dir / 'metadata.yaml').replace(metadata)
    return original, old_metadata


def _rewrite(records: Iterator[object], counting: _CountingReader, out: Path,
             max_chunk_seconds: float, source: Path) -> tuple[int, dict[str, int]]:
    """Stream the readable records of ``source`` into a new bag ``out``.

    Returns (offset after the last complete record, or -1 when the file was complete;
    counts per topic)."""
    typestore = get_typestore(Stores.EMPTY)
    schemas: dict[int, McapSchema] = {}
    topic_of: dict[int, str] = {}
    qos: dict[str, list[Qos]] = {}
    writer = BagWriter(out, {}, typestore=typestore, max_chunk_seconds=max_chunk_seconds,
                       qos_source=lambda topic: qos.get(topic, []))
    complete = counting.pos
    with writer:
        try:
            for record in records:
                if isinstance(record, McapSchema):
                    if record.id not in schemas:
                        typestore.register(_types_from_schema(record))
                        schemas[record.id] = record
                elif isinstance(record, McapChannel):
                    if record.id not in topic_of:
                        if record.schema_id not in schemas:
                            raise RecoveryError(
                                f"{source.name}: channel {record.topic!r} refers to schema "
                                f"{record.schema_id}, which is not in the file")
                        qos[record.topic] = parse_qos(
                            record.metadata.get('offered_qos_profiles', ''))
                        writer.add_topic(record.topic, schemas[record.schema_id].name)
                        topic_of[record.id] = record.topic
                elif isinstance(record, McapMessage) and record.channel_id in topic_of:
                    writer.write(topic_of[record.channel_id], record.log_time, record.data)
                complete = counting.pos
            complete = -1
        except _TORN:
            pass  # the torn tail; every record before `complete` has been written
    return complete, writer.counts

"""Recovery of a killed recording (ROS-free): :func:`recover` rebuilds a rosbag2 directory
whose .mcap lacks its end (and metadata.yaml) with every message of its complete chunks,
and tells a damaged bag from an intact one (:func:`bag_damage`).
"""

from __future__ import annotations

import os
import shutil
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, cast

import yaml
from mcap.exceptions import McapError
from mcap.records import Channel as McapChannel
from mcap.records import Message as McapMessage
from mcap.records import Schema as McapSchema
from mcap.stream_reader import StreamReader
from rosbags.interfaces import Qos
from rosbags.rosbag2 import Reader as Rosbag2Reader
from rosbags.rosbag2 import WriterError
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

from kite_control.bags.writer import (MCAP_MAGIC, BagWriter, OutputNotWritableError,
                                      RecoveryError, RecoveryWriteError)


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

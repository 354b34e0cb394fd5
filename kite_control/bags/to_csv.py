"""CSV export of a recording, one file per topic, for pandas users. ROS-free.

Each row is one message (a DiagnosticArray gives one row per status). Columns:
``log_time_ns`` (the recorder's log time [ns]), ``stamp_s`` and ``frame_id`` for
messages with a header, then the fields flattened with dots:

- sensor_msgs/JointState: ``position.<joint>`` (and ``velocity.<joint>``,
  ``effort.<joint>`` when recorded), e.g. ``position.theta``;
- diagnostic_msgs/DiagnosticArray: ``level``, ``name``, ``message``, ``hardware_id``,
  then one column per key/value key, e.g. ``solve_time_s`` (the recorded text);
- anything else: nested fields as ``point.x``, sequences of numbers as ``data.0``,
  ``data.1``, ... (more than 32 numbers: one column holding a JSON list).

``pandas.read_csv(path)`` gives numbers as numbers and 'true'/'false' as booleans.
"""

from __future__ import annotations

import csv
import json
import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_typestore

from kite_control.bags.info import BagError, resolve_bag

_LEVELS = {0: 'OK', 1: 'WARN', 2: 'ERROR', 3: 'STALE'}
#: Longer arrays of numbers go into one column as a JSON list.
MAX_ARRAY_COLUMNS = 32


def csv_name(topic: str) -> str:
    """``/kite/plant/status`` -> ``kite_plant_status.csv``."""
    return re.sub(r'[^A-Za-z0-9_]+', '_', topic.strip('/')) + '.csv' if topic.strip('/') \
        else 'root.csv'


def _is_message(value: Any) -> bool:
    return hasattr(value, '__msgtype__') or hasattr(value, '__dataclass_fields__')


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if _is_message(value):
        for name in value.__dataclass_fields__:
            if name.startswith('__'):
                continue
            _flatten(f'{prefix}.{name}' if prefix else name, getattr(value, name), out)
    elif isinstance(value, np.ndarray):
        if len(value) > MAX_ARRAY_COLUMNS:  # e.g. image data: one JSON column
            out[prefix] = json.dumps(value.tolist())
        else:
            for i, v in enumerate(value.tolist()):
                out[f'{prefix}.{i}'] = v
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _flatten(f'{prefix}.{i}', v, out)
    else:
        out[prefix] = value


def _header(msg: Any, row: dict[str, Any]) -> None:
    header = getattr(msg, 'header', None)
    if header is not None:
        row['stamp_s'] = header.stamp.sec + header.stamp.nanosec * 1e-9
        row['frame_id'] = header.frame_id


def message_rows(msgtype: str, msg: Any, log_time_ns: int) -> list[dict[str, Any]]:
    """The CSV rows of one decoded message (see the module docstring)."""
    row: dict[str, Any] = {'log_time_ns': int(log_time_ns)}
    _header(msg, row)
    if msgtype == 'sensor_msgs/msg/JointState':
        for field in ('position', 'velocity', 'effort'):
            values = list(getattr(msg, field))
            for name, v in zip(msg.name, values):
                row[f'{field}.{name}'] = float(v)
        return [row]
    if msgtype == 'diagnostic_msgs/msg/DiagnosticArray':
        rows = []
        for status in msg.status:
            r = dict(row)
            level = int(status.level)
            r.update(level=_LEVELS.get(level, level), name=status.name, message=status.message,
                     hardware_id=status.hardware_id)
            for kv in status.values:
                r[kv.key] = kv.value
            rows.append(r)
        return rows or [row]
    flat: dict[str, Any] = {}
    for name in msg.__dataclass_fields__:
        if name != 'header' and not name.startswith('__'):
            _flatten(name, getattr(msg, name), flat)
    row.update(flat)
    return [row]


def _text(value: Any) -> Any:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(value)
    return value


def write_rows(path: Path, rows: Iterable[dict[str, Any]]) -> int:
    """Write rows (dicts) as CSV with the union of their keys (first-seen order);
    returns the number of rows."""
    rows = list(rows)
    columns: dict[str, None] = {}
    for r in rows:
        columns.update(dict.fromkeys(r))
    with open(path, 'w', newline='', encoding='utf-8') as f:
        writer = csv.DictWriter(f, fieldnames=list(columns) or ['log_time_ns'], restval='')
        writer.writeheader()
        for r in rows:
            writer.writerow({k: _text(v) for k, v in r.items()})
    return len(rows)


def export_csv(bag: str | os.PathLike[str], out_dir: str | os.PathLike[str],
               topics: Iterable[str] | None = None) -> dict[str, dict[str, Any]]:
    """Write ``out_dir/<topic>.csv`` for every topic of the bag (or ``topics``);
    returns {topic: {'path', 'rows'}}. Types are decoded from the bag's own message
    definitions (ROS 2 Jazzy's as the fallback). Raises BagError."""
    bag_dir = resolve_bag(bag)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, list[dict[str, Any]]] = {}
    try:
        with AnyReader([bag_dir], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            wanted = [c for c in reader.connections if topics is None or c.topic in set(topics)]
            for c in wanted:
                rows.setdefault(c.topic, [])
            if wanted:
                for c, t_ns, raw in reader.messages(connections=wanted):
                    rows[c.topic].extend(message_rows(c.msgtype,
                                                      reader.deserialize(raw, c.msgtype), t_ns))
    except (AnyReaderError, OSError, ValueError) as err:
        raise BagError(f"cannot read bag {str(bag_dir)!r}: {err}") from err
    written: dict[str, dict[str, Any]] = {}
    used: set[str] = set()
    for topic, topic_rows in rows.items():
        name = csv_name(topic)
        stem, n = name[:-4], 2
        while name in used:  # '/a_b' and '/a/b' map to the same name
            name, n = f'{stem}_{n}.csv', n + 1
        used.add(name)
        path = out / name
        written[topic] = {'path': str(path), 'rows': write_rows(path, topic_rows)}
    return written

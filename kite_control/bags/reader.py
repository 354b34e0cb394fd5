"""Reading a recorded run (rosbag2 directory) into numpy arrays. ROS-free (rosbags).

:func:`read_run` returns a :class:`RunRecord` with one series per topic of the topic
table; times are the header stamps [s], in the order of the bag's log times (the
recorder logs a message from a publisher's history at its publication time, so each
topic's messages stay in stamp order). A topic that is missing from the bag, or has no
messages, gives empty arrays.

:func:`merge_runs` merges the records of several bags of one run (a killed recorder's and
its successor's, whose history overlaps the first): sorted by stamp, a message in
several bags once.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_typestore

from kite_plant import topics as T
from kite_plant.status import status_values

#: Plant status keys and their types (kite_plant plant node).
PLANT_STATUS_KEYS: dict[str, type] = {
    'step': int, 'Ts_s': float, 'h_min_m': float, 'E0': float, 'c_tilde': float, 'v0': float,
    'u_applied': float, 'command_source': str, 'command_latency_s': float, 'timeouts': int,
    'deadline_misses': int}
#: Controller status keys and their types (NMPC node).
CONTROLLER_STATUS_KEYS: dict[str, type] = {
    'step': int, 'u': float, 'success': bool, 'infeasible': bool, 'fallback': bool,
    'iterations': int, 'solve_time_s': float, 'predicted_min_height_m': float,
    'predicted_avg_thrust_kN': float, 'E0_low': float, 'E0_high': float, 'c_tilde_low': float,
    'c_tilde_high': float, 'adapted_steps': int}
#: Estimate keys and their types (estimator node).
ESTIMATE_KEYS: dict[str, type] = {
    'theta': float, 'phi': float, 'psi': float, 'E0': float, 'c_tilde': float, 'v0': float,
    'E0_std': float, 'c_tilde_std': float, 'v0_std': float, 'E0_rate': float,
    'E0_rate_std': float, 'nis': float, 'nis_mean': float,
    'samples': int, 'consistent': bool, 'confident': bool, 'step_s': float}
#: Monitor status keys and their types (height-safety monitor node).
MONITOR_STATUS_KEYS: dict[str, type] = {
    'height_m': float, 'predicted_min_height_m': float, 'controller_u': float,
    'controller_healthy': bool, 'u': float, 'override': bool, 'overrides': int}


class BagReadError(Exception):
    """The bag directory cannot be opened or a message cannot be decoded."""


def _empty() -> np.ndarray:
    return np.zeros(0)


@dataclass(frozen=True)
class StateSeries:
    """/kite/state: t [s], theta, phi, psi [rad]."""

    t: np.ndarray = field(default_factory=_empty)
    theta: np.ndarray = field(default_factory=_empty)
    phi: np.ndarray = field(default_factory=_empty)
    psi: np.ndarray = field(default_factory=_empty)


@dataclass(frozen=True)
class PositionSeries:
    """/kite/position: t [s], x downwind, y crosswind, z up (height) [m]."""

    t: np.ndarray = field(default_factory=_empty)
    x: np.ndarray = field(default_factory=_empty)
    y: np.ndarray = field(default_factory=_empty)
    z: np.ndarray = field(default_factory=_empty)


@dataclass(frozen=True)
class WindSeries:
    """/kite/wind: t [s], v0 wind speed at the boat [m/s]."""

    t: np.ndarray = field(default_factory=_empty)
    v0: np.ndarray = field(default_factory=_empty)


@dataclass(frozen=True)
class ThrustSeries:
    """/kite/thrust: t [s], T_F tether thrust [N] (one sample per applied input)."""

    t: np.ndarray = field(default_factory=_empty)
    T_F: np.ndarray = field(default_factory=_empty)


@dataclass(frozen=True)
class SteeringSeries:
    """/kite/steering_cmd: t [s] (stamp of the state answered), u [-]."""

    t: np.ndarray = field(default_factory=_empty)
    u: np.ndarray = field(default_factory=_empty)


@dataclass(frozen=True)
class StatusSeries:
    """A DiagnosticArray topic: t [s], the status ``message`` and ``level`` per message,
    and ``values``: key -> array of the parsed key/values (bool, int, float or str
    arrays; a key missing in some messages gives NaN / None there)."""

    t: np.ndarray = field(default_factory=_empty)
    message: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    level: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    values: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t)

    def __getitem__(self, key: str) -> np.ndarray:
        try:
            return self.values[key]
        except KeyError:
            raise KeyError(f"status has no key {key!r}; keys: {sorted(self.values)}") from None

    def get(self, key: str, default: Any = None) -> np.ndarray | Any:
        return self.values.get(key, default)


@dataclass(frozen=True)
class RunRecord:
    """One recorded run; ``counts``: messages per topic in the bag, under the names of
    the topic table for a loop recorded under a namespace (``namespace``, e.g. 'boat1':
    its /boat1/kite/state is counted as /kite/state)."""

    path: Path
    state: StateSeries = field(default_factory=StateSeries)
    position: PositionSeries = field(default_factory=PositionSeries)
    wind: WindSeries = field(default_factory=WindSeries)
    thrust: ThrustSeries = field(default_factory=ThrustSeries)
    plant_status: StatusSeries = field(default_factory=StatusSeries)
    controller_status: StatusSeries = field(default_factory=StatusSeries)
    monitor_status: StatusSeries = field(default_factory=StatusSeries)
    steering: SteeringSeries = field(default_factory=SteeringSeries)
    estimate: StatusSeries = field(default_factory=StatusSeries)
    counts: dict[str, int] = field(default_factory=dict)
    namespace: str = ''


_DTYPES = {bool: bool, int: np.int64, float: np.float64, str: object}


def _column(values: list[Any]) -> np.ndarray:
    """Array of one status key over the messages (None = missing in that message)."""
    present = [v for v in values if v is not None]
    missing = len(present) < len(values)
    if present and all(isinstance(v, bool) for v in present):
        return (np.array([np.nan if v is None else float(v) for v in values]) if missing
                else np.array(values, dtype=bool))
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                       for v in present):
        if not missing and all(isinstance(v, int) for v in present):
            return np.array(values, dtype=np.int64)
        return np.array([np.nan if v is None else float(v) for v in values])
    return np.array(values, dtype=object)


def _status_series(rows: list[tuple[float, str, int, dict[str, Any]]],
                   known: dict[str, type]) -> StatusSeries:
    if not rows:
        return StatusSeries(values={k: np.zeros(0, dtype=_DTYPES[v]) for k, v in known.items()})
    keys: dict[str, None] = dict.fromkeys(k for row in rows for k in row[3])
    return StatusSeries(
        t=np.array([r[0] for r in rows]),
        message=np.array([r[1] for r in rows], dtype=object),
        level=np.array([r[2] for r in rows], dtype=int),
        values={k: _column([r[3].get(k) for r in rows]) for k in keys})


def _stamp(msg: Any) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def _joints(msg: Any, names: tuple[str, ...]) -> list[float]:
    values = dict(zip(msg.name, msg.position))
    return [float(values.get(n, np.nan)) for n in names]


def _first_finite(values: np.ndarray | None) -> float | None:
    if values is None or len(values) == 0:
        return None
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(v[0]) if len(v) else None


def sample_time(record: RunRecord) -> float | None:
    """Ts [s] from the plant status (None if the run has no plant status)."""
    return _first_finite(record.plant_status.get('Ts_s'))


def run_h_min(record: RunRecord, default: float | None = None) -> float | None:
    """h_min [m] from the plant status, else ``default``."""
    value = _first_finite(record.plant_status.get('h_min_m'))
    return default if value is None else value


def flag_is(values: np.ndarray | None, flag: bool, n: int) -> np.ndarray:
    """Mask of the ``n`` messages whose boolean status value equals ``flag`` (a missing
    key or value, NaN, counts as neither)."""
    if values is None or not len(values):
        return np.zeros(n, dtype=bool)
    v = np.asarray(values, dtype=float)  # bool, or float with NaN where missing
    return np.isfinite(v) & ((v != 0) == flag)


def read_run(bag_dir: str | os.PathLike[str]) -> RunRecord:
    """Read the topics of the topic table from a rosbag2 directory; a loop recorded under
    a namespace (``/boat1/kite/state``, ...) is read as the loop's own topics.

    Raises BagReadError when the bag cannot be opened (e.g. a killed recording: run
    ``kite_control.bags.recover.recover`` first)."""
    path = Path(bag_dir)
    if not (path / 'metadata.yaml').is_file():
        raise BagReadError(f"{str(path)!r} is not a rosbag2 directory (no metadata.yaml); "
                           "if the recording was killed, recover it first")
    rows: dict[str, list] = {topic: [] for topic in T.TOPIC_TYPES}
    counts: dict[str, int] = {}
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            namespace = T.bag_namespace(c.topic for c in reader.connections)
            prefix = f'/{namespace}' if namespace else ''

            def table_name(topic: str) -> str:
                return topic[len(prefix):] if prefix and topic.startswith(prefix + '/') \
                    else topic
            for c in reader.connections:
                name = table_name(c.topic)
                counts[name] = counts.get(name, 0) + c.msgcount
            wanted = [c for c in reader.connections if table_name(c.topic) in rows
                      and c.msgtype == T.TOPIC_TYPES[table_name(c.topic)]]
            if wanted:
                for conn, _, raw in reader.messages(connections=wanted):
                    rows[table_name(conn.topic)].append(reader.deserialize(raw, conn.msgtype))
    except (AnyReaderError, OSError) as err:
        raise BagReadError(f"cannot read bag {str(path)!r}: {err}") from err

    def stamps(topic: str) -> np.ndarray:
        return np.array([_stamp(m) for m in rows[topic]], dtype=float)

    def table(topic: str, fn, width: int) -> np.ndarray:
        return np.array([fn(m) for m in rows[topic]], dtype=float).reshape(-1, width)

    state = table(T.STATE, lambda m: _joints(m, T.STATE_JOINTS), 3)
    pos = table(T.POSITION, lambda m: (m.point.x, m.point.y, m.point.z), 3)
    steer = table(T.STEERING_CMD, lambda m: _joints(m, (T.STEERING_JOINT,)), 1)

    def statuses(topic: str) -> list[tuple[float, str, int, dict[str, Any]]]:
        out = []
        for m in rows[topic]:
            if m.status:
                s = m.status[0]
                out.append((_stamp(m), s.message, int(s.level), status_values(s)))
        return out

    return RunRecord(
        path=path,
        state=StateSeries(stamps(T.STATE), state[:, 0], state[:, 1], state[:, 2]),
        position=PositionSeries(stamps(T.POSITION), pos[:, 0], pos[:, 1], pos[:, 2]),
        wind=WindSeries(stamps(T.WIND), table(T.WIND, lambda m: (m.vector.x,), 1)[:, 0]),
        thrust=ThrustSeries(stamps(T.THRUST),
                            table(T.THRUST, lambda m: (m.wrench.force.x,), 1)[:, 0]),
        plant_status=_status_series(statuses(T.PLANT_STATUS), PLANT_STATUS_KEYS),
        controller_status=_status_series(statuses(T.CONTROLLER_STATUS), CONTROLLER_STATUS_KEYS),
        monitor_status=_status_series(statuses(T.MONITOR_STATUS), MONITOR_STATUS_KEYS),
        steering=SteeringSeries(stamps(T.STEERING_CMD), steer[:, 0]),
        estimate=_status_series(statuses(T.ESTIMATE), ESTIMATE_KEYS),
        counts=counts, namespace=namespace)


# ----------------------------------------------------------------------------- merging

#: topic -> the RunRecord series that holds it.
SERIES_OF_TOPIC: dict[str, str] = {
    T.STATE: 'state', T.POSITION: 'position', T.WIND: 'wind', T.THRUST: 'thrust',
    T.PLANT_STATUS: 'plant_status', T.CONTROLLER_STATUS: 'controller_status',
    T.MONITOR_STATUS: 'monitor_status', T.STEERING_CMD: 'steering', T.ESTIMATE: 'estimate'}


def _key(value: Any) -> Any:
    """A hashable, NaN-safe form of one value (NaN and None both mean "no value")."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    return value.item() if isinstance(value, np.generic) else value


def _order(t: np.ndarray, keys: list[tuple]) -> list[int]:
    """Indices sorted by stamp (stable), the first of equal keys only."""
    seen: set[tuple] = set()
    out = []
    for i in np.argsort(t, kind='stable'):
        if keys[i] not in seen:
            seen.add(keys[i])
            out.append(int(i))
    return out


def _merge_arrays(parts: list[Any]) -> Any:
    """Merge series of numeric arrays (same dataclass, fields of equal length)."""
    names = [f.name for f in fields(parts[0])]
    cols = {n: np.concatenate([np.asarray(getattr(p, n), dtype=float) for p in parts])
            for n in names}
    keys = [tuple(_key(float(cols[n][i])) for n in names) for i in range(len(cols['t']))]
    idx = _order(cols['t'], keys)
    return type(parts[0])(**{n: cols[n][idx] for n in names})


def _merge_status(parts: list[StatusSeries], known: dict[str, type]) -> StatusSeries:
    rows: list[tuple[float, str, int, dict[str, Any]]] = []
    for p in parts:
        for i in range(len(p)):
            values = {k: _key(v[i]) for k, v in p.values.items()}
            rows.append((float(p.t[i]), str(p.message[i]), int(p.level[i]),
                         {k: v for k, v in values.items() if v is not None}))
    keys = [(r[0], r[1], r[2], tuple(sorted(r[3].items()))) for r in rows]
    idx = _order(np.array([r[0] for r in rows], dtype=float), keys)
    return _status_series([rows[i] for i in idx], known)


_STATUS_KEYS = {'plant_status': PLANT_STATUS_KEYS, 'controller_status': CONTROLLER_STATUS_KEYS,
                'monitor_status': MONITOR_STATUS_KEYS, 'estimate': ESTIMATE_KEYS}


def merge_runs(records: Sequence[RunRecord]) -> RunRecord:
    """One record of several bags of one run: each series sorted by stamp, a message
    that several bags hold (same stamp and values) once. ``path``: the first record's;
    ``counts``: per series topic the merged messages, per other topic the largest count
    of one bag (those messages are not read, so not deduplicated)."""
    if not records:
        raise ValueError('merge_runs needs at least one record')
    if len(records) == 1:
        return records[0]
    merged: dict[str, Any] = {}
    for name in SERIES_OF_TOPIC.values():
        parts = [getattr(r, name) for r in records]
        merged[name] = (_merge_status(parts, _STATUS_KEYS[name]) if name in _STATUS_KEYS
                        else _merge_arrays(parts))
    counts: dict[str, int] = {}
    for r in records:
        for topic, n in r.counts.items():
            counts[topic] = max(counts.get(topic, 0), n)
    for topic, name in SERIES_OF_TOPIC.items():
        if topic in counts:
            counts[topic] = len(merged[name].t)
    return replace(records[0], counts=counts, **merged)

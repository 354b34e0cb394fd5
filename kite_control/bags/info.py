"""What a recording says about its run besides the figures: bag information, per-topic
counts and rates, gaps and lost messages, solver statistics. ROS-free.

- :func:`resolve_bag` / :func:`bag_info`: the rosbag2 directory of a path (a kite-run
  output folder holding ``bag/`` works too) and its metadata.yaml with per-topic first
  and last log times and rates.
- :func:`gap_report`: missing sample indices (the plant status ``step`` key), states
  without an answer (no steering command with the state's stamp), messages lost on the
  per-sample topics, stamp gaps larger than 1.5 Ts and stamps going backwards.
- :func:`solver_stats`: iterations, solve time percentiles, status counts, fallbacks
  from the controller status topic.
"""

from __future__ import annotations

import os
import re
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag2.errors import ReaderError
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos

from kite_control.bags.reader import RunRecord, flag_is, sample_time
from kite_plant import topics as T

#: A stamp step larger than this many Ts is a gap.
GAP_FACTOR = 1.5
#: Stamps closer than this [s] are the same sample.
STAMP_MATCH_S = 1e-6
#: The end of a status flown on a softened plan (``nmpc.softened_status``).
SOFTENED = re.compile(r'; height softened by up to (\S+) m$')


class BagError(Exception):
    """A path is not a (readable) rosbag2 directory; the message is one line."""


def resolve_bag(path: str | os.PathLike[str]) -> Path:
    """The rosbag2 directory that ``path`` names: the directory itself, a kite-run
    output folder with ``bag/`` inside, or the .mcap file of a bag. Raises BagError (no
    such path; not a bag; a killed recording without metadata.yaml, to recover)."""
    p = Path(path)
    if not p.exists():
        raise BagError(f"{str(p)!r} does not exist")
    if p.is_file() and p.suffix == '.mcap' and (p.parent / 'metadata.yaml').is_file():
        return p.parent
    if p.is_dir():
        if (p / 'metadata.yaml').is_file():
            return p
        if (p / 'bag' / 'metadata.yaml').is_file():
            return p / 'bag'
        for d in (p, p / 'bag'):
            if d.is_dir() and any(d.glob('*.mcap')):
                raise BagError(f"{str(d)!r} has a .mcap file but no metadata.yaml: a killed "
                               f"recording? run 'kite-bag recover {d}' first")
    raise BagError(f"{str(p)!r} is not a rosbag2 directory (no metadata.yaml)")


def bag_label(bag: Path) -> str:
    """A short name of a bag: its directory name, or the run folder's for ``.../bag``."""
    bag = Path(bag).resolve()
    return bag.parent.name if bag.name == 'bag' and bag.parent.name else bag.name


# ----------------------------------------------------------------------------- info

@dataclass(frozen=True)
class TopicStats:
    """One topic: name, type, messages, RIHS01 type hash, offered QoS profiles (one dict
    per publisher as rosbag2 version 9 writes them: lower-case policy names such as
    ``reliable``, ``transient_local``, ``keep_last``, also for older bags), first and
    last log time [ns] (None without messages) and the mean
    rate [Hz] over them (None with fewer than 2 messages or no time between them)."""

    name: str
    type: str  # noqa: A003 - public field, read as .type and written to info --json
    count: int
    type_hash: str
    offered_qos: list[dict[str, Any]]
    first_ns: int | None = None
    last_ns: int | None = None

    @property
    def rate_hz(self) -> float | None:
        if self.count < 2 or self.first_ns is None or self.last_ns is None:
            return None
        span = (self.last_ns - self.first_ns) * 1e-9
        return (self.count - 1) / span if span > 0 else None

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), 'rate_hz': self.rate_hz}


@dataclass(frozen=True)
class BagInfo:
    """metadata.yaml of a bag and its topics. Times in ns, sizes in bytes."""

    path: Path
    version: int
    storage_identifier: str
    ros_distro: str
    start_ns: int
    duration_ns: int
    message_count: int
    files: list[str]
    size_bytes: int
    topics: list[TopicStats] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return self.duration_ns * 1e-9

    def counts(self) -> dict[str, int]:
        return {t.name: t.count for t in self.topics}

    def to_dict(self) -> dict[str, Any]:
        return {'path': str(self.path), 'version': self.version,
                'storage_identifier': self.storage_identifier, 'ros_distro': self.ros_distro,
                'start_ns': self.start_ns, 'duration_ns': self.duration_ns,
                'duration_s': self.duration_s, 'message_count': self.message_count,
                'files': self.files, 'size_bytes': self.size_bytes,
                'topics': [t.to_dict() for t in self.topics]}


def bag_info(path: str | os.PathLike[str], log_times: bool = True) -> BagInfo:
    """Read metadata.yaml; with ``log_times`` also the first/last log time per topic
    (one pass over the messages, not decoded). Raises BagError."""
    bag = resolve_bag(path)
    try:
        meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
        entries = meta.get('topics_with_message_count') or []
    except (OSError, yaml.YAMLError, KeyError, TypeError) as err:
        raise BagError(f"{str(bag)!r}: metadata.yaml is not rosbag2 metadata ({err})") from err
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    if log_times:
        try:
            with AnyReader([bag]) as reader:
                for c, t_ns, _ in reader.messages():
                    first.setdefault(c.topic, t_ns)
                    last[c.topic] = t_ns
        except (AnyReaderError, OSError, ValueError) as err:
            raise BagError(f"cannot read bag {str(bag)!r}: {err}") from err
    topics = []
    for entry in entries:
        tm = entry['topic_metadata']
        topics.append(TopicStats(
            name=tm['name'], type=tm['type'], count=int(entry['message_count']),
            type_hash=str(tm.get('type_description_hash') or ''),
            offered_qos=offered_qos(tm.get('offered_qos_profiles')),
            first_ns=first.get(tm['name']), last_ns=last.get(tm['name'])))
    files = [str(f) for f in meta.get('relative_file_paths') or []]
    size = sum((bag / f).stat().st_size for f in files if (bag / f).is_file())
    return BagInfo(
        path=bag, version=int(meta.get('version', 0)),
        storage_identifier=str(meta.get('storage_identifier', '')),
        ros_distro=str(meta.get('ros_distro', '')),
        start_ns=int(meta.get('starting_time', {}).get('nanoseconds_since_epoch', 0)),
        duration_ns=int(meta.get('duration', {}).get('nanoseconds', 0)),
        message_count=int(meta.get('message_count', 0)), files=files, size_bytes=size,
        topics=topics)


def offered_qos(profiles: Any) -> list[dict[str, Any]]:
    """metadata.yaml's ``offered_qos_profiles`` (version 9: a list of dicts with names;
    before: a YAML string with enum numbers, e.g. durability 1 = transient local) as
    version-9 dicts. Unparsable entries are kept as they are."""
    if not profiles:
        return []
    try:
        return [dict(q) for q in dump_qos_v9(parse_qos(profiles))]
    except (ReaderError, KeyError, TypeError, ValueError, AttributeError):
        if isinstance(profiles, str):
            profiles = yaml.safe_load(profiles) or []
        return list(profiles)


# ----------------------------------------------------------------------------- gaps

#: Topics with one message per plant sample, and the time series of each in a record.
PER_SAMPLE_TOPICS: dict[str, str] = {
    T.STATE: 'state', T.POSITION: 'position', T.WIND: 'wind', T.THRUST: 'thrust',
    T.PLANT_STATUS: 'plant_status', T.STEERING_CMD: 'steering',
    T.CONTROLLER_STATUS: 'controller_status'}


def _stamps(record: RunRecord, attr: str) -> np.ndarray:
    return np.asarray(getattr(record, attr).t, dtype=float)


def _unmatched(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The values of ``a`` without a value of ``b`` within STAMP_MATCH_S."""
    if not len(a) or not len(b):
        return a.copy()
    b = np.sort(b)
    i = np.searchsorted(b, a)
    below = b[np.clip(i - 1, 0, len(b) - 1)]
    above = b[np.clip(i, 0, len(b) - 1)]
    near = np.minimum(np.abs(a - below), np.abs(a - above))
    return a[near > STAMP_MATCH_S]


def gap_report(record: RunRecord, Ts: float | None = None) -> dict[str, Any]:
    """Gaps and lost messages of a run (plain Python values, JSON-ready).

    ``Ts`` [s] defaults to the plant status ``Ts_s``. Keys: ``Ts_s``; ``samples`` (the
    most messages of any per-sample topic); ``missing_steps`` (indices in 0..max step
    without a plant status) and ``duplicate_steps``; ``unanswered_states`` (stamps [s]
    of states without a steering command of the same stamp) and
    ``answers_without_state``; ``lost`` ({topic: samples - count} for per-sample topics
    short of messages); ``stamp_gaps`` (per topic, [t_before, t_after] [s] of each
    step > 1.5 Ts); ``stamps_backwards`` ({topic: count}); ``command_sources``
    (plant status ``command_source`` counts); ``total_missing`` (missing steps +
    unanswered states + lost messages + gaps).
    """
    Ts = sample_time(record) if Ts is None else Ts
    counts = {topic: len(_stamps(record, attr)) for topic, attr in PER_SAMPLE_TOPICS.items()}
    samples = max(counts.values()) if counts else 0
    steps = record.plant_status.get('step')
    missing: list[int] = []
    duplicates: list[int] = []
    if steps is not None and len(steps):
        values = np.asarray(steps, dtype=float)
        values = values[np.isfinite(values)].astype(np.int64)
        seen = Counter(values.tolist())
        if seen:
            missing = sorted(set(range(0, max(seen) + 1)) - set(seen))
            duplicates = sorted(k for k, n in seen.items() if n > 1)
    state_t, steer_t = _stamps(record, 'state'), _stamps(record, 'steering')
    unanswered = _unmatched(state_t, steer_t)
    orphan = _unmatched(steer_t, state_t)
    gaps: dict[str, list[list[float]]] = {}
    backwards: dict[str, int] = {}
    for topic, attr in PER_SAMPLE_TOPICS.items():
        t = _stamps(record, attr)
        if len(t) < 2:
            continue
        dt = np.diff(t)
        if Ts is not None:
            idx = np.flatnonzero(dt > GAP_FACTOR * Ts)
            if len(idx):
                gaps[topic] = [[float(t[i]), float(t[i + 1])] for i in idx]
        n_back = int(np.count_nonzero(dt < -STAMP_MATCH_S))
        if n_back:
            backwards[topic] = n_back
    lost = {topic: samples - n for topic, n in counts.items() if n < samples}
    sources = record.plant_status.get('command_source')
    source_counts = dict(Counter(str(s) for s in sources)) if sources is not None else {}
    total = (len(missing) + len(unanswered) + sum(lost.values())
             + sum(len(v) for v in gaps.values()))
    return {
        'Ts_s': Ts, 'samples': samples, 'missing_steps': missing,
        'duplicate_steps': duplicates,
        'unanswered_states': [float(v) for v in unanswered],
        'answers_without_state': [float(v) for v in orphan],
        'lost': lost, 'stamp_gaps': gaps, 'stamps_backwards': backwards,
        'command_sources': source_counts, 'total_missing': total,
    }


# ----------------------------------------------------------------------------- solver

def _percentiles(values: np.ndarray) -> dict[str, float | None]:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    keys = ('min', 'mean', 'median', 'p90', 'p95', 'p99', 'max')
    if not len(v):
        return dict.fromkeys(keys)
    return {'min': float(np.min(v)), 'mean': float(np.mean(v)),
            'median': float(np.median(v)), 'p90': float(np.percentile(v, 90)),
            'p95': float(np.percentile(v, 95)), 'p99': float(np.percentile(v, 99)),
            'max': float(np.max(v))}


def solver_stats(record: RunRecord) -> dict[str, Any]:
    """Solver statistics from the controller status (plain Python values).

    ``solves``: status messages; ``status``: counts of the status message (the
    solver's return status, e.g. ``Solve_Succeeded``; a softened step's count under
    ``<status>; height softened``, without its figure); ``height_softened_m``: how far
    the softened steps' plans went below h_min [m] ({min, ..., max} as below, and
    ``steps``); ``levels``: counts of OK / WARN /
    ERROR; ``success``, ``infeasible``, ``failed`` (not success, not infeasible, as in
    the summary), ``fallbacks``; ``iterations`` and ``solve_time_s`` ({min, mean, median,
    p90, p95, p99, max}, linear percentiles; iterations also ``total``).
    """
    cs = record.controller_status
    n = len(cs)
    names = {0: 'OK', 1: 'WARN', 2: 'ERROR', 3: 'STALE'}
    infeasible = flag_is(cs.get('infeasible'), True, n)
    failed = flag_is(cs.get('success'), False, n) & ~infeasible
    iterations = cs.get('iterations')
    it = _percentiles(iterations if iterations is not None else np.zeros(0))
    it_values = np.asarray(iterations if iterations is not None else [], dtype=float)
    it['total'] = int(np.nansum(it_values)) if len(it_values) else 0
    solve = cs.get('solve_time_s')
    status, softened = Counter(), []
    for m in map(str, cs.message):
        match = SOFTENED.search(m)
        if match:
            softened.append(float(match.group(1)))
            m = m[:match.start()] + '; height softened'
        status[m] += 1
    return {
        'solves': n,
        'status': dict(status),
        'height_softened_m': _percentiles(np.asarray(softened)) | {'steps': len(softened)},
        'levels': dict(Counter(names.get(int(v), str(int(v))) for v in cs.level)),
        'success': int(np.count_nonzero(flag_is(cs.get('success'), True, n))),
        'infeasible': int(np.count_nonzero(infeasible)),
        'failed': int(np.count_nonzero(failed)),
        'fallbacks': int(np.count_nonzero(flag_is(cs.get('fallback'), True, n))),
        'iterations': it,
        'solve_time_s': _percentiles(solve if solve is not None else np.zeros(0)),
    }

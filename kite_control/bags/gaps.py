"""Samples that a run's recording lacks, measured against what the plant published. ROS-free.

The plant publishes /kite/state, /kite/position and /kite/wind at t_k = k Ts for
k = 0 .. steps - 1 and, per applied sample, /kite/thrust and /kite/plant/status stamped
t_k. A crash at sample c ends the run early: states (and position, wind, plant status,
the last one ``crashed``) for k = 0 .. c, thrust for k = 0 .. c - 1.

:func:`recording_gaps` takes one or more :class:`~kite_control.bags.reader.RunRecord` of one run
(e.g. the bag of a killed recorder and its successor's), merges their stamps (a sample in
several bags counts once) and returns per topic the samples in none of them, as index
ranges and time ranges [s]. Whatever the cause (recorder down, a history too short, a
plant that stopped early), a missing sample is reported, never dropped silently.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kite_control.bags.reader import RunRecord
from kite_plant import topics as T

#: The plant's per-sample topics and the RunRecord series of each.
PLANT_SAMPLE_TOPICS: dict[str, str] = {
    T.STATE: 'state', T.POSITION: 'position', T.WIND: 'wind', T.THRUST: 'thrust',
    T.PLANT_STATUS: 'plant_status'}
#: Topics published per applied input only (none at the crash state).
APPLIED_ONLY = (T.THRUST,)
#: A stamp this close to k Ts [s] is sample k.
STAMP_MATCH_S = 1e-6


@dataclass(frozen=True)
class TopicGaps:
    """One topic: ``expected`` samples, the ``missing`` sample indices, Ts [s]."""

    expected: int
    missing: tuple[int, ...]
    Ts: float

    @property
    def missing_samples(self) -> int:
        return len(self.missing)

    @property
    def missing_s(self) -> float:
        """Run time without a recorded sample [s] (missing samples times Ts)."""
        return round(len(self.missing) * self.Ts, 9)

    @property
    def ranges(self) -> list[tuple[float, float]]:
        """(t of the first, t of the last missing sample) [s] of each run of missing
        samples; a single missing sample k gives (t_k, t_k)."""
        return [(round(a * self.Ts, 9), round(b * self.Ts, 9))
                for a, b in index_ranges(self.missing)]

    def to_dict(self) -> dict[str, Any]:
        return {'expected_samples': self.expected, 'missing_samples': self.missing_samples,
                'missing_s': self.missing_s, 'ranges': [list(r) for r in self.ranges]}


@dataclass(frozen=True)
class RecordingGaps:
    """The missing samples of a run's recording(s). ``Ts_s`` [s] (None: the records have
    no plant status and no Ts was given, nothing could be judged); ``steps``: samples
    expected (None: up to the last one recorded, so a lost tail is not seen);
    ``crash_step``: the sample the kite crashed at, or None."""

    Ts_s: float | None
    steps: int | None
    crash_step: int | None
    topics: dict[str, TopicGaps] = field(default_factory=dict)

    @property
    def missing(self) -> tuple[int, ...]:
        """Sample indices missing on at least one per-sample topic."""
        return tuple(sorted({k for g in self.topics.values() for k in g.missing}))

    @property
    def loss_s(self) -> float:
        """Run time [s] in which at least one per-sample topic has no recorded sample."""
        return round(len(self.missing) * self.Ts_s, 9) if self.Ts_s else 0.0

    @property
    def known(self) -> bool:
        """Whether the records allowed a judgement (Ts known)."""
        return self.Ts_s is not None

    def summary_fields(self) -> dict[str, Any]:
        """``recording_gaps`` ({topic: {expected_samples, missing_samples, missing_s,
        ranges}}) and ``recording_loss_s`` [s] (None when nothing could be judged)."""
        return {'recording_gaps': {t: g.to_dict() for t, g in self.topics.items()},
                'recording_loss_s': self.loss_s if self.known else None}

    def describe(self, limit: int = 3) -> str:
        """One line: ``recording gaps: none`` or the loss, per topic the count and the
        first ``limit`` time ranges."""
        if not self.known:
            return 'recording gaps: unknown (no Ts)'
        if not self.missing:
            return 'recording gaps: none'
        parts = []
        for topic, g in self.topics.items():
            if g.missing:
                spans = ', '.join(f'{a:g}-{b:g} s' for a, b in g.ranges[:limit])
                more = ', ...' if len(g.ranges) > limit else ''
                parts.append(f'{topic} {g.missing_samples} ({spans}{more})')
        return f"recording gaps: {self.loss_s:.1f} s not recorded: " + '; '.join(parts)


def index_ranges(indices: Sequence[int]) -> list[tuple[int, int]]:
    """Sorted indices -> (first, last) of each run of consecutive ones."""
    out: list[tuple[int, int]] = []
    for k in indices:
        if out and k == out[-1][1] + 1:
            out[-1] = (out[-1][0], k)
        else:
            out.append((k, k))
    return out


def _sample_indices(t: np.ndarray, Ts: float) -> set[int]:
    """Indices k of the stamps that are k Ts (to STAMP_MATCH_S); others are ignored."""
    t = np.asarray(t, dtype=float)
    t = t[np.isfinite(t)]
    k = np.round(t / Ts)
    ok = (np.abs(t - k * Ts) <= STAMP_MATCH_S) & (k >= 0)
    return set(k[ok].astype(np.int64).tolist())


def _first_ts(records: Sequence[RunRecord]) -> float | None:
    for r in records:
        values = np.asarray(r.plant_status.get('Ts_s', np.zeros(0)), dtype=float)
        values = values[np.isfinite(values)]
        if len(values):
            return float(values[0])
    return None


def crash_step(records: Sequence[RunRecord], Ts: float) -> int | None:
    """The sample the kite crashed at: the first plant status ``crashed``, else the first
    position at or under the water (h <= 0); None if neither is recorded."""
    found: list[float] = []
    for r in records:
        sources = r.plant_status.get('command_source')
        if sources is not None and len(sources):
            hit = np.asarray([s == 'crashed' for s in sources], dtype=bool)
            found += [float(v) for v in r.plant_status.t[hit]]
        z = np.asarray(r.position.z, dtype=float)
        found += [float(v) for v in np.asarray(r.position.t, dtype=float)[z <= 0.0]]
    return int(round(min(found) / Ts)) if found else None


def _expected(topic: str, steps: int, crash: int | None) -> int:
    """Samples of ``topic`` the plant published (see the module docstring)."""
    if crash is None or crash >= steps:
        return steps
    return crash if topic in APPLIED_ONLY else crash + 1


def recording_gaps(records: Sequence[RunRecord], Ts: float | None = None,
                   steps: int | None = None) -> RecordingGaps:
    """The samples of the plant's per-sample topics that none of ``records`` holds.

    ``records``: RunRecords of one run (several bags: their union counts, duplicates
    once). ``Ts`` [s]: default the plant status ``Ts_s``. ``steps``: samples of the run
    (duration / Ts); None: up to the last sample any record holds (a tail lost from
    every bag is then not seen). A crash ends the expected samples at the crash."""
    Ts = _first_ts(records) if Ts is None else float(Ts)
    if Ts is None or not Ts > 0:
        return RecordingGaps(None, steps, None)
    have = {topic: set().union(*(_sample_indices(getattr(r, attr).t, Ts) for r in records))
            for topic, attr in PLANT_SAMPLE_TOPICS.items()}
    crash = crash_step(records, Ts)
    n = steps
    if n is None:
        seen = [max(s) for s in have.values() if s]
        n = max(seen) + 1 if seen else 0
        if crash is not None:
            n = max(n, crash + 1)
    topics = {}
    for topic, indices in have.items():
        expected = _expected(topic, n, crash)
        topics[topic] = TopicGaps(expected, tuple(sorted(set(range(expected)) - indices)), Ts)
    return RecordingGaps(Ts, steps, crash, topics)


def run_steps(bag_dir: str | os.PathLike[str]) -> int | None:
    """The samples of the kite-run whose bag is ``bag_dir`` (``<run>/bag``), from
    ``<run>/run.json`` (round(duration_s / Ts_s)); None when there is none."""
    path = Path(bag_dir)
    meta = path.parent / 'run.json'
    if path.name != 'bag' or not meta.is_file():
        return None
    try:
        run = json.loads(meta.read_text())
        steps = round(float(run['duration_s']) / float(run['Ts_s']))
    except (OSError, ValueError, KeyError, TypeError, ZeroDivisionError,
            OverflowError):
        return None
    return int(steps) if math.isfinite(steps) and steps >= 0 else None

"""A plant run as a sequence of samples answered by commands (ROS-free).

The plant node is a thin adapter around :class:`PlantSession`: it publishes
``session.current``, hands each command to :meth:`PlantSession.command`, and asks
the session what to apply when a sample ends.

Lock-step: the sample ends when the command answering it arrives (its stamp equals
the sample time) or when the wall-clock timeout runs out (the last command is applied
and the timeout counted). Real-time: the sample ends on the wall clock every ``Ts``;
each command takes effect from its arrival; a sample whose answer did not arrive
within ``Ts`` is a deadline miss.

A held command is bounded: after ``recovery_after`` samples in a row with no command
at all (lock-step timeouts; real-time samples in which nothing arrived), the plant flies
its own recovery law (:mod:`kite_plant.recovery`) on the true state until a command
answers again (source ``recovery``, counted in ``recovery_samples``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from kite_plant.recovery import RecoveryLaw
from kite_plant.simulator import PlantSimulator, Sample, Transition

STAMP_TOLERANCE_S = 1e-6


@dataclass(frozen=True)
class AppliedSample:
    """What was applied over one sample: the transition, where the input came from
    (``controller`` on time, ``timeout`` last command re-applied, ``late``
    real-time answer missing at the deadline, ``recovery`` the plant's own recovery law
    after ``recovery_after`` samples without a command), the command latency [s] (NaN
    if none)."""

    sample: Sample
    transition: Transition
    source: str
    latency_s: float
    timeouts: int
    deadline_misses: int


@dataclass
class PlantSession:
    simulator: PlantSimulator
    steps: int
    last_u: float = 0.0
    timeouts: int = 0
    deadline_misses: int = 0
    stale_commands: int = 0
    rejected_commands: int = 0
    recovery: RecoveryLaw | None = None
    recovery_after: int = 0          # samples without a command before recovery (0: never)
    recovery_samples: int = 0
    held_samples: int = 0            # samples in a row without any command
    _pending: list[tuple[float, float]] = field(default_factory=list)
    _answer_latency: float | None = None

    @property
    def current(self) -> Sample:
        return self.simulator.current

    @property
    def crashed(self) -> bool:
        """The kite is at or under the water (h <= 0): the run is over."""
        return self.current.height <= 0.0 or not self.current.x[0] > 0.0

    @property
    def done(self) -> bool:
        return self.current.k >= self.steps or self.crashed

    def answers_current(self, stamp_s: float) -> bool:
        return abs(stamp_s - self.current.t) < STAMP_TOLERANCE_S

    def command(self, stamp_s: float, u: float, offset_s: float, latency_s: float) -> bool:
        """Register a command answering the sample stamped ``stamp_s`` that arrived
        ``offset_s`` after the current sample began. Returns True when it answers the
        current sample (lock-step: then the sample can end)."""
        if not (u == u) or u in (float('inf'), float('-inf')):
            self.rejected_commands += 1
            return False
        answers = self.answers_current(stamp_s)
        if not answers and stamp_s > self.current.t:
            self.stale_commands += 1  # from the future: not ours
            return False
        if not answers:
            self.stale_commands += 1
        self._pending.append((max(offset_s, 0.0), float(u)))
        if answers and self._answer_latency is None:
            self._answer_latency = latency_s
        return answers

    def end_sample(self, realtime: bool) -> AppliedSample:
        """Integrate over the current sample and advance."""
        sample = self.current
        latency = self._answer_latency
        if realtime:
            pieces = [(0.0, self.last_u)] + sorted(self._pending)
            source = 'controller' if latency is not None else 'late'
            if latency is None:
                self.deadline_misses += 1
        else:
            if latency is not None:
                pieces = [(0.0, self._pending[-1][1])]
                source = 'controller'
            else:
                pieces = [(0.0, self.last_u)]
                source = 'timeout'
                self.timeouts += 1
        # Held: nothing came (real time), or no answer and the last command re-applied.
        held = not self._pending if realtime else latency is None
        self.held_samples = self.held_samples + 1 if held else 0
        if (self.recovery is not None and self.recovery_after > 0
                and self.held_samples > self.recovery_after):
            pieces, source = [(0.0, self.recovery(sample.x))], 'recovery'
            self.recovery_samples += 1
        # Commands at the same offset: keep the newest.
        merged: list[tuple[float, float]] = []
        for t, u in pieces:
            if merged and t <= merged[-1][0]:
                merged[-1] = (merged[-1][0], u)
            else:
                merged.append((t, u))
        transition = self.simulator.step_piecewise(merged)
        self.last_u = transition.u
        self._pending = []
        self._answer_latency = None
        return AppliedSample(sample=sample, transition=transition, source=source,
                             latency_s=float('nan') if latency is None else latency,
                             timeouts=self.timeouts, deadline_misses=self.deadline_misses)

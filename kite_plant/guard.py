"""What a node accepts as input (ROS-free): states on the plant's clock, and a tally of
what it refused, for its status topic and ``/diagnostics``.

:class:`StampJudge` judges a state's stamp against the plant's clock, not only against
the last state seen: a stamp must lie on the plant's sample grid (k Ts), be newer than
the last accepted one, and not run ahead of the plant. Ahead means: past ``/clock``
(lock-step, where the node follows the simulation time) by more than one sample, more
than one sample past the last accepted state in lock-step (the plant publishes every
sample), or further past it than the wall clock has run plus two samples in real time.
A state refused this way never becomes the reference. Should a wrong reference still
get in (the first state a node hears has nothing to be judged against), states that
keep being refused as old or as skipping ahead while they advance among themselves one
sample at a time take over as the reference after ``reanchor_after`` of them (counted);
a stamp ahead of ``/clock`` never does.

:class:`InputGuard` counts refusals by reason and notes extra publishers; its
:meth:`InputGuard.diagnostic` says ERROR while anything was refused in the last
``error_hold_s`` seconds or while a topic has a publisher it should not have.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

GRID_TOLERANCE = 1e-6   # [samples]: stamps are rounded to the nanosecond


@dataclass
class StampJudge:
    """``Ts`` [s] the plant's sample time; ``lockstep``: the plant publishes every sample
    (else real time: samples follow the wall clock)."""

    Ts: float
    lockstep: bool = True
    reanchor_after: int = 3
    last_t: float | None = None
    last_wall: float | None = None
    reanchors: int = 0
    _old_run: list[float] = field(default_factory=list)
    _gap_ok: bool = False

    def resume(self) -> None:
        """The node did not listen for a while (a managed node activated again): the
        next newer state may skip the samples it missed."""
        self._gap_ok = True

    def _on_grid(self, t: float) -> bool:
        k = t / self.Ts
        return abs(k - round(k)) <= GRID_TOLERANCE

    def _ahead_of_clock(self, t: float, clock: float | None) -> str | None:
        if clock is not None and clock > 0.0 and t > clock + self.Ts * (1 + GRID_TOLERANCE):
            return f'stamp {t:g} s is ahead of the plant clock ({clock:g} s)'
        return None

    def _out_of_step(self, t: float, wall: float) -> str | None:
        """Why ``t`` does not follow the reference: not newer, or ahead of it."""
        if self.last_t is None:
            return None
        if t <= self.last_t:
            return f'stamp {t:g} s is not after the last accepted {self.last_t:g} s'
        if self.lockstep:
            if t > self.last_t + self.Ts * (1 + GRID_TOLERANCE) and not self._gap_ok:
                return (f'stamp {t:g} s skips samples after {self.last_t:g} s '
                        '(the lock-step plant publishes every sample)')
            return None
        limit = self.last_t + (wall - (self.last_wall or wall)) + 2 * self.Ts
        if t > limit:
            return (f'stamp {t:g} s is ahead of the plant (at most {limit:.3f} s after '
                    f'{self.last_t:g} s and the wall time since)')
        return None

    def judge(self, t: float, wall: float, clock: float | None = None) -> str | None:
        """Why the state stamped ``t`` [s] is refused, or None (then it is the new
        reference). ``wall`` [s] monotonic wall time now; ``clock`` [s] the plant's
        /clock as the node sees it (None where the node does not follow it)."""
        if not math.isfinite(t) or t < 0.0:
            return f'stamp {t!r} s is not a time of the run'
        if not self._on_grid(t):
            return f'stamp {t:.9g} s is not on the plant sample grid (k * {self.Ts:g} s)'
        problem = self._ahead_of_clock(t, clock)
        if problem is not None:
            return problem
        problem = self._out_of_step(t, wall)
        if problem is not None and self._reanchor(t):
            problem = None
        if problem is None:
            self.last_t, self.last_wall = t, wall
            self._old_run = []
            self._gap_ok = False
        return problem

    def _reanchor(self, t: float) -> bool:
        """Refused stamps that advance among themselves one sample at a time (in real
        time: forward) are the plant's clock: the reference was wrong."""
        run = self._old_run
        if run and not (t > run[-1] and (not self.lockstep or t - run[-1] <= self.Ts * 1.5)):
            run.clear()
        run.append(t)
        if len(run) >= self.reanchor_after:
            self.reanchors += 1
            return True
        return False


@dataclass
class InputGuard:
    """Tally of refused inputs (by reason) and of unexpected publishers per topic."""

    node: str
    error_hold_s: float = 10.0
    refused: dict[str, int] = field(default_factory=dict)
    last_refusal: tuple[float, str] | None = None
    extra_publishers: dict[str, list[str]] = field(default_factory=dict)

    def refuse(self, reason: str, what: str, now: float) -> None:
        """Count one refused input; ``reason`` is a short key (``forged_states``...)."""
        self.refused[reason] = self.refused.get(reason, 0) + 1
        self.last_refusal = (now, f'{what} refused ({reason})')

    def count(self, reason: str) -> int:
        return self.refused.get(reason, 0)

    def publishers(self, topic: str, names: list[str], expected: int = 1) -> None:
        """Note the publishers a topic has now; more than ``expected`` is reported."""
        if len(names) > expected:
            self.extra_publishers[topic] = sorted(names)
        else:
            self.extra_publishers.pop(topic, None)

    def values(self) -> dict[str, int | str]:
        """The counts for a status topic."""
        out: dict[str, int | str] = dict(sorted(self.refused.items()))
        out['extra_publishers'] = sum(len(v) - 1 for v in self.extra_publishers.values())
        if self.extra_publishers:
            out['extra_publisher_topics'] = ' '.join(
                f"{t}[{','.join(n)}]" for t, n in sorted(self.extra_publishers.items()))
        return out

    def diagnostic(self, now: float) -> tuple[str, str]:
        """(level, message) for ``/diagnostics``."""
        texts = []
        if self.last_refusal is not None and now - self.last_refusal[0] <= self.error_hold_s:
            total = sum(self.refused.values())
            texts.append(f'{self.last_refusal[1]}; {total} input(s) refused in all')
        for topic, names in sorted(self.extra_publishers.items()):
            texts.append(f'{len(names)} publishers on {topic}: {", ".join(names)}')
        if texts:
            return 'ERROR', '; '.join(texts)
        return 'OK', f'inputs authentic ({sum(self.refused.values())} refused in all)'

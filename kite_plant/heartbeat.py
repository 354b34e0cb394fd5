"""Waiting for an answer while the controller is working on it (ROS-free).

In lock-step the plant waits for the command answering its state, and the monitor for
the controller's. A slow computer must not change a lock-step run's figures, so the
wait is not a fixed wall-time budget: while the controller solves, it publishes a
heartbeat for the state it is working on every :data:`HEARTBEAT_PERIOD_S`
(``/kite/controller/heartbeat``), and the wait runs out only ``timeout_s`` after the
state was sent or after the last heartbeat for it, whichever is later: a controller
that is dead or has stopped reporting still times out, one that works does not. A wait
never lasts longer than ``max_s`` in all (a controller stuck in a loop that still beats).
"""

from __future__ import annotations

from dataclasses import dataclass

#: [s] of wall time between two heartbeats of a controller at work.
HEARTBEAT_PERIOD_S = 0.2
#: A controller counts as working while its last heartbeat is at most this many periods
#: old (or ``timeout_s``, if longer).
ALIVE_PERIODS = 5
#: [s] a heartbeat's stamp may differ from the awaited state's and still be for it.
STAMP_MATCH_S = 1e-6


@dataclass
class AnswerWait:
    """The wait for the answer to the state stamped ``stamp`` [s], sent at wall time
    ``sent`` [s] (monotonic)."""

    timeout_s: float
    max_s: float = 3600.0
    stamp: float | None = None
    sent: float = 0.0
    beat: float | None = None
    extended: int = 0       # waits a heartbeat kept going past timeout_s
    _counted: bool = False

    def start(self, stamp: float, now: float) -> None:
        self.stamp, self.sent, self.beat, self._counted = stamp, now, None, False

    def heartbeat(self, stamp: float, now: float) -> bool:
        """Note a heartbeat; True when it is for the awaited state."""
        if self.stamp is None or abs(stamp - self.stamp) > STAMP_MATCH_S:
            return False
        self.beat = now
        return True

    def expired(self, now: float, timeout_s: float | None = None) -> bool:
        """Whether the wait has run out (``timeout_s`` overrides the default, e.g. a
        longer budget for the cold start)."""
        limit = self.timeout_s if timeout_s is None else timeout_s
        if now - self.sent > self.max_s:
            return True
        if now - self.sent <= limit:
            return False
        window = max(limit, ALIVE_PERIODS * HEARTBEAT_PERIOD_S)
        alive = self.beat is not None and now - self.beat <= window
        if alive and not self._counted:
            self.extended += 1
            self._counted = True
        return not alive

"""The settled orbit of a closed loop and its average thrust per period (ROS-free).

Detection: a figure eight crosses phi = 0 upwards once per period. The periods are the
spans between consecutive upward zero crossings of phi (sample indices), taken in the
second half of the run (the first half is the transient). The settled figure is the
mean thrust over those complete periods, each period weighted by its length (the time
average over the settled part). The spread of the per-period means tells how periodic
the orbit is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SettledOrbit:
    """Complete periods ``(start, end)`` in sample indices, their mean thrust [kN], and
    the settled average [kN] over all of them."""

    periods: list[tuple[int, int]]
    period_means_kN: list[float]
    avg_thrust_kN: float
    period_samples: float

    @property
    def spread_kN(self) -> float:
        if not self.period_means_kN:
            return float('nan')
        return float(max(self.period_means_kN) - min(self.period_means_kN))


DETECTION_TEXT = ("settled period: spans between consecutive upward zero crossings of phi in "
                  "the second half of the run; average = time average of the thrust over all "
                  "complete periods there")


def settled_orbit(phi: np.ndarray, thrust: np.ndarray,
                  settle_fraction: float = 0.5) -> SettledOrbit:
    """Settled average thrust from the sampled azimuth ``phi`` [rad] and thrust [N]."""
    phi = np.asarray(phi, dtype=float)
    thrust = np.asarray(thrust, dtype=float)
    n = min(len(phi), len(thrust))
    start = int(n * settle_fraction)
    ups = [k for k in range(max(start, 1), n) if phi[k - 1] < 0.0 <= phi[k]]
    periods = list(zip(ups[:-1], ups[1:]))
    if not periods:
        return SettledOrbit([], [], float('nan'), float('nan'))
    means = [float(thrust[a:b].mean() / 1e3) for a, b in periods]
    total = sum(b - a for a, b in periods)
    avg = float(sum(thrust[a:b].sum() for a, b in periods) / total / 1e3)
    return SettledOrbit(periods, means, avg, total / len(periods))

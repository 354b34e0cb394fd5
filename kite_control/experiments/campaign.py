"""A Monte Carlo campaign over plants, winds and starts (ROS-free): the draws and what
they say.

Each draw is one true plant and situation, flown by every listed controller (a paired
comparison). The draws are a pure function of the seed (draw ``i`` from its own
generator ``(seed, i)``, so adding draws keeps the first ones) and are written as a grid
file that ``kite-study grid`` accepts, so any draw can be flown again alone:

- plant: E0 uniform in [3, 7], c_tilde in [0.005, 0.04] (the tree's box); a share
  ``outside`` of the draws falls just outside it (E0 in [2.5, 7.5], c_tilde in
  [0.003, 0.05], not inside the box), reported separately;
- wind: mean in [7, 13] m/s, sinusoid amplitude in [0, 5] m/s, frequency in
  [0.05, 0.2] Hz, phase in [-pi, pi), turbulence intensity in [0, 0.15] with a seed
  of its own;
- start: theta in [18, 40] deg, phi in [-40, 40] deg, psi in [-180, 180) deg, kept only
  when its height is at least h_min + 5 m and the monitor's recoverability check (the
  recovery law flown from it over the tree's box) stays above h_min (SPEC section 4);
  the redraws are counted.

:func:`wilson` and :func:`paired_bootstrap` are the intervals the report quotes.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import numpy as np

from kite_plant.params import DEFAULTS, TS_DEFAULT, UNCERTAINTY_BOX
from kite_plant.simulator import check_drift

#: Where the plants of the "inside" draws lie, and the wider box of the "outside" ones.
INSIDE: dict[str, tuple[float, float]] = {k: UNCERTAINTY_BOX[k] for k in ('E0', 'c_tilde')}
OUTSIDE: dict[str, tuple[float, float]] = {'E0': (2.5, 7.5), 'c_tilde': (0.003, 0.05)}
WIND_MEAN = (7.0, 13.0)            # [m/s]
WIND_AMPLITUDE = (0.0, 5.0)        # [m/s]
WIND_FREQUENCY = (0.05, 0.2)       # [Hz]
TURBULENCE = (0.0, 0.15)           # intensity [-]
TURBULENCE_LENGTH_M = 200.0
START_DEG = {'theta': (18.0, 40.0), 'phi': (-40.0, 40.0), 'psi': (-180.0, 180.0)}
START_MARGIN_M = 5.0               # a start is at least this far above h_min [m]
MAX_REDRAWS = 10_000
#: A run violates h_min when its minimum height is below h_min by more than this [m].
VIOLATION_MARGIN_M = 0.5


@dataclass(frozen=True)
class Draw:
    """One draw: its id, true plant, wind (a wind mapping), start [deg], whether the plant
    lies outside the tree's box, and how many starts were redrawn before this one."""

    id: str  # noqa: A003 - public field, read as draw.id (the case id of kite-study)
    E0: float
    c_tilde: float
    wind: dict
    x0_deg: tuple[float, float, float]
    outside: bool = False
    redrawn: int = 0
    noise_std_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    noise_seed: int = 0
    #: Linear drift of the true plant from its drawn values [1/s] (``E0_rate``...).
    drift: dict = field(default_factory=dict)

    def drifts_out(self, duration_s: float, Ts: float = TS_DEFAULT) -> bool:
        """Whether the drift takes the plant, drawn inside the tree's box, out of it
        within a flight of ``duration_s``: its E0 or c_tilde outside at the last sample
        the controller acts on (``duration_s - Ts``)."""
        if self.outside or not any(self.drift.values()):
            return False
        t = max(duration_s - Ts, 0.0)
        end = {'E0': self.E0 + self.drift.get('E0_rate', 0.0) * t,
               'c_tilde': max(self.c_tilde + self.drift.get('c_tilde_rate', 0.0) * t, 0.0)}
        return any(not lo <= end[k] <= hi for k, (lo, hi) in INSIDE.items())

    def case(self) -> dict[str, Any]:
        """The draw as a case of a ``kite-study grid`` file."""
        case = {'id': self.id, 'E0': self.E0, 'c_tilde': self.c_tilde,
                'x0_deg': list(self.x0_deg), 'wind': self.wind}
        if any(self.noise_std_deg):
            case.update(noise_std_deg=list(self.noise_std_deg), noise_seed=self.noise_seed)
        if any(self.drift.values()):
            case['drift'] = dict(self.drift)
        return case


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(*bounds))


def _plant(rng: np.random.Generator, outside: bool) -> tuple[float, float]:
    if not outside:
        return _uniform(rng, INSIDE['E0']), _uniform(rng, INSIDE['c_tilde'])
    while True:
        E0, c = _uniform(rng, OUTSIDE['E0']), _uniform(rng, OUTSIDE['c_tilde'])
        inside = (INSIDE['E0'][0] <= E0 <= INSIDE['E0'][1]
                  and INSIDE['c_tilde'][0] <= c <= INSIDE['c_tilde'][1])
        if not inside:
            return E0, c


def _wind(rng: np.random.Generator) -> dict:
    wind = {'kind': 'sinusoid', 'mean': _uniform(rng, WIND_MEAN),
            'amplitude': _uniform(rng, WIND_AMPLITUDE),
            'frequency': _uniform(rng, WIND_FREQUENCY),
            'phase': _uniform(rng, (-math.pi, math.pi))}
    intensity = _uniform(rng, TURBULENCE)
    seed = int(rng.integers(0, 2 ** 31 - 1))
    if intensity > 0:
        wind['turbulence'] = {'intensity': intensity, 'length_scale': TURBULENCE_LENGTH_M,
                              'seed': seed}
    return wind


class StartCheck:
    """Whether a start can be recovered: height >= h_min + START_MARGIN_M and the
    monitor's worst case over the tree's box, with the recovery law flying from it, above
    h_min."""

    def __init__(self, h_min: float = DEFAULTS.h_min) -> None:
        from kite_control.safety.monitor import HeightMonitor, MonitorSettings
        self.h_min = h_min
        # The plain one-sample hold, pinned: the draws do not move with the monitor's
        # defaults.
        self.monitor = HeightMonitor(MonitorSettings(h_min=h_min, lookahead_samples=0))

    def __call__(self, x0_deg: Sequence[float]) -> bool:
        x = np.radians(np.asarray(x0_deg, dtype=float))
        height = DEFAULTS.L * math.sin(x[0]) * math.cos(x[1])
        if height < self.h_min + START_MARGIN_M:
            return False
        u = self.monitor.recovery_input(x)
        return self.monitor.predicted_min_height(x, u) >= self.h_min


def _start(rng: np.random.Generator, check: StartCheck) -> tuple[tuple[float, ...], int]:
    for redrawn in range(MAX_REDRAWS):
        x0 = tuple(_uniform(rng, START_DEG[k]) for k in ('theta', 'phi', 'psi'))
        if check(x0):
            return x0, redrawn
    raise RuntimeError(f'no recoverable start in {MAX_REDRAWS} draws')


def draw_campaign(n: int, seed: int, outside: float = 0.0, h_min: float = DEFAULTS.h_min,
                  noise_std_deg: Sequence[float] = (0.0, 0.0, 0.0),
                  drift: dict | None = None) -> list[Draw]:
    """``n`` draws from ``seed``; ``round(outside * n)`` of them (chosen by the seed) fall
    just outside the tree's box. With ``noise_std_deg`` each draw measures its state with
    that noise, from a seed of its own (drawn apart, so the rest of a draw does not
    depend on the noise). With ``drift`` (rates [1/s], :func:`check_drift`) every draw's
    plant drifts from its drawn values; the draws are the same as without."""
    drift = {k: float(v) for k, v in check_drift('drift', drift or {}).items() if v}
    noise = tuple(float(v) for v in noise_std_deg)
    picks = np.random.default_rng([seed, 1]).permutation(n)[:int(round(outside * n))]
    out_set = {int(i) for i in picks}
    check = StartCheck(h_min)
    draws = []
    for i in range(n):
        rng = np.random.default_rng([seed, 0, i])
        E0, c = _plant(rng, i in out_set)
        wind = _wind(rng)
        x0, redrawn = _start(rng, check)
        draws.append(Draw(id=f'draw{i:04d}', E0=E0, c_tilde=c, wind=wind,
                          x0_deg=tuple(round(v, 6) for v in x0), outside=i in out_set,
                          redrawn=redrawn, noise_std_deg=noise, drift=drift,
                          noise_seed=int(np.random.default_rng([seed, 2, i]).integers(
                              0, 2 ** 31 - 1)) if any(noise) else 0))
    return draws


def grid_file(draws: Sequence[Draw], controllers: Sequence[str], duration: float,
              seed: int) -> dict:
    """The draws as a ``kite-study grid`` mapping (``draws.yaml``)."""
    return {'controllers': list(controllers), 'duration': float(duration),
            'campaign': {'seed': int(seed), 'draws': len(draws),
                         'outside': [d.id for d in draws if d.outside],
                         'redrawn_starts': int(sum(d.redrawn for d in draws))},
            'cases': [d.case() for d in draws]}


# --------------------------------------------------------------------------- intervals

def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float, float]:
    """Share k/n with its Wilson score interval (95 % by default): (p, low, high)."""
    if n <= 0:
        return math.nan, math.nan, math.nan
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return p, max(0.0, centre - half), min(1.0, centre + half)


def paired_bootstrap(diffs: Sequence[float], n_boot: int = 10_000, seed: int = 0,
                     level: float = 0.95) -> tuple[float, float, float]:
    """Mean of paired differences with its percentile bootstrap interval:
    (mean, low, high); NaN for no differences."""
    d = np.asarray([v for v in diffs if v is not None and math.isfinite(v)], dtype=float)
    if not len(d):
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), size=(n_boot, len(d)))].mean(axis=1)
    tail = (1 - level) / 2 * 100
    return float(d.mean()), float(np.percentile(means, tail)), float(
        np.percentile(means, 100 - tail))


@dataclass
class ControllerFigures:
    """The campaign's figures of one controller over a set of draws."""

    runs: int = 0
    violations: int = 0
    violation: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    lowest_height_m: float | None = None
    time_below_hmin_s: dict = field(default_factory=dict)
    thrust_kN: dict = field(default_factory=dict)
    paired_diff_kN: dict = field(default_factory=dict)
    steps: dict = field(default_factory=dict)
    solve_time_median_s: float | None = None

    def as_dict(self) -> dict:
        out = asdict(self)
        p, lo, hi = self.violation
        out['violation'] = {'p': p, 'wilson_low': lo, 'wilson_high': hi}
        return out

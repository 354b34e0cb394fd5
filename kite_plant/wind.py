"""Wind models: the wind speed at the boat ``v0(t)`` [m/s].

The plant samples the wind at the start of each sample and holds it over the sample
(as the published study's set-up does).

- :class:`ConstantWind`: ``v0(t) = mean``.
- :class:`SinusoidWind`: ``v0(t) = mean + amplitude * sin(2 pi frequency t)``;
  SPEC section 3 uses mean 10, amplitude 5, frequency 0.1 Hz.
- :class:`TurbulentWind`: any of the above plus Dryden-like turbulence, a first-order
  filtered white noise (time constant ``length_scale / mean``, standard deviation
  ``intensity * mean``), seeded and reproducible, plus optional discrete gusts
  (1 - cos shape). The wind speed is floored at ``v_floor`` (> 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, Sequence

import numpy as np

from kite_plant.params import SEED_MAX, SettingsError, check_real


class WindModel(Protocol):
    def speed(self, t: float) -> float:
        """Wind speed [m/s] at time ``t`` [s]."""


@dataclass(frozen=True)
class ConstantWind:
    mean: float = 10.0

    def speed(self, t: float) -> float:
        return self.mean


@dataclass(frozen=True)
class SinusoidWind:
    """``mean + amplitude * sin(2 pi frequency t + phase)`` [m/s]; phase [rad]."""

    mean: float = 10.0
    amplitude: float = 5.0
    frequency: float = 0.1
    phase: float = 0.0

    def speed(self, t: float) -> float:
        return self.mean + self.amplitude * math.sin(2.0 * math.pi * self.frequency * t
                                                     + self.phase)


@dataclass(frozen=True)
class Gust:
    """A (1 - cos) gust: ``amplitude`` [m/s] peak, from ``start`` [s] over ``duration`` [s]."""

    start: float
    duration: float
    amplitude: float

    def speed(self, t: float) -> float:
        if t < self.start or t > self.start + self.duration:
            return 0.0
        return 0.5 * self.amplitude * (1.0 - math.cos(2.0 * math.pi * (t - self.start)
                                                      / self.duration))


@dataclass
class TurbulentWind:
    """A base wind plus seeded first-order (Dryden-like) turbulence and gusts.

    ``intensity`` [-] turbulence standard deviation relative to the base mean,
    ``length_scale`` [m], ``seed`` for the noise, ``dt`` [s] the noise grid.
    The turbulence is generated on the fixed grid ``dt`` from ``t = 0`` and
    interpolated, so ``speed(t)`` is a pure function of ``t`` for a given seed.
    """

    base: ConstantWind | SinusoidWind
    intensity: float = 0.1
    length_scale: float = 200.0
    seed: int = 0
    dt: float = 0.05
    gusts: Sequence[Gust] = ()
    v_floor: float = 0.5
    _grid: np.ndarray = field(default_factory=lambda: np.zeros(1), init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._grid = np.zeros(1)

    def _extend(self, n: int) -> None:
        tau = self.length_scale / max(self.base.mean, 1e-3)
        a = math.exp(-self.dt / tau)
        sigma = self.intensity * self.base.mean
        b = sigma * math.sqrt(1.0 - a * a)
        old = self._grid
        new = np.empty(n)
        new[:old.size] = old
        noise = self._rng.standard_normal(n - old.size)
        for i in range(old.size, n):
            new[i] = a * new[i - 1] + b * noise[i - old.size]
        self._grid = new

    def turbulence(self, t: float) -> float:
        if self.intensity == 0.0 or t <= 0.0:
            return 0.0
        i = int(t / self.dt)
        if i + 2 > self._grid.size:
            self._extend(max(i + 2, 2 * self._grid.size))
        frac = t / self.dt - i
        return float((1 - frac) * self._grid[i] + frac * self._grid[i + 1])

    def speed(self, t: float) -> float:
        v = self.base.speed(t) + self.turbulence(t) + sum(g.speed(t) for g in self.gusts)
        return max(v, self.v_floor)


WIND_KINDS = ('constant', 'sinusoid')


def wind_from_settings(data: Mapping[str, Any]) -> WindModel:
    """
    Build a wind model from a mapping, e.g. YAML::

        kind: sinusoid      # constant | sinusoid
        mean: 10.0          # m/s
        amplitude: 5.0      # m/s (sinusoid)
        frequency: 0.1      # Hz  (sinusoid)
        phase: 0.0          # rad (sinusoid)
        turbulence: {intensity: 0.1, length_scale: 200.0, seed: 1}   # optional
        gusts: [{start: 30.0, duration: 5.0, amplitude: 4.0}]         # optional
    """
    data = dict(data)
    kind = data.pop('kind', 'sinusoid')
    mean = check_real('wind.mean', data.pop('mean', 10.0), 0.0, 60.0, low_open=True)
    if kind == 'constant':
        base: ConstantWind | SinusoidWind = ConstantWind(mean)
        for key in ('amplitude', 'frequency', 'phase'):
            data.pop(key, None)
    elif kind == 'sinusoid':
        amplitude = check_real('wind.amplitude', data.pop('amplitude', 5.0), 0.0, 60.0)
        frequency = check_real('wind.frequency', data.pop('frequency', 0.1), 0.0, 100.0)
        phase = check_real('wind.phase', data.pop('phase', 0.0), -2 * math.pi, 2 * math.pi)
        base = SinusoidWind(mean, amplitude, frequency, phase)
    else:
        raise SettingsError('wind.kind', kind, f"one of {list(WIND_KINDS)}")
    turb = data.pop('turbulence', None) or {}
    gusts_data = data.pop('gusts', None) or []
    if data:
        key = next(iter(data))
        raise SettingsError(f'wind.{key}', data[key],
                            "one of the keys kind, mean, amplitude, frequency, phase, "
                            "turbulence, gusts")
    gusts = []
    for i, g in enumerate(gusts_data):
        try:
            gusts.append(Gust(
                start=check_real(f'wind.gusts[{i}].start', g['start'], 0.0, 1e6),
                duration=check_real(f'wind.gusts[{i}].duration', g['duration'], 0.0, 1e4,
                                    low_open=True),
                amplitude=check_real(f'wind.gusts[{i}].amplitude', g['amplitude'], -60.0, 60.0)))
        except (KeyError, TypeError):
            raise SettingsError(f'wind.gusts[{i}]', g,
                                "a mapping with start, duration and amplitude") from None
    if not turb and not gusts:
        return base
    unknown = set(turb) - {'intensity', 'length_scale', 'seed'}
    if unknown:
        key = sorted(unknown)[0]
        raise SettingsError(f'wind.turbulence.{key}', turb[key],
                            "one of the keys intensity, length_scale, seed")
    seed = turb.get('seed', 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
        raise SettingsError('wind.turbulence.seed', seed, f"an integer in [0, {SEED_MAX}]")
    return TurbulentWind(
        base=base,
        intensity=check_real('wind.turbulence.intensity', turb.get('intensity', 0.0), 0.0, 2.0),
        length_scale=check_real('wind.turbulence.length_scale', turb.get('length_scale', 200.0),
                                1.0, 1e5),
        seed=seed, gusts=tuple(gusts))

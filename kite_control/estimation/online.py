"""The estimator of a running loop (ROS-free): the EKF fed sample by sample, and whether
its estimate can be trusted.

The plant publishes, per sample k, the input it applied over [t_k, t_k+1] (its status)
and then the state measured at t_k+1. :class:`OnlineEstimator` pairs each measured
state with the input applied over the sample before it (a state that comes before that
input waits for it) and folds it into :class:`~kite_control.estimation.ekf.KiteEKF`.

Its :class:`Judgement` says whether the estimate is

- ``consistent``: the mean normalised innovation squared (NIS) of the last ``window``
  samples is below the 99 % point of its chi-square distribution (3 ``window`` degrees
  of freedom, over ``window``); a filter whose model does not fit the measurements
  (a wrong box, a fault, a forged state) fails it;
- ``confident``: consistent, and the standard deviations of E0, c_tilde and v0 are
  below ``confident_std``, after at least ``window`` samples.

An adaptive tree takes the estimate only when it is confident, and falls back to its
prior box otherwise.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from kite_control.estimation.ekf import Estimate, EKFSettings, KiteEKF
from kite_plant.params import SettingsError, check_int, check_real

#: The parameters' random walk per sample in a loop (E0, c_tilde, v0): the wind's is the
#: change of the study's sinusoid (5 m/s at 0.1 Hz: up to 0.94 m/s per 0.3 s sample);
#: with the EKF's default 0.3 m/s the NIS test fails there (too sure of a moving wind).
LOOP_Q_PARAM = (1e-3, 1e-5, 1.0)
#: E0's drift rate in a loop: prior standard deviation [1/s] and random walk per sample
#: [1/s]. Without the rate state the random-walk E0 lags a drift of 0.01/s by up to 0.6
#: (seed-7 draws, docs/design.md, adaptive tree); with it the lag goes, and a plant
#: without drift is estimated as well as before.
LOOP_E0_RATE = (0.01, 1e-5)
#: z of the one-sided 99 % point of the standard normal distribution.
Z_99 = 2.3263478740408408


def chi2_quantile_99(dof: int) -> float:
    """The 99 % point of chi-square with ``dof`` degrees of freedom (Wilson-Hilferty:
    within 0.3 % of the exact value from 3 degrees of freedom up)."""
    a = 2.0 / (9.0 * dof)
    return dof * (1.0 - a + Z_99 * math.sqrt(a)) ** 3


@dataclass(frozen=True)
class Judgement:
    """Whether the last estimate is consistent and confident, with the figures."""

    samples: int
    nis_mean: float
    nis_limit: float
    consistent: bool
    confident: bool


@dataclass(frozen=True)
class OnlineSettings:
    """``window`` samples of the NIS test; ``confident_std``: the largest standard
    deviations of E0, c_tilde, v0 of a confident estimate."""

    window: int = 20
    confident_std: tuple[float, float, float] = (0.5, 0.005, 2.0)

    def __post_init__(self) -> None:
        check_int('window', self.window, 1, 10000)
        if len(self.confident_std) != 3:
            raise SettingsError('confident_std', self.confident_std, 'three numbers')
        for i, v in enumerate(self.confident_std):
            check_real(f'confident_std[{i}]', v, 0.0, 1e3, low_open=True)


class OnlineEstimator:
    """The EKF fed with (state, input) pairs as they come; see the module docstring."""

    def __init__(self, ekf_settings: EKFSettings | None = None,
                 settings: OnlineSettings | None = None, model=None) -> None:
        self.ekf = KiteEKF(model=model, settings=ekf_settings)
        self.settings = settings or OnlineSettings()
        self.Ts = self.ekf.settings.Ts
        self._inputs: dict[int, float] = {}      # sample index -> applied input
        self._waiting: list[tuple[int, np.ndarray]] = []
        self._nis: deque[float] = deque(maxlen=self.settings.window)
        self.samples = 0
        self.last_k: int | None = None
        self.last: Estimate | None = None
        self.dropped = 0   # states that could not be paired with their input

    def _index(self, t: float) -> int:
        return int(round(t / self.Ts))

    def applied(self, t: float, u: float) -> list[tuple[float, Estimate]]:
        """The input applied over the sample that starts at ``t`` [s]; returns the
        estimates of the states that waited for it ((stamp, estimate) pairs)."""
        if math.isfinite(u):
            self._inputs[self._index(t)] = float(u)
        return self._drain()

    def measured(self, t: float, y) -> list[tuple[float, Estimate]]:
        """The state measured at ``t`` [s]; returns the estimates it made possible."""
        self._waiting.append((self._index(t), np.asarray(y, dtype=float)))
        self._waiting.sort(key=lambda w: w[0])
        return self._drain()

    def _drain(self) -> list[tuple[float, Estimate]]:
        out = []
        while self._waiting:
            k, y = self._waiting[0]
            if self.last_k is not None and k <= self.last_k:
                self._waiting.pop(0)     # (a duplicate or an old state)
                continue
            if self.last_k is None:
                u = None                 # the first state starts the filter
            elif k - 1 in self._inputs and k == self.last_k + 1:
                u = self._inputs[k - 1]
            elif len(self._waiting) > 3:
                # the input never came (or samples were missed): restart from this state
                self.dropped += 1
                u = None
            else:
                break
            self._waiting.pop(0)
            self.last = self.ekf.step(y, u)
            if u is None:
                self._nis.clear()
            else:
                self._nis.append(self.last.nis)
            self.samples = self.samples + 1 if u is not None else 1
            self.last_k = k
            for old in [i for i in self._inputs if i < k - 1]:
                del self._inputs[old]
            out.append((k * self.Ts, self.last))
        return out

    def judgement(self) -> Judgement:
        """Whether the last estimate can be trusted (see the module docstring)."""
        w = len(self._nis)
        if self.last is None or w == 0:
            return Judgement(self.samples, math.nan, math.nan, False, False)
        mean = float(np.mean(self._nis))
        limit = chi2_quantile_99(3 * w) / w
        consistent = mean <= limit
        std = self.last.p_std
        confident = (consistent and w >= self.settings.window
                     and bool(np.all(std <= np.asarray(self.settings.confident_std))))
        return Judgement(self.samples, mean, limit, consistent, confident)

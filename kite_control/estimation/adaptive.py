"""An adaptive scenario tree (ROS-free): the multi-stage NMPC's box shrunk toward the
online estimate of E0 and c_tilde once that estimate can be trusted.

With ``adaptation: {kind: box}`` in a design, each step plans over the branches of
:func:`adapted_branch_values`: per parameter (E0, c_tilde) the interval
``estimate +- max(k_sigma * std, min_half_width)`` cut to the prior box, the tree's
values mapped into it (its lowest value to the interval's low end, its highest to the
high end). So the adapted box never leaves the prior box and is never narrower than the
estimate's own uncertainty allows. With ``drift_lookahead_s`` T > 0 and an estimate of
E0's drift rate r (``E0_rate``, ``E0_rate_std``), E0's interval spans the estimate now
and T ahead: ``[min(E0, E0 + r T) - half, max(E0, E0 + r T) + half]`` with ``half`` from
the standard deviation of E0 + r T: a drifting kite is planned for where it will be
within the horizon, not where it was. The wind ``v0`` is never narrowed (it changes within a
flight): it keeps the prior's values, or with ``wind_margin`` [m/s] set, spans the prior's
interval joined with ``estimate +- max(k_sigma * std, wind_margin)``, so that a wind the
estimator sees beyond the prior's (a gust above its 15 m/s) is planned for. With the
parameters' box shrunk, the plans lose the slack the prior box's far corners gave
against such a wind and against what the tree leaves out (the wind's change within the
horizon, turbulence, the state estimate's error): ``height_margin`` [m] makes an adapted
step plan for h >= h_min + height_margin (the caller sets it on the controller,
:meth:`~kite_control.solvers.nmpc.EconomicNMPC.set_height_margin`, when
:attr:`AdaptedTree.adapted`).

It falls back to the prior box when the estimate is missing or stale (older than
``max_age_samples`` samples), not consistent with the measurements (the estimator's NIS
test), not yet confident, or outside the prior box.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from kite_plant.params import PARAMETER_RANGES, SettingsError, check_int, check_real

ADAPTATION_KINDS = ('box',)
#: The adapted parameters and their columns in a tree's branch values.
ADAPTED = {'E0': 0, 'c_tilde': 1}
#: The wind's column, and the lowest wind [m/s] a widened branch plans for.
WIND = 2
WIND_FLOOR = 1.0


@dataclass(frozen=True)
class AdaptationSettings:
    """``k_sigma``: the adapted interval's half width in estimate standard deviations;
    ``min_half_width``: its least half width per parameter; ``max_age_samples``: an
    older estimate is stale; ``wind_margin`` [m/s]: None keeps the prior's wind values,
    a number widens them to cover the estimated wind (see the module docstring);
    ``height_margin`` [m]: an adapted step plans for h >= h_min + this;
    ``drift_lookahead_s`` [s]: E0's interval also covers its drift this far ahead."""

    kind: str = 'box'
    k_sigma: float = 3.0
    min_half_width: tuple[float, float] = (0.25, 0.002)
    max_age_samples: int = 2
    wind_margin: float | None = None
    height_margin: float = 0.0
    drift_lookahead_s: float = 0.0

    @classmethod
    def from_mapping(cls, data: Any) -> 'AdaptationSettings':
        """From a design's ``adaptation`` mapping; a bad key or value raises a
        SettingsError naming it (``adaptation.<key>``)."""
        if not isinstance(data, Mapping):
            raise SettingsError('adaptation', data, "a mapping such as {kind: box}")
        known = {'kind', 'k_sigma', 'min_half_width', 'max_age_samples', 'wind_margin',
                 'height_margin', 'drift_lookahead_s'}
        for key in data:
            if key not in known:
                raise SettingsError(f'adaptation.{key}', data[key], f'one of {sorted(known)}')
        d = cls()
        kind = data.get('kind', d.kind)
        if kind not in ADAPTATION_KINDS:
            raise SettingsError('adaptation.kind', kind, f'one of {list(ADAPTATION_KINDS)}')
        half = data.get('min_half_width', {})
        if not isinstance(half, Mapping) or set(half) - set(ADAPTED):
            raise SettingsError('adaptation.min_half_width', half,
                                f'a mapping of {list(ADAPTED)} to half widths')
        widths = tuple(check_real(f'adaptation.min_half_width.{n}',
                                  half.get(n, d.min_half_width[i]), 0.0, 100.0, low_open=True)
                       for i, n in enumerate(ADAPTED))
        return cls(kind=kind,
                   k_sigma=check_real('adaptation.k_sigma', data.get('k_sigma', d.k_sigma),
                                      0.0, 100.0, low_open=True),
                   min_half_width=widths,
                   max_age_samples=check_int('adaptation.max_age_samples',
                                             data.get('max_age_samples', d.max_age_samples),
                                             0, 1000),
                   wind_margin=None if data.get('wind_margin') is None else check_real(
                       'adaptation.wind_margin', data['wind_margin'], 0.0, 100.0),
                   height_margin=check_real('adaptation.height_margin',
                                            data.get('height_margin', d.height_margin),
                                            0.0, 100.0),
                   drift_lookahead_s=check_real(
                       'adaptation.drift_lookahead_s',
                       data.get('drift_lookahead_s', d.drift_lookahead_s), 0.0, 3600.0))

    def as_dict(self) -> dict:
        out = {'kind': self.kind, 'k_sigma': self.k_sigma,
               'min_half_width': dict(zip(ADAPTED, self.min_half_width)),
               'max_age_samples': self.max_age_samples}
        if self.wind_margin is not None:
            out['wind_margin'] = self.wind_margin
        if self.height_margin:
            out['height_margin'] = self.height_margin
        if self.drift_lookahead_s:
            out['drift_lookahead_s'] = self.drift_lookahead_s
        return out


@dataclass(frozen=True)
class AdaptedTree:
    """The branch values to plan over, whether they are adapted, and why (or why not)."""

    values: np.ndarray
    adapted: bool
    reason: str

    def box(self) -> dict[str, tuple[float, float]]:
        v = self.values
        return {n: (float(v[:, i].min()), float(v[:, i].max()))
                for i, n in enumerate(('E0', 'c_tilde', 'v0'))}


def adapted_branch_values(prior: np.ndarray, estimate: Mapping[str, Any] | None,
                          age_samples: float, settings: AdaptationSettings) -> AdaptedTree:
    """The branches to plan over: ``prior`` (the tree's own, rows ``[E0, c_tilde, v0]``)
    adapted to ``estimate`` (the estimator's values: ``E0``, ``E0_std``, ``c_tilde``,
    ``c_tilde_std``, ``consistent``, ``confident``), ``age_samples`` old; see the module
    docstring for when it falls back to ``prior``."""
    prior = np.asarray(prior, dtype=float)
    if estimate is None:
        return AdaptedTree(prior, False, 'no estimate')
    if not age_samples <= settings.max_age_samples:
        return AdaptedTree(prior, False, f'estimate {age_samples:g} samples old')
    if estimate.get('consistent') is not True:
        return AdaptedTree(prior, False, 'estimate inconsistent with the measurements')
    if estimate.get('confident') is not True:
        return AdaptedTree(prior, False, 'estimate not confident yet')
    out = prior.copy()
    for i, (name, col) in enumerate(ADAPTED.items()):
        found = _value_and_std(estimate, name)
        if found is None:
            return AdaptedTree(prior, False, f'estimate of {name} missing')
        value, std = found
        lo0, hi0 = float(prior[:, col].min()), float(prior[:, col].max())
        if hi0 <= lo0:
            continue   # (not uncertain in this tree)
        ahead = value
        if name == 'E0' and settings.drift_lookahead_s > 0:
            rate = _value_and_std(estimate, 'E0_rate')
            if rate is None:
                return AdaptedTree(prior, False, 'estimate of E0_rate missing')
            T = settings.drift_lookahead_s
            ahead = value + rate[0] * T
            std = float(np.hypot(std, T * rate[1]))
        half = max(settings.k_sigma * std, settings.min_half_width[i])
        lo = max(lo0, min(value, ahead) - half)
        hi = min(hi0, max(value, ahead) + half)
        if hi <= lo:
            return AdaptedTree(prior, False, f'estimate of {name} outside the prior box')
        out[:, col] = _mapped(prior[:, col], lo, hi)
    if settings.wind_margin is not None:
        found = _value_and_std(estimate, 'v0')
        if found is None:
            return AdaptedTree(prior, False, 'estimate of v0 missing')
        value, std = found
        col = prior[:, WIND]
        half = max(settings.k_sigma * std, settings.wind_margin)
        lo = max(min(float(col.min()), value - half), WIND_FLOOR)
        hi = min(max(float(col.max()), value + half), PARAMETER_RANGES['v0'][1])
        if col.max() > col.min():
            out[:, WIND] = _mapped(col, lo, hi)
    return AdaptedTree(out, True, 'adapted')


def _value_and_std(estimate: Mapping[str, Any], name: str) -> tuple[float, float] | None:
    """The estimate of ``name`` and its standard deviation, or None when either is
    missing, not finite, or the deviation is negative."""
    value, std = estimate.get(name), estimate.get(f'{name}_std')
    if not (isinstance(value, (int, float)) and isinstance(std, (int, float))
            and np.isfinite(value) and np.isfinite(std) and std >= 0):
        return None
    return float(value), float(std)


def _mapped(col: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """A tree's values of one parameter mapped onto [lo, hi] (its lowest to lo, its
    highest to hi; the column is not constant)."""
    lo0, hi0 = float(col.min()), float(col.max())
    return lo + (col - lo0) / (hi0 - lo0) * (hi - lo)

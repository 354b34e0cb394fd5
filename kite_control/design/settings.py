"""The one place where YAML becomes validated settings.

A controller design file (``config/<design>.yaml``)::

    name: standard_1
    horizon: 40                 # N, samples
    Ts: 0.3                     # s
    collocation: {scheme: radau, degree: 3, elements: 1}
    cost_sample: start          # thrust at the start (or end) of each sample
    model: {E0: 5.0, c_tilde: 0.028, v0: 10.0}   # the controller's nominal model
    uncertainty:                # optional: multi-stage scenario values per parameter
      E0: [3.0, 7.0]
      c_tilde: [0.005, 0.04]
      v0: [5.0, 15.0]
    robust_horizon: 1
    shared_inputs: 1            # first inputs common to all scenarios (1: the first only)
    weights: null               # scenario weights (equal when null)
    solver: {backend: ipopt, tol: 1.0e-8, max_iter: 1000, first_max_iter: 3000}
    fallback: shifted_plan      # shifted_plan | last_iterate
    height_constraint: hard     # hard | soften_on_failure | soft (see below)
    min_glide_ratio: null       # keep E = E0 - c_tilde u^2 >= this in every scenario
    adaptation: null            # {kind: box, k_sigma: 3, min_half_width: {E0: 0.25,
                                #  c_tilde: 0.002}, max_age_samples: 2}: the tree's box
                                # shrunk toward the estimator's (kite_control.estimation)
    soft_height_weight: 1.0     # L1 penalty per metre and sample when softened
                                # (1 = 100 kN of average thrust)
    soft_retries: 8             # 'soft': other guesses tried when a step ends softened
    soft_retry_above_m: 0.0     # ... by more than this many metres [m]
    soft_retry_cooldown: 0      # softened steps not retried after a step whose retries all failed

Every field is checked; a bad one raises :class:`SettingsError` naming the field,
the value and the allowed range.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import yaml

from kite_control.design.ipopt_options import check_ipopt_options
from kite_control.estimation.adaptive import AdaptationSettings
from kite_control.solvers.nmpc import HEIGHT_MODES, MAX_SOFT_RETRIES
from kite_plant.model import KiteModel, UNCERTAIN_NAMES
from kite_plant.params import (TS_DEFAULT, TS_RANGE, KiteParameters, SettingsError, check_int,
                               check_real)

PACKAGE = 'kite_towing'
SOLVER_BACKENDS = ('ipopt', 'fast')
SOLVER_OPTION_GROUPS = ('ipopt', 'fast')   # solver.ipopt: IPOPT options; solver.fast: fast path
FALLBACKS = ('shifted_plan', 'last_iterate')
SCHEMES = ('radau', 'legendre')
COST_SAMPLES = ('start', 'end')


def config_dir() -> Path:
    """The package's config folder: the source tree's ``config/``, else the installed
    ``share/kite_towing/config``."""
    src = Path(__file__).resolve().parents[2] / 'config'
    if src.is_dir():
        return src
    for prefix in [sys.prefix, *os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)]:
        if prefix:
            p = Path(prefix) / 'share' / PACKAGE / 'config'
            if p.is_dir():
                return p
    raise SettingsError('config_dir', str(src), f"a folder holding the {PACKAGE} config files")


def available_designs() -> list[str]:
    return sorted(p.stem for p in config_dir().glob('*.yaml') if not p.stem.startswith('scenario'))


def resolve_design(design: str) -> Path:
    """A design name (``standard_1``) or a path to a YAML file -> the file's path."""
    p = Path(design)
    if p.suffix in ('.yaml', '.yml'):
        if not p.is_file():
            raise SettingsError('design', design, "an existing YAML file")
        return p
    candidate = config_dir() / f'{design}.yaml'
    if not candidate.is_file():
        raise SettingsError('design', design, f"one of {available_designs()} or a YAML file path")
    return candidate


def load_yaml(path: Path) -> dict:
    try:
        with open(path, encoding='utf-8') as f:
            data = yaml.safe_load(f)
    except yaml.YAMLError as err:
        raise SettingsError('file', str(path), f"valid YAML ({err})") from None
    except OSError as err:
        raise SettingsError('file', str(path), f"a readable file ({err.strerror})") from None
    if not isinstance(data, dict):
        raise SettingsError('file', str(path), "a YAML mapping at the top level")
    return data


@dataclass(frozen=True)
class SolverSettings:
    backend: str = 'ipopt'
    tol: float = 1e-8
    max_iter: int = 1000
    first_max_iter: int = 3000
    options: dict = field(default_factory=dict)  # backend-specific extras


@dataclass(frozen=True)
class ControllerSettings:
    """A validated controller design."""

    name: str
    horizon: int
    Ts: float
    scheme: str
    degree: int
    elements: int
    cost_sample: str
    model: KiteParameters
    uncertainty: dict[str, list[float]] | None
    robust_horizon: int
    weights: list[float] | None
    solver: SolverSettings
    fallback: str
    height_constraint: str = 'hard'
    soft_height_weight: float = 1.0
    soft_retries: int = MAX_SOFT_RETRIES
    soft_retry_above_m: float = 0.0
    soft_retry_cooldown: int = 0
    shared_inputs: int = 1
    min_glide_ratio: float | None = None
    adaptation: AdaptationSettings | None = None
    #: 'estimate': the controller solves from the estimator's state (kite-run switches
    #: the estimator on, as ``--controller-state estimate``); 'measured' by default.
    state_source: str = 'measured'

    @property
    def multistage(self) -> bool:
        return self.uncertainty is not None

    def scenario_values(self) -> dict[str, list[float]]:
        """Per-parameter value sets of the tree (the nominal value where not uncertain)."""
        nominal = KiteModel.uncertain_vector(self.model)
        values = {n: [float(v)] for n, v in zip(UNCERTAIN_NAMES, nominal)}
        if self.uncertainty:
            values.update(self.uncertainty)
        return values

    def box(self) -> dict[str, tuple[float, float]] | None:
        """The parameter box the tree is robust over, (low, high) per uncertain parameter
        (the nominal value where a parameter is not uncertain); None for a nominal design."""
        if not self.multistage:
            return None
        return {n: (min(v), max(v)) for n, v in self.scenario_values().items()}

    def as_dict(self) -> dict:
        return {
            'name': self.name, 'horizon': self.horizon, 'Ts': self.Ts,
            'collocation': {'scheme': self.scheme, 'degree': self.degree,
                            'elements': self.elements},
            'cost_sample': self.cost_sample, 'model': self.model.as_dict(),
            'uncertainty': self.uncertainty, 'robust_horizon': self.robust_horizon,
            'shared_inputs': self.shared_inputs, 'min_glide_ratio': self.min_glide_ratio,
            'adaptation': self.adaptation.as_dict() if self.adaptation else None,
            'weights': self.weights,
            'solver': {'backend': self.solver.backend, 'tol': self.solver.tol,
                       'max_iter': self.solver.max_iter,
                       'first_max_iter': self.solver.first_max_iter, **self.solver.options},
            'fallback': self.fallback, 'height_constraint': self.height_constraint,
            'soft_height_weight': self.soft_height_weight, 'soft_retries': self.soft_retries,
            'soft_retry_above_m': self.soft_retry_above_m,
            'soft_retry_cooldown': self.soft_retry_cooldown,
            # (left out at its default, so that the runs of the designs before it stay
            # finished in a study that resumes)
            **({} if self.state_source == 'measured' else {'state_source': self.state_source}),
        }

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> 'ControllerSettings':
        data = dict(data)
        known = {'name', 'horizon', 'Ts', 'collocation', 'cost_sample', 'model', 'uncertainty',
                 'robust_horizon', 'weights', 'solver', 'fallback', 'height_constraint',
                 'soft_height_weight', 'soft_retries', 'soft_retry_above_m',
                 'soft_retry_cooldown', 'shared_inputs', 'min_glide_ratio', 'adaptation',
                 'state_source', 'description'}
        for key in data:
            if key not in known:
                raise SettingsError(key, data[key], f"one of the keys {sorted(known)}")
        name = data.get('name', 'controller')
        if not isinstance(name, str) or not name:
            raise SettingsError('name', name, "a non-empty string")
        horizon = check_int('horizon', data.get('horizon', 40), 1, 1000)
        Ts = check_real('Ts', data.get('Ts', TS_DEFAULT), *TS_RANGE)
        coll = data.get('collocation') or {}
        if not isinstance(coll, Mapping):
            raise SettingsError('collocation', coll, "a mapping with scheme, degree, elements")
        check_keys('collocation', coll, COLLOCATION_KEYS)
        scheme = coll.get('scheme', 'radau')
        if scheme not in SCHEMES:
            raise SettingsError('collocation.scheme', scheme, f"one of {list(SCHEMES)}")
        degree = check_int('collocation.degree', coll.get('degree', 3), 1, 9)
        elements = check_int('collocation.elements', coll.get('elements', 1), 1, 20)
        cost_sample = data.get('cost_sample', 'start')
        if cost_sample not in COST_SAMPLES:
            raise SettingsError('cost_sample', cost_sample, f"one of {list(COST_SAMPLES)}")
        model = KiteParameters.from_mapping(data.get('model') or {}, where='model')
        unc = data.get('uncertainty')
        uncertainty = None
        if unc:
            if not isinstance(unc, Mapping):
                raise SettingsError('uncertainty', unc, "a mapping of parameter -> list of values")
            uncertainty = {}
            for key, vals in unc.items():
                if key not in UNCERTAIN_NAMES:
                    raise SettingsError(f'uncertainty.{key}', vals,
                                        f"one of the parameters {list(UNCERTAIN_NAMES)}")
                if not isinstance(vals, (list, tuple)) or not vals:
                    raise SettingsError(f'uncertainty.{key}', vals, "a non-empty list of values")
                checked = []
                for i, v in enumerate(vals):
                    # Each value must make a valid parameter set on its own.
                    try:
                        model.replace(**{key: v})
                    except SettingsError as err:
                        raise SettingsError(f'uncertainty.{key}[{i}]', v, err.allowed) from None
                    checked.append(float(v))
                uncertainty[key] = checked
        robust_horizon = check_int('robust_horizon', data.get('robust_horizon', 1), 0, horizon)
        if uncertainty and robust_horizon == 0:
            raise SettingsError('robust_horizon', 0, f"an integer in [1, {horizon}] when "
                                "uncertainty is given")
        shared_inputs = check_int('shared_inputs', data.get('shared_inputs', 1), 1, horizon)
        if shared_inputs > 1 and not uncertainty:
            raise SettingsError('shared_inputs', shared_inputs,
                                "1 when no uncertainty is given (a single scenario)")
        glide = data.get('min_glide_ratio')
        if glide is not None:
            lowest = min([model.E0] + list((uncertainty or {}).get('E0', [])))
            glide = check_real('min_glide_ratio', glide, 0.0, lowest, high_open=True)
        weights = _weights(data.get('weights'), scenario_count(uncertainty, robust_horizon))
        solver = _solver_settings(data.get('solver') or {})
        fallback = data.get('fallback', 'shifted_plan')
        if fallback not in FALLBACKS:
            raise SettingsError('fallback', fallback, f"one of {list(FALLBACKS)}")
        height = data.get('height_constraint', cls.height_constraint)
        if height not in HEIGHT_MODES:
            raise SettingsError('height_constraint', height, f"one of {list(HEIGHT_MODES)}")
        soft = check_real('soft_height_weight',
                          data.get('soft_height_weight', cls.soft_height_weight), 0.0, 1e6,
                          low_open=True)
        retries = check_int('soft_retries', data.get('soft_retries', cls.soft_retries), 0,
                            MAX_SOFT_RETRIES)
        above = check_real('soft_retry_above_m',
                           data.get('soft_retry_above_m', cls.soft_retry_above_m), 0.0, 1e3)
        cooldown = check_int('soft_retry_cooldown',
                             data.get('soft_retry_cooldown', cls.soft_retry_cooldown), 0, 1000)
        adaptation = None
        if data.get('adaptation') is not None:
            adaptation = AdaptationSettings.from_mapping(data['adaptation'])
            if not uncertainty:
                raise SettingsError('adaptation', data['adaptation'],
                                    'null for a design without uncertainty (nothing to adapt)')
            if solver.backend != 'ipopt':
                raise SettingsError('adaptation', data['adaptation'],
                                    "null unless solver.backend is 'ipopt' (the fast path "
                                    "plans over a fixed tree)")
        state_source = data.get('state_source', cls.state_source)
        if state_source not in STATE_SOURCES:
            raise SettingsError('state_source', state_source, f"one of {list(STATE_SOURCES)}")
        settings = cls(name=name, horizon=horizon, Ts=Ts, scheme=scheme, degree=degree,
                       elements=elements, cost_sample=cost_sample, model=model,
                       uncertainty=uncertainty, robust_horizon=robust_horizon,
                       weights=weights, solver=solver, fallback=fallback,
                       height_constraint=height, soft_height_weight=soft,
                       soft_retries=retries, soft_retry_above_m=above,
                       soft_retry_cooldown=cooldown, shared_inputs=shared_inputs,
                       min_glide_ratio=glide, adaptation=adaptation,
                       state_source=state_source)
        return settings


#: Where a design's controller takes its state from.
STATE_SOURCES = ('measured', 'estimate')
#: The keys of a design's ``collocation`` mapping.
COLLOCATION_KEYS = ('scheme', 'degree', 'elements')
#: The most scenarios a design's tree may have (as :class:`ScenarioTree` allows).
MAX_SCENARIOS = 4096


def check_keys(where: str, data: Mapping[str, Any], known: Any) -> None:
    """Refuse a key of ``data`` not in ``known``, naming it ``where.key``."""
    for key in data:
        if key not in known:
            raise SettingsError(f'{where}.{key}', data[key], f"one of the keys {sorted(known)}")


def scenario_count(uncertainty: Mapping[str, list] | None, robust_horizon: int) -> int:
    """Scenarios of the tree a design describes (1 without uncertainty)."""
    branches = 1
    for values in (uncertainty or {}).values():
        branches *= len(values)
    count = 1 if branches == 1 else branches ** robust_horizon
    if count > MAX_SCENARIOS:
        raise SettingsError('robust_horizon', robust_horizon,
                            f"values giving at most {MAX_SCENARIOS} scenarios (here {count})")
    return count


def _weights(weights: Any, scenarios: int) -> list[float] | None:
    """Scenario weights: one per scenario, non-negative, finite, with a positive sum."""
    if weights is None:
        return None
    allowed = (f"null or a list of {scenarios} non-negative finite numbers (one per "
               f"scenario), not all zero")
    if not isinstance(weights, (list, tuple)) or len(weights) != scenarios:
        raise SettingsError('weights', weights, allowed)
    checked = [check_real(f'weights[{i}]', w, 0.0, 1e9) for i, w in enumerate(weights)]
    if sum(checked) <= 0.0:
        raise SettingsError('weights', weights, allowed)
    return checked


def _solver_settings(data: Mapping[str, Any]) -> SolverSettings:
    if not isinstance(data, Mapping):
        raise SettingsError('solver', data, "a mapping")
    data = dict(data)
    backend = data.pop('backend', 'ipopt')
    if backend not in SOLVER_BACKENDS:
        raise SettingsError('solver.backend', backend, f"one of {list(SOLVER_BACKENDS)}")
    tol = check_real('solver.tol', data.pop('tol', 1e-8), 0.0, 1.0, low_open=True)
    max_iter = check_int('solver.max_iter', data.pop('max_iter', 1000), 1, 100000)
    first = check_int('solver.first_max_iter', data.pop('first_max_iter', 3000), 1, 100000)
    # The rest: IPOPT's own options (solver.ipopt) and the fast path's (solver.fast,
    # checked against its option names when the controller is built).
    keys = sorted(['backend', 'tol', 'max_iter', 'first_max_iter', *SOLVER_OPTION_GROUPS])
    for key, value in data.items():
        if key not in SOLVER_OPTION_GROUPS:
            raise SettingsError(f'solver.{key}', value, f"one of the keys {keys}")
        if not isinstance(value, Mapping):
            raise SettingsError(f'solver.{key}', value, "a mapping of option -> value")
    if 'fast' in data and backend != 'fast':
        raise SettingsError('solver.fast', data['fast'],
                            "given only with backend: fast (it holds the fast path's options)")
    if data.get('ipopt'):
        data['ipopt'] = check_ipopt_options('solver.ipopt', data['ipopt'])
    realtime = (data.get('fast') or {}).get('realtime_ipopt')
    if isinstance(realtime, Mapping) and realtime:
        data['fast'] = {**data['fast'], 'realtime_ipopt': check_ipopt_options(
            'solver.fast.realtime_ipopt', realtime)}
    return SolverSettings(backend=backend, tol=tol, max_iter=max_iter, first_max_iter=first,
                          options=data)


def load_controller_settings(design: str) -> ControllerSettings:
    """Load and validate a design by name (``config/<name>.yaml``) or file path.

    A design may start from another one: ``extends: <design name or YAML path>`` takes
    that design's keys, and the file's own keys replace them (mappings such as
    ``solver`` are merged key by key)."""
    return ControllerSettings.from_mapping(design_mapping(design))


def design_mapping(design: str, _seen: tuple[Path, ...] = ()) -> dict:
    """The YAML mapping of a design with its ``extends`` chain resolved."""
    path = resolve_design(design).resolve()
    if path in _seen:
        chain = ' -> '.join(str(p.name) for p in (*_seen, path))
        raise SettingsError('extends', design, f"a design that does not extend itself ({chain})")
    data = load_yaml(path)
    base = data.pop('extends', None)
    if base is None:
        return data
    if not isinstance(base, str) or not base:
        raise SettingsError('extends', base, "a design name or a YAML file path")
    if base.endswith(('.yaml', '.yml')) and not Path(base).is_absolute():
        base = str(path.parent / base)
    return _merged(design_mapping(base, (*_seen, path)), data)


def _merged(base: Mapping[str, Any], own: Mapping[str, Any]) -> dict:
    out = dict(base)
    for key, value in own.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merged(out[key], value)
        else:
            out[key] = value
    return out

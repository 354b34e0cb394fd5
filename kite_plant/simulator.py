"""The plant: the kite model integrated with CVODES (SUNDIALS) sample by sample.

``x_next = simulator.step(u)``: the input is held over the sample of length ``Ts``,
the wind is sampled at the start of the sample and held, the true parameters may
drift linearly in time. The controller's discretisation plays no part here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from kite_plant.model import KiteModel
from kite_plant.params import TS_DEFAULT, KiteParameters, SettingsError, check_real
from kite_plant.wind import ConstantWind, WindModel

DEFAULT_X_INIT_DEG = (20.0, 30.0, 0.0)


def check_x0_deg(field: str, x0) -> tuple[float, float, float]:
    """An initial state ``[theta, phi, psi]`` in degrees, each within its range."""
    if isinstance(x0, (str, bytes)) or not hasattr(x0, '__len__') or len(x0) != 3:
        raise SettingsError(field, x0, 'three numbers [theta, phi, psi] in degrees')
    return (check_real(f'{field}.theta', x0[0], 0.0, 90.0, low_open=True, high_open=True),
            check_real(f'{field}.phi', x0[1], -90.0, 90.0),
            check_real(f'{field}.psi', x0[2], -3600.0, 3600.0))


#: Largest measurement noise std [deg] (the simulator's 1 rad).
NOISE_STD_MAX_DEG = math.degrees(1.0)
#: Drift rates accepted [1/s] (the plant node's parameter ranges).
DRIFT_RANGES = {'E0_rate': (-1.0, 1.0), 'c_tilde_rate': (-0.01, 0.01)}
STATE_NAMES = ('theta', 'phi', 'psi')


def check_noise_std_deg(field: str, std) -> tuple[float, float, float]:
    """Measurement noise std ``[theta, phi, psi]`` in degrees, each finite and >= 0."""
    if isinstance(std, (str, bytes)) or not hasattr(std, '__len__') or len(std) != 3:
        raise SettingsError(field, std, 'three numbers [theta, phi, psi] in degrees')
    return tuple(check_real(f'{field}.{name}', v, 0.0, NOISE_STD_MAX_DEG)  # type: ignore
                 for name, v in zip(STATE_NAMES, std))


def check_drift(field: str, drift) -> dict[str, float]:
    """Drift rates by name (``E0_rate``, ``c_tilde_rate``) [1/s], each within its range."""
    if not hasattr(drift, 'items'):
        raise SettingsError(field, drift, f'a mapping with the keys {sorted(DRIFT_RANGES)}')
    checked = {}
    for key, value in drift.items():
        if key not in DRIFT_RANGES:
            raise SettingsError(f'{field}.{key}', value, f'one of the keys {sorted(DRIFT_RANGES)}')
        low, high = DRIFT_RANGES[key]
        checked[key] = check_real(f'{field}.{key}', value, low, high)
    return checked


@dataclass(frozen=True)
class Drift:
    """Linear drift of the true parameters: ``E0_rate`` [1/s], ``c_tilde_rate`` [1/s]."""

    E0_rate: float = 0.0
    c_tilde_rate: float = 0.0


@dataclass(frozen=True)
class Sample:
    """The plant at sample time ``t`` [s]: state ``x`` [rad], measured state ``y``
    (``x`` plus sensor noise) [rad], height [m] and wind ``v0`` [m/s]."""

    k: int
    t: float
    x: np.ndarray
    y: np.ndarray
    height: float
    v0: float
    E0: float
    c_tilde: float


@dataclass(frozen=True)
class Transition:
    """One applied sample: input ``u``, thrust at the sample start [N], next sample."""

    u: float
    thrust: float
    next: Sample  # noqa: A003 - public field, read as transition.next


@dataclass
class PlantSimulator:
    """Integrates the true kite with CVODES.

    ``params`` true parameters, ``wind`` the wind model (its speed replaces
    ``params.v0``), ``x0`` initial state [rad], ``Ts`` [s], ``tol`` CVODES abstol and
    reltol, ``noise_std`` per-state standard deviation of the measurement noise [rad],
    ``seed`` of the noise.
    """

    params: KiteParameters = field(default_factory=KiteParameters)
    wind: WindModel = field(default_factory=ConstantWind)
    x0: np.ndarray = field(default_factory=lambda: np.radians(DEFAULT_X_INIT_DEG))
    Ts: float = TS_DEFAULT
    tol: float = 1e-10
    drift: Drift = field(default_factory=Drift)
    noise_std: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 0

    def __post_init__(self) -> None:
        check_real('Ts', self.Ts, 0.0, 10.0, low_open=True)
        check_real('tol', self.tol, 0.0, 1e-10, low_open=True)
        x0 = np.asarray(self.x0, dtype=float).ravel()
        if x0.shape != (3,) or not np.isfinite(x0).all():
            raise SettingsError('x0', self.x0, "three finite angles [theta, phi, psi] in rad")
        check_real('x0.theta', x0[0], 0.0, math.pi / 2, low_open=True, high_open=True)
        check_real('x0.phi', x0[1], -math.pi / 2, math.pi / 2)
        self.x0 = x0
        for i, s in enumerate(self.noise_std):
            check_real(f'noise_std[{i}]', s, 0.0, 1.0)
        self.model = KiteModel.create(self.params)
        x = ca.SX.sym('x', 3)
        pu = ca.SX.sym('pu', 5)  # [u, E0, c_tilde, v0, duration]
        # Time scaled to [0, 1] so one integrator serves any (sub-)interval length.
        dae = {'x': x, 'p': pu, 'ode': pu[4] * self.model.ode(x, pu[0], pu[1:4])}
        self._integrator = ca.integrator('kite_plant', 'cvodes', dae, 0.0, 1.0,
                                         {'abstol': self.tol, 'reltol': self.tol,
                                          'max_num_steps': 100000})
        self.reset()

    def reset(self) -> Sample:
        self._rng = np.random.default_rng(self.seed)
        self._k = 0
        self._x = self.x0.copy()
        self.current = self._sample()
        return self.current

    def true_parameters(self, t: float) -> tuple[float, float]:
        """True ``(E0, c_tilde)`` at time ``t`` [s] (with drift)."""
        E0 = self.params.E0 + self.drift.E0_rate * t
        c = max(self.params.c_tilde + self.drift.c_tilde_rate * t, 0.0)
        return E0, c

    def _sample(self) -> Sample:
        t = self._k * self.Ts
        E0, c = self.true_parameters(t)
        noise = self._rng.standard_normal(3) * np.asarray(self.noise_std)
        return Sample(k=self._k, t=t, x=self._x.copy(), y=self._x + noise,
                      height=self.model.height_value(self._x), v0=float(self.wind.speed(t)),
                      E0=E0, c_tilde=c)

    def thrust(self, u: float) -> float:
        """Thrust [N] at the current sample with input ``u`` applied."""
        s = self.current
        return self.model.thrust_value(s.x, u, [s.E0, s.c_tilde, s.v0])

    def _clip(self, u: float) -> float:
        u = float(u)
        if not math.isfinite(u):
            raise ValueError(f"input u must be finite, got {u}")
        return float(np.clip(u, -self.params.u_max, self.params.u_max))

    def step(self, u: float) -> Transition:
        """Apply ``u`` over one sample; returns the thrust at the sample start and the
        next sample."""
        return self.step_piecewise([(0.0, u)])

    def step_piecewise(self, inputs: list[tuple[float, float]]) -> Transition:
        """Advance one sample with the input switching within it.

        ``inputs``: ``(offset [s], u)`` pairs sorted by offset, the first at offset 0;
        each input holds from its offset until the next one (real-time mode, where a
        command takes effect when it arrives). The thrust is taken at the sample start
        with the first input.
        """
        if not inputs or inputs[0][0] != 0.0:
            raise ValueError("inputs must start at offset 0")
        pieces = [(min(max(float(t), 0.0), self.Ts), self._clip(u)) for t, u in inputs]
        s = self.current
        thrust = self.thrust(pieces[0][1])
        x = s.x
        ends = [t for t, _ in pieces[1:]] + [self.Ts]
        for (t0, u), t1 in zip(pieces, ends):
            if t1 > t0:
                x = self._integrator(x0=x, p=[u, s.E0, s.c_tilde, s.v0, t1 - t0])['xf']
        self._x = np.asarray(x).ravel()
        self._k += 1
        self.current = self._sample()
        return Transition(u=pieces[-1][1], thrust=thrust, next=self.current)

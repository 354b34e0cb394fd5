"""An extended Kalman filter of the kite's state and its uncertain parameters (ROS-free).

The filter's state is ``z = [theta, phi, psi, E0, c_tilde, v0, E0_rate]``: the kite
model's state, the parameters the multi-stage tree is uncertain about (SPEC section 1)
and the rate [1/s] at which E0 drifts. The model propagates the first three over a
sample with the applied input held (RK4 in ``substeps``); the parameters follow random
walks (``q_param`` per sample), E0 also moves by ``Ts * E0_rate``, and the rate follows
its own random walk (``q_E0_rate``). With ``E0_rate_std`` 0 (the default) the rate stays
0 and E0 is a random walk alone; a random walk lags a drifting E0 by about its rate
over the filter's memory, a rate state follows it without that lag. The
measurement is the state ``[theta, phi, psi]`` with noise ``r_state``. What tells the
parameters apart: the wind speed enters theta's rate alone as ``v0 sin(theta) / L``,
the glide ratio ``E = E0 - c_tilde u^2`` the others through ``v0 E cos(theta)``, and
the steering loss through the inputs' variation.

``step(y, u)`` takes the measurement of sample k and the input applied over the sample
before it; its :class:`Estimate` has the state, the parameters, their covariance and the
normalised innovation squared (NIS, chi-square with 3 degrees of freedom for a
consistent filter), which an adaptive tree uses to judge the estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from kite_plant.model import KiteModel
from kite_plant.params import TS_DEFAULT, SettingsError, check_real

#: Where the parameter estimates are kept (the model's valid range, SPEC section 1).
PARAMETER_BOUNDS = {'E0': (0.5, 30.0), 'c_tilde': (0.0, 0.2), 'v0': (0.5, 60.0)}
PARAMETER_NAMES = tuple(PARAMETER_BOUNDS)
#: The filter's state: the kite's three angles, the three parameters, E0's drift rate.
N_Z = 7
#: The 95 % point of chi-square with 3 degrees of freedom (the NIS of one measurement).
NIS_95 = 7.814727903251178


@dataclass(frozen=True)
class EKFSettings:
    """``Ts`` [s]; prior ``E0``, ``c_tilde``, ``v0`` and their standard deviations
    ``prior_std``; ``q_param``: the parameters' random-walk standard deviation per
    sample (E0, c_tilde, v0); ``q_state`` [rad] per sample (the model error of the
    state's prediction); ``r_state`` [rad]: the measurement noise's standard deviation;
    ``substeps`` of RK4 per sample; ``E0_rate_std`` [1/s]: the prior standard deviation
    of E0's drift rate (0: no drift modelled), ``q_E0_rate`` [1/s]: its random walk per
    sample."""

    Ts: float = TS_DEFAULT
    E0: float = 5.0
    c_tilde: float = 0.028
    v0: float = 10.0
    prior_std: tuple[float, float, float] = (2.0, 0.02, 5.0)
    q_param: tuple[float, float, float] = (1e-3, 1e-5, 0.3)
    q_state: tuple[float, float, float] = (1e-4, 1e-4, 1e-4)
    r_state: tuple[float, float, float] = (math.radians(0.1), math.radians(0.1),
                                           math.radians(0.2))
    substeps: int = 4
    E0_rate_std: float = 0.0
    q_E0_rate: float = 0.0

    def __post_init__(self) -> None:
        for name, (lo, hi) in PARAMETER_BOUNDS.items():
            check_real(name, getattr(self, name), lo, hi)
        for field in ('prior_std', 'q_param', 'q_state', 'r_state'):
            values = getattr(self, field)
            if len(values) != 3:
                raise SettingsError(field, values, 'three numbers')
            positive = field in ('prior_std', 'r_state')
            for i, v in enumerate(values):
                check_real(f'{field}[{i}]', v, 0.0, 1e3, low_open=positive)
        check_real('E0_rate_std', self.E0_rate_std, 0.0, 1.0)
        check_real('q_E0_rate', self.q_E0_rate, 0.0, 1.0)


@dataclass(frozen=True)
class Estimate:
    """The filter's estimate after a sample: state ``x`` [rad], parameters ``p``
    ``[E0, c_tilde, v0]``, covariance ``P`` (7 x 7: state, parameters, E0's rate), the
    innovation [rad] of the last measurement, its NIS, and E0's drift rate [1/s]."""

    x: np.ndarray
    p: np.ndarray
    P: np.ndarray
    innovation: np.ndarray
    nis: float
    E0_rate: float = 0.0

    @property
    def E0_rate_std(self) -> float:
        """Standard deviation of the drift rate's estimate [1/s]."""
        return float(np.sqrt(max(self.P[6, 6], 0.0))) if self.P.shape[0] > 6 else 0.0

    @property
    def p_std(self) -> np.ndarray:
        """Standard deviations of the parameter estimates."""
        return np.sqrt(np.clip(np.diag(self.P)[3:6], 0.0, None))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


class KiteEKF:
    """The filter; ``reset(y)`` starts it at a measured state with the prior parameters
    (the first ``step`` does that when it has not been started)."""

    def __init__(self, model: KiteModel | None = None,
                 settings: EKFSettings | None = None) -> None:
        self.model = model or KiteModel.create()
        self.settings = s = settings or EKFSettings()
        z = ca.SX.sym('z', N_Z)
        u = ca.SX.sym('u')
        h = s.Ts / s.substeps
        x, p, rate = z[:3], z[3:6], z[6]
        for _ in range(s.substeps):
            k1 = self.model.ode(x, u, p)
            k2 = self.model.ode(x + h / 2 * k1, u, p)
            k3 = self.model.ode(x + h / 2 * k2, u, p)
            k4 = self.model.ode(x + h * k3, u, p)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        z_next = ca.vertcat(x, p[0] + s.Ts * rate, p[1:], rate)
        self._f = ca.Function('ekf_predict', [z, u], [z_next, ca.jacobian(z_next, z)])
        self.Q = np.diag(np.square(np.concatenate([s.q_state, s.q_param, [s.q_E0_rate]])))
        self.R = np.diag(np.square(s.r_state))
        self._lo = np.array([PARAMETER_BOUNDS[n][0] for n in PARAMETER_NAMES])
        self._hi = np.array([PARAMETER_BOUNDS[n][1] for n in PARAMETER_NAMES])
        self.z: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.last: Estimate | None = None

    def reset(self, y) -> None:
        s = self.settings
        self.z = np.concatenate([np.asarray(y, dtype=float), [s.E0, s.c_tilde, s.v0, 0.0]])
        self.P = np.diag(np.square(np.concatenate([s.r_state, s.prior_std, [s.E0_rate_std]])))

    def step(self, y, u: float | None) -> Estimate:
        """Fold in the measurement ``y`` of this sample, after predicting over the last
        sample with the input ``u`` applied during it (None: the first sample)."""
        y = np.asarray(y, dtype=float).ravel()
        if y.shape != (3,) or not np.isfinite(y).all():
            raise ValueError(f'measurement must be 3 finite numbers, got {y}')
        if self.z is None or u is None:
            self.reset(y)
        else:
            self._predict(float(u))
        innovation = y - self.z[:3]
        innovation[2] = _wrap(innovation[2])
        S = self.P[:3, :3] + self.R
        K = np.linalg.solve(S, self.P[:3, :]).T          # P H' S^-1 with H = [I 0]
        self.z = self.z + K @ innovation
        self.z[3:6] = np.clip(self.z[3:6], self._lo, self._hi)
        I_KH = np.eye(N_Z)
        I_KH[:, :3] -= K
        self.P = I_KH @ self.P @ I_KH.T + K @ self.R @ K.T  # Joseph form
        nis = float(innovation @ np.linalg.solve(S, innovation))
        self.last = Estimate(x=self.z[:3].copy(), p=self.z[3:6].copy(), P=self.P.copy(),
                             innovation=innovation, nis=nis, E0_rate=float(self.z[6]))
        return self.last

    def _predict(self, u: float) -> None:
        z_next, F = self._f(self.z, u)
        z_next = np.asarray(z_next, dtype=float).ravel()
        if not np.isfinite(z_next).all():
            # The prediction left the model's domain (theta at 0 or 90 deg): keep the
            # state, widen its uncertainty; the measurement takes over.
            self.P = self.P + np.diag(np.concatenate([np.full(3, 1.0), np.zeros(N_Z - 3)]))
            return
        F = np.asarray(F, dtype=float)
        self.z = z_next
        self.P = F @ self.P @ F.T + self.Q

"""Height-safety monitor (ROS-free): checks states and commands, predicts the height
under the worst case of the parameter ranges, and overrides the command with a
recovery law when the kite is predicted to cross h_min or the controller is unhealthy.

Checks per state: finite and physical (``state_problem``), not stale, time not going backwards, height against
``h_min + warn_margin_m`` (WARN) and ``h_min`` (ERROR), and a prediction: the model is
integrated (RK4) for every corner of the box of ``E0``, ``c_tilde``, ``v0`` with the
current command held for one sample and the recovery law flying for ``prediction_s``
after it; its minimum is the predicted worst-case height. A command whose prediction
stays above h_min leaves the kite recoverable whatever the parameters in the box. Checks per command: finite, within ``[-u_max, u_max]``, fresh (a command is
stale when none arrived for ``stale_command_s``, default 2 Ts).

A robust controller's own plan can stand in for the prediction: a successful solve of a
scenario tree that covers the monitor's box, with every scenario above h_min, certifies
its command (the controller publishes its status before its command).

Recovery law: :mod:`kite_plant.recovery` (heading turned up, toward psi = 0). Hand back: the override holds until the height is
at least ``h_min + safe_band_m``, the worst-case prediction with the controller's
command stays above h_min, and the controller has been healthy, for ``hold_samples``
consecutive samples (hysteresis). Every switch is logged with its reason.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from kite_plant.model import KiteModel, state_problem
from kite_plant.params import (DEFAULTS, PARAMETER_RANGES, TS_DEFAULT, TS_RANGE, UNCERTAINTY_BOX,
                               KiteParameters, SettingsError, check_int, check_real)
from kite_plant.recovery import RecoveryLaw

OK, WARN, ERROR, STALE = 'OK', 'WARN', 'ERROR', 'STALE'
_RANK = {OK: 0, WARN: 1, ERROR: 2, STALE: 3}


@dataclass(frozen=True)
class MonitorSettings:
    """``h_min`` [m], ``warn_margin_m`` [m], ``prediction_s`` [s] how long the recovery
    law flies in the worst-case prediction, parameter ranges (low, high) of E0, c_tilde, v0, ``Ts`` [s],
    ``stale_command_s`` / ``stale_state_s`` [s] (default 2 Ts), ``safe_band_m`` [m]
    above h_min to reach before handing back, ``hold_samples`` of health before
    handing back, recovery gains ``k_psi`` [1/rad], ``k_phi`` [-]."""

    h_min: float = DEFAULTS.h_min
    warn_margin_m: float = 10.0
    prediction_s: float = 4.0
    E0_range: tuple[float, float] = UNCERTAINTY_BOX['E0']
    c_tilde_range: tuple[float, float] = UNCERTAINTY_BOX['c_tilde']
    v0_range: tuple[float, float] = UNCERTAINTY_BOX['v0']
    Ts: float = TS_DEFAULT
    stale_command_s: float | None = None
    stale_state_s: float | None = None
    safe_band_m: float = 20.0
    hold_samples: int = 3
    k_psi: float = 8.0
    k_phi: float = 1.0
    u_max: float = DEFAULTS.u_max
    L: float = DEFAULTS.L

    def __post_init__(self) -> None:
        check_real('h_min', self.h_min, *PARAMETER_RANGES['h_min'][:2])
        check_real('warn_margin_m', self.warn_margin_m, 0.0, 1000.0)
        check_real('prediction_s', self.prediction_s, 0.0, 60.0)
        check_real('Ts', self.Ts, *TS_RANGE)
        check_real('safe_band_m', self.safe_band_m, 0.0, 1000.0)
        check_int('hold_samples', self.hold_samples, 0, 1000)
        check_real('k_psi', self.k_psi, 0.0, 1000.0, low_open=True)
        check_real('k_phi', self.k_phi, 0.0, 100.0)
        for name in ('E0_range', 'c_tilde_range', 'v0_range'):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
                raise SettingsError(name, [lo, hi], "[low, high] with low <= high")
        KiteParameters(E0=self.E0_range[0], c_tilde=self.c_tilde_range[1], v0=self.v0_range[0])
        KiteParameters(E0=self.E0_range[1], c_tilde=self.c_tilde_range[0], v0=self.v0_range[1])
        for name in ('stale_command_s', 'stale_state_s'):
            v = getattr(self, name)
            if v is None:
                object.__setattr__(self, name, 2.0 * self.Ts)
            else:
                check_real(name, v, 0.0, 3600.0, low_open=True)


@dataclass(frozen=True)
class Decision:
    """What the monitor forwards: ``u`` (the controller's or the recovery law's),
    ``override`` flag, the diagnostic ``level`` and ``message``, and the figures."""

    u: float
    override: bool
    level: str
    message: str
    values: dict


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


@dataclass
class HeightMonitor:
    settings: MonitorSettings = field(default_factory=MonitorSettings)

    def __post_init__(self) -> None:
        s = self.settings
        self.model = KiteModel.create(KiteParameters(h_min=s.h_min, L=s.L, u_max=s.u_max))
        self.corners = np.array(list(itertools.product(s.E0_range, s.c_tilde_range,
                                                       s.v0_range)), dtype=float)
        self._law = RecoveryLaw(s.k_psi, s.k_phi, s.u_max)
        self._rollout = self._build_rollout()
        self.overriding = False
        self.override_reason = ''
        self.overrides = 0          # samples overridden
        self.switches: list[tuple[float, str]] = []
        self._healthy_run = 0
        self.last_state_t: float | None = None
        self.last_cmd_u: float | None = None
        self.rejected_states = 0
        self.rejected_commands = 0
        self.x: np.ndarray | None = None

    # --- inputs -------------------------------------------------------------------
    def check_command(self, u: float) -> str | None:
        """Validate a controller command; returns a rejection reason or None."""
        if not math.isfinite(u):
            self.rejected_commands += 1
            return f'command not finite ({u})'
        if abs(u) > self.settings.u_max:
            self.rejected_commands += 1
            return f'command {u:g} outside [-{self.settings.u_max:g}, {self.settings.u_max:g}]'
        return None

    def state(self, t: float, x) -> str | None:
        """Register a state; returns a rejection reason or None."""
        problem = state_problem(x)
        if problem:
            self.rejected_states += 1
            return problem
        x = np.asarray(x, dtype=float)
        if self.last_state_t is not None and t < self.last_state_t:
            self.rejected_states += 1
            return f'state time went backwards ({t:g} s after {self.last_state_t:g} s)'
        self.last_state_t, self.x = t, x
        return None

    # --- prediction and recovery ----------------------------------------------------
    def _build_rollout(self) -> ca.Function:
        """CasADi function (x, u) -> worst-case min height: u held for one sample, then
        the recovery law for prediction_s, RK4 at 0.05 s, every corner of the box."""
        s = self.settings
        n_cmd = max(1, int(math.ceil(s.Ts / 0.05)))
        n_rec = int(math.ceil(s.prediction_s / 0.05))
        x = ca.SX.sym('x', 3)
        u = ca.SX.sym('u')
        p = ca.SX.sym('p', 3)
        ode = self.model.ode

        def rk4(xk, uk, h):
            k1 = ode(xk, uk, p)
            k2 = ode(xk + h / 2 * k1, uk, p)
            k3 = ode(xk + h / 2 * k2, uk, p)
            k4 = ode(xk + h * k3, uk, p)
            return xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

        def height(xk):
            return s.L * ca.sin(xk[0]) * ca.cos(xk[1])

        xk, hmin = x, height(x)
        for _ in range(n_cmd):
            xk = rk4(xk, u, s.Ts / n_cmd)
            hmin = ca.fmin(hmin, height(xk))
        step = ca.Function('recovery_step', [x, p], [rk4(x, self._law.expression(x), 0.05)])
        traj = step.mapaccum('recovery_rollout', n_rec)
        X = traj(xk, ca.repmat(p, 1, n_rec)) if n_rec else ca.SX(3, 0)
        if n_rec:
            hmin = ca.fmin(hmin, ca.mmin(s.L * ca.sin(X[0, :]) * ca.cos(X[1, :])))
        per_corner = ca.Function('corner_min_height', [x, u, p], [hmin])
        all_corners = per_corner.map(len(self.corners))
        P = ca.DM(self.corners.T)
        worst = ca.mmin(all_corners(x, u, P))
        return ca.Function('worst_case_min_height', [x, u], [worst]).expand()

    def predicted_min_height(self, x: np.ndarray, u: float) -> float:
        """Worst-case height over the corners of the parameter box when ``u`` is held for
        one sample and the recovery law flies afterwards for ``prediction_s`` (RK4).

        Above h_min means: applying ``u`` now still leaves the kite recoverable.
        """
        value = float(self._rollout(np.asarray(x, dtype=float), float(u)))
        return value if math.isfinite(value) else -math.inf

    def recovery_input(self, x: np.ndarray) -> float:
        """The recovery law: turn the kite's heading up (psi -> psi_ref near 0)."""
        return self._law(x)

    # --- decision -------------------------------------------------------------------
    def certifies(self, status: dict) -> bool:
        """Whether a controller status certifies its command: a successful robust solve
        (no fallback) whose plan keeps h_min in every scenario, over a box of scenarios
        that contains the monitor's box. Such a plan is itself a recovery for every
        corner, and a better one than the recovery law."""
        s = self.settings
        try:
            if not (status['success'] and not status['fallback']
                    and status['scenarios'] > 1
                    and status['predicted_min_height_m'] >= s.h_min - 0.01):
                return False
            for name, (lo, hi) in (('E0', s.E0_range), ('c_tilde', s.c_tilde_range),
                                   ('v0', s.v0_range)):
                if status[f'{name}_low'] > lo or status[f'{name}_high'] < hi:
                    return False
        except (KeyError, TypeError):
            return False
        return True

    def blind(self, x, reason: str) -> Decision:
        """The decision for a physical state that was refused (``reason``) while states
        keep coming and none is accepted: the monitor cannot see the kite as the plant
        reports it, so it flies the recovery law on that state (ERROR); the hand-back
        then needs ``hold_samples`` accepted healthy samples as after any override."""
        x = np.asarray(x, dtype=float)
        t = self.last_state_t or 0.0
        if not self.overriding:
            self.overriding = True
            self.override_reason = f'states refused ({reason})'
            self.switches.append((t, 'override: ' + self.override_reason))
        self._healthy_run = 0
        self.overrides += 1
        u = self.recovery_input(x)
        height = float(self.model.height_value(x))
        values = {'height_m': height, 'predicted_min_height_m': math.nan,
                  'controller_u': math.nan, 'controller_healthy': False, 'certified': False,
                  'u': u, 'override': True, 'overrides': self.overrides,
                  'rejected_states': self.rejected_states,
                  'rejected_commands': self.rejected_commands}
        return Decision(u=u, override=True, level=ERROR,
                        message=f'blind: states refused ({reason}); flying the recovery law',
                        values=values)

    def decide(self, u_ctrl: float | None, controller_healthy: bool,
               certified: bool = False) -> Decision:
        """Decide the command for the latest valid state, once per sample.

        ``u_ctrl``: the controller's answer to this state (None if it did not answer);
        ``controller_healthy``: it answered in time and its status is usable;
        ``certified``: its status certifies the command (:meth:`certifies`): then the
        monitor's own worst-case prediction does not trigger an override.
        """
        s = self.settings
        if self.x is None:
            return Decision(0.0, False, STALE, 'no state yet', {})
        x = self.x
        height = float(self.model.height_value(x))
        reasons: list[str] = []
        healthy = controller_healthy and u_ctrl is not None
        if not healthy:
            reasons.append('controller stale or unhealthy')
        if u_ctrl is not None:
            self.last_cmd_u = float(u_ctrl)
        u_eval = float(u_ctrl) if u_ctrl is not None else (self.last_cmd_u or 0.0)
        h_pred = self.predicted_min_height(x, u_eval)
        predicted_crossing = h_pred < s.h_min and not (certified and healthy)
        if predicted_crossing:
            reasons.append(f'worst-case height {h_pred:.1f} m < h_min (command, then recovery)')
        level = OK
        if height < s.h_min:
            level = ERROR
            reasons.append(f'height {height:.1f} m below h_min {s.h_min:g} m')
        elif height < s.h_min + s.warn_margin_m:
            level = WARN
            reasons.append(f'height {height:.1f} m within {s.warn_margin_m:g} m of h_min')
        if predicted_crossing or not healthy:
            level = max(level, WARN, key=_RANK.get)
        t = self.last_state_t or 0.0
        if not self.overriding and (predicted_crossing or not healthy or height < s.h_min):
            self.overriding = True
            self.override_reason = '; '.join(reasons)
            self._healthy_run = 0
            self.switches.append((t, 'override: ' + self.override_reason))
        elif self.overriding:
            safe = height >= s.h_min + s.safe_band_m and not predicted_crossing and healthy
            self._healthy_run = self._healthy_run + 1 if safe else 0
            if self._healthy_run > s.hold_samples:
                self.overriding = False
                self.switches.append((t, f'hand back: height {height:.1f} m, worst case '
                                         f'{h_pred:.1f} m, controller healthy for '
                                         f'{self._healthy_run} samples'))
        if self.overriding:
            self.overrides += 1
            u = self.recovery_input(x)
            level = max(level, WARN, key=_RANK.get)
            now = '; '.join(reasons) or (f'holding: {self._healthy_run} of '
                                         f'{s.hold_samples + 1} safe samples')
            message = f'override (since: {self.override_reason}): {now}'
        else:
            u = u_eval
            message = '; '.join(reasons) or 'ok'
        values = {'height_m': height, 'predicted_min_height_m': h_pred,
                  'controller_u': u_eval, 'controller_healthy': healthy,
                  'certified': bool(certified and healthy), 'u': u,
                  'override': self.overriding, 'overrides': self.overrides,
                  'rejected_states': self.rejected_states,
                  'rejected_commands': self.rejected_commands}
        return Decision(u=u, override=self.overriding, level=level, message=message,
                        values=values)

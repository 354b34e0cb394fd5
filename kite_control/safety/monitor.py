"""Height-safety monitor (ROS-free): checks states and commands, predicts the height
under the worst case of the parameter ranges, and overrides the command with a
recovery law when the kite is predicted to cross h_min or the controller is unhealthy.

Checks per state: finite and physical (``state_problem``), not stale, time not going
backwards, height against ``h_min + warn_margin_m`` (WARN) and ``h_min`` (ERROR), and a
prediction: the model is integrated (RK4) for every corner of the box of ``E0``,
``c_tilde``, ``v0`` (its v0 range widened to cover the measured wind, with a margin for
its rate of change) with the current command held for one sample, then
``lookahead_samples`` more (the dive a controller's next input can start before the next
check; by default none), and the recovery law flying for ``prediction_s`` after it; its
minimum is the predicted worst-case height. In real time the plant applies a command
from its arrival: the prediction first flies the previous input for the dead time (the
state's age when the command leaves), then the command until the next state plus the
monitor's own reaction time; at that state the monitor waits for the controller only as
long as the input flying then stays recoverable (:meth:`HeightMonitor.wait_budget`),
overriding at once if it does not. A command
whose prediction stays above h_min leaves the kite recoverable whatever the parameters in
the box and whatever the controller does next. Checks per command: finite, within
``[-u_max, u_max]``, fresh (a command is stale when none arrived for ``stale_command_s``,
default 2 Ts).

A robust controller's own plan can stand in for the prediction: a successful solve of a
scenario tree that covers the monitor's box, with every scenario above h_min, certifies
its command (the controller publishes its status before its command).

The recovery law steers no harder than keeps E = E0 - c_tilde u^2 >= ``recovery_min_glide``
in every corner (:attr:`HeightMonitor.recovery_u_max`): where E falls below zero the
model flies the kite backwards (steering reversed, a kite pointing down climbs), so a
recovery at u_max = 10 made the corner (3, 0.04) look safer than the plants inside the
box, and the worst case over the corners was not the worst over the box. Even so the
corners are not always the box's worst: the predicted minimum is not monotone in E0 and
c_tilde (heading down, a higher E dives faster), and on one state of test_monitor.py a
point inside the box goes 2.5 m lower than every corner.

Recovery law: :mod:`kite_plant.recovery` (heading turned up, toward psi = 0). Hand back:
the override holds until the height is at least ``h_min + safe_band_m`` and not falling,
the worst-case prediction with the controller's command stays above h_min, and the
controller has been healthy, for ``hold_samples`` consecutive samples (hysteresis). Every
switch is logged with its reason.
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
#: How the prediction flies the samples after the command's own (MonitorSettings).
LOOKAHEAD_INPUTS = ('hold', 'worst')
MAX_LOOKAHEAD = 3
#: How many wind readings the rate of change is taken over.
WIND_READINGS = 4
#: Bisections of the real-time wait budget (HeightMonitor.wait_budget): 1/32 of the range.
BUDGET_BISECTIONS = 5
#: The lowest wind the widened range goes down to [m/s] (the model's v0 must be > 0).
MIN_WIND_MPS = 0.5
_RANK = {OK: 0, WARN: 1, ERROR: 2, STALE: 3}


@dataclass(frozen=True)
class MonitorSettings:
    """``h_min`` [m], ``warn_margin_m`` [m], ``prediction_s`` [s] how long the recovery
    law flies in the worst-case prediction, parameter ranges (low, high) of E0, c_tilde,
    v0, ``Ts`` [s], ``stale_command_s`` / ``stale_state_s`` [s] (default 2 Ts),
    ``safe_band_m`` [m] above h_min to reach before handing back, ``hold_samples`` of health before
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
    #: Samples after the command's own before the recovery law takes over in the
    #: prediction, flown with ``lookahead_input``: ``hold`` the command again, ``worst``
    #: the worst of -u_max, 0 and u_max for each (0: the plain one-sample hold).
    lookahead_samples: int = 0
    lookahead_input: str = 'hold'
    #: The measured wind widens the box's v0 range to ``v0 +- (wind_margin_mps + rate *
    #: wind_rate_horizon_s)``, the rate the largest |dv0/dt| of the last readings.
    wind_margin_mps: float = 0.5
    wind_rate_horizon_s: float = 1.0
    #: Real time: the plant applies a command from its arrival, so the prediction flies
    #: the input applied before it for the dead time (the state's age when the command
    #: leaves, :meth:`decide`), then the command until the next state's sample plus
    #: ``reaction_s`` (the monitor's own reaction: at that state it may override at once,
    #: :meth:`wait_budget`). False: lock-step (the plant waits for the command).
    realtime: bool = False
    reaction_s: float = 0.02
    #: The recovery law steers no harder than keeps E = E0 - c_tilde u^2 at least this in
    #: every corner of the box: |u| <= sqrt((E0_low - it) / c_tilde_high), 7.07 for the
    #: default box (the multi-stage designs' min_glide_ratio bound). At u_max = 10 the
    #: corner (3, 0.04) has E = -1, where the model's kite flies backwards.
    recovery_min_glide: float = 1.0

    def __post_init__(self) -> None:
        check_real('h_min', self.h_min, *PARAMETER_RANGES['h_min'][:2])
        check_real('warn_margin_m', self.warn_margin_m, 0.0, 1000.0)
        check_real('prediction_s', self.prediction_s, 0.0, 60.0)
        check_real('Ts', self.Ts, *TS_RANGE)
        check_real('safe_band_m', self.safe_band_m, 0.0, 1000.0)
        check_int('hold_samples', self.hold_samples, 0, 1000)
        check_real('k_psi', self.k_psi, 0.0, 1000.0, low_open=True)
        check_real('k_phi', self.k_phi, 0.0, 100.0)
        check_int('lookahead_samples', self.lookahead_samples, 0, MAX_LOOKAHEAD)
        if self.lookahead_input not in LOOKAHEAD_INPUTS:
            raise SettingsError('lookahead_input', self.lookahead_input,
                                f'one of {list(LOOKAHEAD_INPUTS)}')
        check_real('wind_margin_mps', self.wind_margin_mps, 0.0, 60.0)
        check_real('wind_rate_horizon_s', self.wind_rate_horizon_s, 0.0, 60.0)
        if not isinstance(self.realtime, bool):
            raise SettingsError('realtime', self.realtime, 'true or false')
        check_real('reaction_s', self.reaction_s, 0.0, self.Ts)
        for name in ('E0_range', 'c_tilde_range', 'v0_range'):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
                raise SettingsError(name, [lo, hi], "[low, high] with low <= high")
        KiteParameters(E0=self.E0_range[0], c_tilde=self.c_tilde_range[1], v0=self.v0_range[0])
        # (below the box's lowest E0, or the recovery law could not steer at all)
        check_real('recovery_min_glide', self.recovery_min_glide, 0.0, self.E0_range[0],
                   low_open=True, high_open=True)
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
        self.corners = self._corners(s.v0_range)
        self._winds: list[tuple[float, float]] = []   # the last (t, v0) readings
        c_high = s.c_tilde_range[1]
        #: The recovery law's input bound: E >= recovery_min_glide in every corner.
        self.recovery_u_max = (s.u_max if c_high <= 0.0 else
                               min(s.u_max, math.sqrt((s.E0_range[0] - s.recovery_min_glide)
                                                      / c_high)))
        self._law = RecoveryLaw(s.k_psi, s.k_phi, self.recovery_u_max)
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
        self._last_height: float | None = None

    def _corners(self, v0_range: tuple[float, float]) -> np.ndarray:
        s = self.settings
        return np.array(list(itertools.product(s.E0_range, s.c_tilde_range, v0_range)),
                        dtype=float)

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

    def wind(self, t: float, v0: float) -> None:
        """Register the measured wind at the boat [m/s]: the worst case then covers it
        (see :meth:`v0_range`). A reading that is not finite and positive is ignored."""
        if not (math.isfinite(v0) and v0 > 0 and math.isfinite(t)):
            return
        if self._winds and t <= self._winds[-1][0]:
            self._winds = [w for w in self._winds if w[0] < t]
        self._winds = (self._winds + [(float(t), float(v0))])[-WIND_READINGS:]
        self.corners = self._corners(self.v0_range())

    def v0_range(self) -> tuple[float, float]:
        """The wind range of the worst case [m/s]: the box's, widened to cover the last
        reading with a margin for how fast the wind has been changing (a wind outside the
        box must not make the prediction optimistic; a reading only ever widens it)."""
        s = self.settings
        lo, hi = s.v0_range
        if not self._winds:
            return lo, hi
        rate = max((abs(b[1] - a[1]) / (b[0] - a[0])
                    for a, b in zip(self._winds, self._winds[1:]) if b[0] > a[0]), default=0.0)
        v = self._winds[-1][1]
        m = s.wind_margin_mps + rate * s.wind_rate_horizon_s
        return min(lo, max(v - m, MIN_WIND_MPS)), max(hi, v + m)

    # --- prediction and recovery ----------------------------------------------------
    def _build_rollout(self) -> ca.Function:
        """CasADi function (x, u_before, d, u, T, P) -> worst-case min height over the
        corners P (3 x 8): u_before for the dead time d [s], then u for T [s] (Ts in
        lock-step), then ``lookahead_samples`` more samples of u (``hold``) or of each of
        -u_max, 0, u_max (``worst``), then the recovery law for prediction_s; RK4 at
        0.05 s (each hold in ceil(Ts / 0.05) steps; with d = 0 the dead time's steps leave
        the state as it is)."""
        s = self.settings
        n_cmd = max(1, int(math.ceil(s.Ts / 0.05)))
        n_rec = int(math.ceil(s.prediction_s / 0.05))
        x = ca.SX.sym('x', 3)
        u = ca.SX.sym('u')
        u_before = ca.SX.sym('u_before')
        d = ca.SX.sym('d')
        T = ca.SX.sym('T')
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

        def hold(xk, uk, hmin, duration=s.Ts):
            for _ in range(n_cmd):
                xk = rk4(xk, uk, duration / n_cmd)
                hmin = ca.fmin(hmin, height(xk))
            return xk, hmin

        step = ca.Function('recovery_step', [x, p], [rk4(x, self._law.expression(x), 0.05)])
        traj = step.mapaccum('recovery_rollout', n_rec)

        def recover(xk, hmin):
            if not n_rec:
                return hmin
            X = traj(xk, ca.repmat(p, 1, n_rec))
            return ca.fmin(hmin, ca.mmin(s.L * ca.sin(X[0, :]) * ca.cos(X[1, :])))

        def ahead(xk, hmin, k):
            if k == 0:
                return recover(xk, hmin)
            if s.lookahead_input == 'hold':
                return ahead(*hold(xk, u, hmin), k - 1)
            branches = [ahead(*hold(xk, v, hmin), k - 1) for v in (-s.u_max, 0.0, s.u_max)]
            return ca.fmin(ca.fmin(branches[0], branches[1]), branches[2])

        x_late, h_late = hold(x, u_before, height(x), d)
        hmin = ahead(*hold(x_late, u, h_late, T), s.lookahead_samples)
        inputs = [x, u_before, d, u, T]
        per_corner = ca.Function('corner_min_height', inputs + [p], [hmin])
        n = len(self.corners)
        P = ca.SX.sym('P', 3, n)
        worst = ca.mmin(per_corner.map(n)(*inputs, P))
        return ca.Function('worst_case_min_height', inputs + [P], [worst]).expand()

    def predicted_min_height(self, x: np.ndarray, u: float, dead_time_s: float = 0.0,
                             u_before: float | None = None,
                             hold_s: float | None = None) -> float:
        """Worst-case height over the corners of the parameter box (its v0 range widened
        to the measured wind, :meth:`v0_range`) when ``u_before`` (default ``u``) flies
        for ``dead_time_s`` and then ``u`` until the next state's sample (``hold_s``;
        default Ts - dead_time_s, plus ``reaction_s`` in real time), then
        ``lookahead_samples`` more, and the recovery law flies afterwards for
        ``prediction_s`` (RK4).

        Above h_min means: applying ``u`` now still leaves the kite recoverable.
        """
        s = self.settings
        d = min(max(float(dead_time_s), 0.0), s.Ts)
        if hold_s is None:
            hold_s = s.Ts - d + (s.reaction_s if s.realtime else 0.0)
        value = float(self._rollout(np.asarray(x, dtype=float),
                                    float(u if u_before is None else u_before), d, float(u),
                                    float(hold_s), ca.DM(self.corners.T)))
        return value if math.isfinite(value) else -math.inf

    def wait_budget(self, u_held: float) -> float:
        """Real time, at a state's arrival: how long the monitor can wait for the
        controller's answer while ``u_held`` (the input the plant flies) holds: the
        longest wait up to stale_command_s (found to 1/32 of it by bisection, about 1 ms
        per prediction) after which the recovery law, taking over then (plus
        ``reaction_s``), keeps the worst case above h_min; 0.0 if not even an override
        now does (the monitor then overrides at once). Commands accepted before
        (:meth:`decide`) were checked against exactly that override at this state."""
        s = self.settings
        if self.x is None:
            return 0.0

        def safe(wait: float) -> bool:
            return self.predicted_min_height(self.x, u_held,
                                             hold_s=wait + s.reaction_s) >= s.h_min

        lo, hi = 0.0, s.stale_command_s
        if safe(hi):
            return hi
        if not safe(lo):
            return 0.0
        for _ in range(BUDGET_BISECTIONS):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if safe(mid) else (lo, mid)
        return lo

    def recovery_input(self, x: np.ndarray) -> float:
        """The recovery law: turn the kite's heading up (psi -> psi_ref near 0)."""
        return self._law(x)

    # --- decision -------------------------------------------------------------------
    def certifies(self, status: dict) -> bool:
        """Whether a controller status certifies its command: a successful robust solve
        (no fallback) whose plan keeps h_min in every scenario, over a box of scenarios
        that contains the monitor's box (its v0 range widened to the measured wind: a
        plan for [5, 15] m/s does not speak for a kite in 17 m/s). Such a plan is itself a
        recovery for every corner, and a better one than the recovery law."""
        s = self.settings
        try:
            if not (status['success'] and not status['fallback']
                    and status['scenarios'] > 1
                    and status['predicted_min_height_m'] >= s.h_min - 0.01):
                return False
            for name, (lo, hi) in (('E0', s.E0_range), ('c_tilde', s.c_tilde_range),
                                   ('v0', self.v0_range())):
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
               certified: bool = False, dead_time_s: float = 0.0,
               u_before: float | None = None, cannot_wait: bool = False) -> Decision:
        """Decide the command for the latest valid state, once per sample.

        ``u_ctrl``: the controller's answer to this state (None if it did not answer);
        ``controller_healthy``: it answered in time and its status is usable;
        ``certified``: its status certifies the command (:meth:`certifies`): then the
        monitor's own worst-case prediction does not trigger an override.
        Real time: ``dead_time_s`` [s], the state's age when this decision's command
        leaves, during which the plant still flies ``u_before`` (the command applied
        before); ``cannot_wait``: decided at the state's arrival, without the controller,
        because the input the plant flies leaves no time to wait (:meth:`wait_budget`).
        """
        s = self.settings
        if self.x is None:
            return Decision(0.0, False, STALE, 'no state yet', {})
        x = self.x
        height = float(self.model.height_value(x))
        # Not handed back while the kite is losing height (level or climbing only).
        climbing = self._last_height is None or height >= self._last_height
        self._last_height = height
        reasons: list[str] = []
        healthy = controller_healthy and u_ctrl is not None
        if cannot_wait:
            reasons.append('no time to wait for the controller (the input flying now, '
                           'held, then recovery, crosses h_min)')
        elif not healthy:
            reasons.append('controller stale or unhealthy')
        if u_ctrl is not None:
            self.last_cmd_u = float(u_ctrl)
        u_eval = float(u_ctrl) if u_ctrl is not None else (self.last_cmd_u or 0.0)
        h_pred = self.predicted_min_height(x, u_eval, dead_time_s, u_before)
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
            safe = (height >= s.h_min + s.safe_band_m and not predicted_crossing and healthy
                    and climbing)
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
                  'rejected_commands': self.rejected_commands,
                  'dead_time_s': min(max(float(dead_time_s), 0.0), s.Ts),
                  'v0_low': float(self.corners[:, 2].min()),
                  'v0_high': float(self.corners[:, 2].max())}
        return Decision(u=u, override=self.overriding, level=level, message=message,
                        values=values)

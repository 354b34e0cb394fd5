"""The do-mpc (5.1.2) formulation of a design's OCP: the peer ``kite-bench`` times against.

Imported only when do-mpc is installed (``pip install .[bench]`` or
``pip install -r requirements-bench.txt``); nothing else in the package depends on it.

:class:`DompcNMPC` builds do-mpc's ``MPC`` for the problem that
:class:`kite_control.solvers.nmpc.EconomicNMPC` solves for the same design, and answers
``step(x) -> StepResult`` like it:

- the model from :func:`kite_plant.model.kite_equations` (no second copy of the
  equations), ``E0, c_tilde, v0`` as do-mpc parameters (``_p``), ``h_min`` as a
  time-varying parameter (``_tvp``);
- horizon, Ts, Radau (or Legendre) collocation of the design's degree and elements per
  sample (do-mpc's default degree is 2; the designs use 3);
- stage cost ``-T_F(x_k, u_k, p) / (1e5 N)``: the thrust at the start of each sample with
  that sample's input, scaled as in :mod:`kite_control.ocp.transcription`, so both NLPs have
  the same objective value; no ``rterm`` on u; u in [-u_max, u_max]; the state bounds of
  the transcription (theta in [0, pi/2], phi in [-pi/2, pi/2]) on every state, terminal too;
- the height constraint on the predicted samples 1..N only: ``set_nl_cons`` bounds the
  samples 0..N-1 with ``h_min`` a time-varying parameter that is -1e4 at stage 0 (so the
  measured state is not constrained) and ``h_min`` at stages 1..N-1; sample N, which
  do-mpc's ``set_nl_cons`` does not reach, gets one row per scenario through do-mpc's
  low-level ``prepare_nlp`` / ``nlp_cons`` / ``create_nlp`` API;
- multi-stage: the design's scenario tree (the same branch values in the same order,
  robust horizon R; unequal scenario weights as a per-branch parameter scaling the
  stage cost, for R = 1) through ``get_p_template`` / ``set_p_fun``;
- IPOPT with MUMPS, the design's tol, ``max_iter`` per step and ``first_max_iter`` for
  the cold first solve.

What stays do-mpc's own (left as a user gets it): the initial guess (every state at the
first measured state, u = 0), the warm start (the previous solution, unshifted; IPOPT
ignores the multipliers do-mpc passes without ``warm_start_init_point``), its
transcription's extra variables (a copy of each sample state as the last collocation
slot, unused slots at stage 0), and on a failed solve the input of IPOPT's last
iterate.
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from typing import Iterator

import casadi as ca
import numpy as np

with warnings.catch_warnings():
    # do-mpc warns on import about its optional opcua and PyTorch features.
    warnings.simplefilter('ignore')
    import do_mpc

from kite_control.design.factory import ipopt_options, ocp_description
from kite_control.design.settings import ControllerSettings
from kite_control.ocp.transcription import THRUST_SCALE, CollocationNLP, OCPDescription
from kite_control.solvers.nmpc import (INFEASIBLE_STATUSES, SUCCESS_STATUSES, IpoptOptions,
                                       StepResult)
from kite_plant.model import STATE_NAMES, UNCERTAIN_NAMES, kite_equations
from kite_plant.params import SettingsError

DOMPC_VERSION = str(getattr(do_mpc, '__version__', 'unknown'))
#: h_min at stage 0 (the measured state): low enough never to bind.
UNCONSTRAINED_H_MIN = -1e4


@contextlib.contextmanager
def _quiet_dompc() -> Iterator[None]:
    """Silence casadi 3.8's notice on do-mpc calling numpy functions on DM values (its own
    bound checks, harmless) without changing casadi's global numpy mode."""
    with warnings.catch_warnings():
        warnings.filterwarnings('ignore', category=FutureWarning,
                                message=r'(?s).*numpy function was called on a casadi value')
        yield


class UnsupportedByDompc(ValueError):
    """A design feature do-mpc's MPC cannot express (the message says which)."""


class DompcNMPC:
    """do-mpc's MPC for the OCP of ``desc`` (nominal or multi-stage), ``step(x) -> StepResult``.

    ``ipopt``: tol, max_iter, first_max_iter and linear solver as for our controller.
    ``setup_time_s`` [s]: building the do-mpc model, MPC and IPOPT solver(s).
    After each step, ``last_solver_time_s`` [s] is IPOPT's own wall time
    (``t_wall_total``) and ``last_objective`` the NLP objective at the returned iterate.
    """

    def __init__(self, desc: OCPDescription, ipopt: IpoptOptions | None = None) -> None:
        if desc.periodic:
            raise UnsupportedByDompc('the periodic OCP is not a receding-horizon MPC')
        if desc.cost_sample != 'start':
            raise UnsupportedByDompc(
                "do-mpc's stage cost uses the state at the start of each sample: "
                f"cost_sample must be 'start', got {desc.cost_sample!r}")
        if desc.soft_height_weight > 0:
            raise UnsupportedByDompc('the soft height constraint is not built for do-mpc')
        tree = desc.tree
        self.weighted = not np.allclose(tree.weights, tree.weights[0])
        if self.weighted and tree.robust_horizon != 1:
            raise UnsupportedByDompc(
                "do-mpc's tree weighs scenarios equally; unequal weights are built as a "
                "per-branch parameter, which needs robust horizon 1")
        self.desc = desc
        self.ipopt = ipopt or IpoptOptions()
        t0 = time.perf_counter()
        with _quiet_dompc():
            self._build()
        self.setup_time_s = time.perf_counter() - t0
        self._first = True
        self.last_solver_time_s = math.nan
        self.last_objective = math.nan

    @classmethod
    def from_settings(cls, settings: ControllerSettings) -> 'DompcNMPC':
        """The peer of ``build_controller(settings)``: same OCP, same IPOPT settings
        (``solver.ipopt`` included)."""
        return cls(ocp_description(settings), ipopt_options(settings))

    @property
    def u_max(self) -> float:
        return self.desc.u_max

    # ------------------------------------------------------------------ set-up
    def _build(self) -> None:
        desc, tree = self.desc, self.desc.tree
        if tree.shared_inputs != 1:
            raise SettingsError('shared_inputs', tree.shared_inputs,
                                "1 for the do-mpc peer (do-mpc's tree shares the first "
                                "input only)")
        params = desc.model.params
        N = desc.N

        model = do_mpc.model.Model('continuous', 'SX')
        x = ca.vertcat(*[model.set_variable('_x', name) for name in STATE_NAMES])
        u = model.set_variable('_u', 'u')
        p = ca.vertcat(*[model.set_variable('_p', name) for name in UNCERTAIN_NAMES])
        if self.weighted:
            # do-mpc averages the scenarios' costs; each branch's cost is scaled by its
            # weight times the number of branches (robust horizon 1: scenario = branch).
            model.set_variable('_p', 'weight')
        model.set_variable('_tvp', 'h_min')
        xdot, T_F, h = kite_equations(x, u, p, params)
        for i, name in enumerate(STATE_NAMES):
            model.set_rhs(name, xdot[i])
        model.set_expression('T_F', T_F)
        model.set_expression('h', h)
        model.setup()

        mpc = do_mpc.controller.MPC(model)
        st = mpc.settings
        st.n_horizon = N
        st.t_step = desc.Ts
        st.n_robust = tree.robust_horizon
        st.open_loop = False
        st.state_discretization = 'collocation'
        st.collocation_type = desc.scheme
        st.collocation_deg = desc.degree
        st.collocation_ni = desc.elements
        st.nl_cons_check_colloc_points = False
        st.cons_check_colloc_points = True
        st.use_terminal_bounds = True
        st.store_full_solution = False
        st.store_lagr_multiplier = False
        st.store_solver_stats = ['success', 't_wall_total', 'iter_count']  # numbers only
        first_max_iter = self.ipopt.first_max_iter
        st.nlpsol_opts = self.ipopt.casadi_options(first_max_iter)

        # After setup the model's own symbols (model.aux, model.tvp) carry the expressions.
        lterm = -model.aux['T_F'] / (THRUST_SCALE * N)
        if self.weighted:
            lterm = lterm * model.p['weight']
        mpc.set_objective(mterm=ca.SX(0.0), lterm=lterm)
        mpc.set_rterm(u=0.0)  # no input-move penalty (and no 2 s warning sleep)
        # u_max, or under min_glide_ratio our bound of every input (the smallest
        # sqrt((E0 - E_min) / c) of the scenarios).
        u_bound = desc.input_bound()
        mpc.bounds['lower', '_u', 'u'] = -u_bound
        mpc.bounds['upper', '_u', 'u'] = u_bound
        mpc.bounds['lower', '_x', 'theta'] = 0.0
        mpc.bounds['upper', '_x', 'theta'] = np.pi / 2
        mpc.bounds['lower', '_x', 'phi'] = -np.pi / 2
        mpc.bounds['upper', '_x', 'phi'] = np.pi / 2
        mpc.set_nl_cons('height', model.tvp['h_min'] - model.aux['h'], ub=0.0)

        tvp = mpc.get_tvp_template()
        tvp['_tvp', :, 'h_min'] = desc.h_min
        tvp['_tvp', 0, 'h_min'] = UNCONSTRAINED_H_MIN
        mpc.set_tvp_fun(lambda t_now: tvp)

        n_comb = len(tree.branch_values)
        p_template = mpc.get_p_template(n_comb)
        for i, values in enumerate(tree.branch_values):
            if self.weighted:
                values = np.append(values, n_comb * float(tree.weights[i]))
            p_template['_p', i] = values
        mpc.set_p_fun(lambda t_now: p_template)

        mpc.prepare_nlp()
        # Sample N: the height row set_nl_cons does not reach (it bounds samples 0..N-1).
        n_scen = mpc.scenario_tree['n_scenarios']
        height = desc.model.height
        opt_x = mpc.opt_x_unscaled
        for s in range(n_scen[N]):
            mpc.nlp_cons.append(height(opt_x['_x', N, s, -1]))
            mpc.nlp_cons_lb.append(np.array([desc.h_min]))
            mpc.nlp_cons_ub.append(np.array([np.inf]))
        mpc.create_nlp()
        self._first_solver = mpc.S
        if first_max_iter != self.ipopt.max_iter:
            self._solver = ca.nlpsol('S', 'ipopt', mpc.nlp,
                                     self.ipopt.casadi_options(self.ipopt.max_iter))
        else:
            self._solver = mpc.S

        # Diagnostics, evaluated after (outside) the timed make_step.
        heights = [height(mpc.opt_x['_x', k, s, -1]) for k in range(1, N + 1)
                   for s in range(n_scen[k])]
        self._heights = ca.Function('dompc_heights', [mpc.nlp['x']], [ca.vertcat(*heights)])
        self._objective = ca.Function('dompc_objective', [mpc.nlp['x'], mpc.nlp['p']],
                                      [mpc.nlp['f']])
        self._constraints = ca.Function('dompc_constraints', [mpc.nlp['x'], mpc.nlp['p']],
                                        [mpc.nlp['g']])
        self.mpc = mpc
        self.n_variables = int(mpc.nlp['x'].numel())
        self.n_constraints = int(mpc.nlp['g'].numel())

    # ------------------------------------------------------------------ run time
    def reset(self) -> None:
        """Forget the last solution: the next step starts cold from do-mpc's initial guess
        (and do-mpc's stored history is cleared)."""
        self._first = True
        self.mpc.reset_history()

    def step(self, x0) -> StepResult:
        """One do-mpc ``make_step`` from the measured state ``x0 = [theta, phi, psi]`` [rad]."""
        x0 = np.asarray(x0, dtype=float).ravel()
        if x0.shape != (3,) or not np.isfinite(x0).all():
            raise ValueError(f"state must be 3 finite numbers [theta, phi, psi], got {x0}")
        mpc = self.mpc
        if self._first:
            mpc.x0 = x0
            mpc.u0 = np.zeros(1)
            mpc.set_initial_guess()
            mpc.S = self._first_solver
        else:
            mpc.S = self._solver
        t0 = time.perf_counter()
        with _quiet_dompc():
            u = mpc.make_step(x0.reshape(3, 1))
        elapsed = time.perf_counter() - t0
        self._first = False
        stats = mpc.solver_stats
        status = str(stats.get('return_status', 'unknown'))
        success = bool(stats.get('success', False)) or status in SUCCESS_STATUSES
        w = np.asarray(mpc.opt_x_num.cat).ravel()
        finite = bool(np.isfinite(w).all())
        success = success and finite
        self.last_solver_time_s = float(stats.get('t_wall_total', math.nan))
        if finite:
            self.last_objective = float(self._objective(mpc.opt_x_num, mpc.opt_p_num))
            pred_min_h = float(np.min(np.asarray(self._heights(mpc.opt_x_num))))
            pred_thrust = -self.last_objective * THRUST_SCALE / 1e3
        else:
            self.last_objective = pred_min_h = pred_thrust = math.nan
        u = float(np.asarray(u).ravel()[0])
        u = float(np.clip(u if math.isfinite(u) else 0.0, -self.u_max, self.u_max))
        return StepResult(u=u, status=status, success=success,
                          infeasible=status in INFEASIBLE_STATUSES, fallback=not success,
                          iterations=int(stats.get('iter_count', -1)), solve_time_s=elapsed,
                          predicted_min_height_m=pred_min_h, predicted_avg_thrust_kN=pred_thrust)

    def first_input(self) -> float:
        """u_0 of the last solution."""
        return float(np.asarray(self.mpc.opt_x_num['_u', 0, 0]).ravel()[0])

    # ------------------------------------------------------------------ cross-checks
    def opt_x_from(self, nlp: CollocationNLP, w: np.ndarray) -> np.ndarray:
        """do-mpc's decision vector for our solution ``w`` of the collocation NLP ``nlp``
        of the same design (the correspondence of the two transcriptions).

        do-mpc numbers the scenarios at stage k by the lexicographic index of their branch
        history over stages 0 .. min(k, R) - 1, as our tree does; per sample it stores the
        collocation states of each element, the element ends, a copy of the sample end
        and then the sample state. Slots do-mpc does not use are set to x0 (states) or 0.
        """
        desc, tree = self.desc, self.desc.tree
        lay = nlp.layout
        w = np.asarray(w, dtype=float).ravel()
        N, R, d, n_el = desc.N, tree.robust_horizon, desc.degree, desc.elements
        nb = len(tree.branch_values)
        opt = self.mpc.opt_x(0)
        x0 = w[lay.x[0][0]]
        opt['_x'] = ca.DM(x0)

        def node(s: int, k: int) -> int:
            index = 0
            for b in tree.histories[s, :min(k, R)]:
                index = index * nb + int(b)
            return index

        for s in range(tree.n_scenarios):
            for k in range(N):
                j = node(s, k + 1)
                slots = []
                for e in range(n_el):
                    if e > 0:
                        slots.append(w[lay.xe[s][k, e - 1]])
                    slots.extend(w[lay.xc[s][k, e, i]] for i in range(d))
                slots.append(w[lay.x[s][k + 1]])    # do-mpc's copy of the sample end
                for i, value in enumerate(slots):
                    opt['_x', k + 1, j, i] = value
                opt['_x', k + 1, j, -1] = w[lay.x[s][k + 1]]
                opt['_u', k, node(s, k)] = w[lay.u[s][k]]
        return np.asarray(opt.cat).ravel()

    def objective_at(self, opt_x: np.ndarray, x0) -> float:
        """do-mpc's NLP objective at the decision vector ``opt_x`` with initial state ``x0``."""
        p = self._parameters(x0)
        return float(self._objective(opt_x, p))

    def max_violation_at(self, opt_x: np.ndarray, x0) -> float:
        """Largest bound or constraint violation of do-mpc's NLP at ``opt_x``."""
        mpc = self.mpc
        g = np.asarray(self._constraints(opt_x, self._parameters(x0))).ravel()
        lbg = np.asarray(mpc.nlp_cons_lb).ravel()
        ubg = np.asarray(mpc.nlp_cons_ub).ravel()
        lbx = np.asarray(mpc._lb_opt_x.cat).ravel()
        ubx = np.asarray(mpc._ub_opt_x.cat).ravel()
        viol = [np.max(np.maximum(lbg - g, 0.0)), np.max(np.maximum(g - ubg, 0.0)),
                np.max(np.maximum(lbx - opt_x, 0.0)), np.max(np.maximum(opt_x - ubx, 0.0))]
        return float(max(viol))

    def _parameters(self, x0) -> np.ndarray:
        """do-mpc's NLP parameter vector for initial state ``x0`` (as make_step sets it)."""
        mpc = self.mpc
        p = mpc.opt_p(0)
        p['_x0'] = np.asarray(x0, dtype=float).reshape(3, 1)
        p['_tvp'] = mpc.tvp_fun(0.0)['_tvp']
        p['_p'] = mpc.p_fun(0.0)['_p']
        return np.asarray(p.cat).ravel()

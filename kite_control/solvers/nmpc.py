"""Economic NMPC over a scenario tree, solved with IPOPT (SPEC section 2).

A tree with one scenario is the nominal economic NMPC; a branching tree is the
multi-stage NMPC. Both share the transcription of :mod:`kite_control.ocp.transcription`.

``u = controller.step(x)``: one receding-horizon step from the measured state
``x = [theta, phi, psi]`` [rad]; warm-started from the shifted previous solution.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np

from kite_control.ocp.transcription import (OCPDescription, build_collocation_nlp,
                                            shift_solution, trajectories)
from kite_control.ocp.tree import ScenarioTree
from kite_control.solvers.guesses import constant_guess, simulated_guess, tree_guess_from

#: IPOPT return statuses that mean the NLP has no feasible point.
INFEASIBLE_STATUSES = {'Infeasible_Problem_Detected', 'Restoration_Failed',
                       'Not_Enough_Degrees_Of_Freedom'}
#: IPOPT return statuses accepted as a solution.
SUCCESS_STATUSES = {'Solve_Succeeded', 'Solved_To_Acceptable_Level'}
#: How the height constraint is imposed (see :class:`EconomicNMPC`).
HEIGHT_MODES = ('hard', 'soften_on_failure', 'soft')
#: A softened plan below h_min by more than this [m] means the hard problem was infeasible.
SOFT_VIOLATION_TOL_M = 1e-3
#: How many other guesses a softened step can be retried from (see ``EconomicNMPC._retry``).
MAX_SOFT_RETRIES = 8
#: A softened step in a retry cooldown is retried anyway when its violation exceeds this
#: factor times the violation the last retries ended at, plus :data:`COOLDOWN_BREAK_M`.
COOLDOWN_BREAK_FACTOR = 2.0
COOLDOWN_BREAK_M = 1.0
#: CasADi's timers of the NLP's function and derivative evaluations inside an IPOPT solve.
EVALUATION_TIMERS = ('t_wall_nlp_f', 't_wall_nlp_g', 't_wall_nlp_grad_f', 't_wall_nlp_jac_g',
                     't_wall_nlp_hess_l')


def empty_profile() -> dict:
    """A step's profile before its first solve."""
    return {'solves': 0, 'iterations': 0, 'solve_s': 0.0, 'evaluation_s': 0.0}


@dataclass
class RetryCooldown:
    """The retry cooldown of one sequence of steps (see :class:`EconomicNMPC`):
    ``left`` softened steps to take without retries, begun by retries that all ended
    ``violation_m`` [m] under h_min. A controller whose solver also plans for other
    states than the flown ones (the fast path's background solves, at predicted
    states) keeps one per sequence, so that the retries a flown step needs are not
    skipped because a plan for another state had no robust solution."""

    left: int = 0
    violation_m: float = 0.0


@dataclass(frozen=True)
class IpoptOptions:
    """IPOPT settings: ``tol``, ``max_iter`` per step (``first_max_iter`` for the cold
    first step), ``linear_solver``; ``extra`` passes further ``ipopt.*`` options."""

    tol: float = 1e-8
    max_iter: int = 1000
    first_max_iter: int = 3000
    linear_solver: str = 'mumps'
    extra: dict = field(default_factory=dict)

    def casadi_options(self, max_iter: int) -> dict:
        opts = {
            'ipopt.tol': self.tol,
            'ipopt.max_iter': max_iter,
            'ipopt.linear_solver': self.linear_solver,
            'ipopt.print_level': 0,
            'ipopt.sb': 'yes',
            'print_time': False,
            # Without record_time, t_wall_total is missing when output is suppressed.
            'record_time': True,
            'error_on_fail': False,
        }
        opts.update({f'ipopt.{k}': v for k, v in self.extra.items()})
        return opts


@dataclass(frozen=True)
class StepResult:
    """Outcome of one NMPC step.

    ``u`` the input to apply (always finite and within bounds), ``status`` the IPOPT
    return status, ``success``/``infeasible`` flags, ``fallback`` whether ``u`` comes
    from the fallback policy instead of this solve, ``iterations``, ``solve_time_s``
    [s] wall time of the solve, ``predicted_min_height_m`` [m] over all scenarios and
    predicted samples 1..N, ``predicted_avg_thrust_kN`` [kN] objective value.
    """

    u: float
    status: str
    success: bool
    infeasible: bool
    fallback: bool
    iterations: int
    solve_time_s: float
    predicted_min_height_m: float
    predicted_avg_thrust_kN: float


def softened_status(status: str, violation_m: float) -> str:
    """The status of a step flown on a softened plan: the solver's status and how far
    [m] the plan goes below h_min (``bag_stats.solver_stats`` reads it back)."""
    return f'{status}; height softened by up to {violation_m:.3g} m'


class EconomicNMPC:
    """Receding-horizon economic NMPC (nominal or multi-stage) with IPOPT.

    ``fallback``: what to apply when a solve fails. ``'shifted_plan'`` applies the next
    input of the previous successful plan (then its last input); ``'last_iterate'``
    applies the solver's returned first input, clipped to the bounds (the behaviour
    of the published study).

    ``height``: how the height constraint is imposed. ``'hard'``: as a constraint;
    ``'soften_on_failure'``: a failed solve is re-solved with the constraint softened;
    ``'soft'``: every step solves the softened problem (one solve, no wasted hard
    attempt). Softened means an exact L1 penalty of ``soft_weight`` per metre and
    predicted sample of violation (1 = 100 kN of average thrust, far above the
    constraint's multipliers, so a feasible problem has the hard solution). A softened
    plan that violates h_min by more than :data:`SOFT_VIOLATION_TOL_M` in some scenario
    means the hard problem had no solution: the step is reported infeasible and its
    plan, the least-violating one, is flown as a fallback. ``retries`` (``'soft'``):
    how many other guesses (at most :data:`MAX_SOFT_RETRIES`) a softened step is
    re-solved from before it is accepted as infeasible, when its violation exceeds
    ``retry_above_m`` [m]. Each retry costs a full solve, and all of them fail where
    the true plant has left the tree's reach; but wrong-basin minima come with small
    violations as well as large ones, so a threshold above 0 also keeps some of them.
    ``retry_cooldown``: after a step whose retries all ended under h_min, the next
    ``retry_cooldown`` softened steps are not retried (a stretch where the robust
    problem has no solution, e.g. 19 steps in a row on E0 = 3, c_tilde = 0.028, costs
    one set of retries per ``retry_cooldown + 1`` steps); a step that meets h_min ends
    the stretch, and a step whose violation has grown past twice the one the retries
    ended at, plus 1 m, is retried at once (:meth:`_worsened`).
    """

    def __init__(self, desc: OCPDescription, ipopt: IpoptOptions | None = None,
                 fallback: Literal['shifted_plan', 'last_iterate'] = 'shifted_plan',
                 soft_weight: float = 0.0,
                 height: Literal['hard', 'soften_on_failure', 'soft'] = 'hard',
                 retries: int = MAX_SOFT_RETRIES, retry_above_m: float = 0.0,
                 retry_cooldown: int = 0) -> None:
        if height not in HEIGHT_MODES:
            raise ValueError(f"height must be one of {HEIGHT_MODES}, got {height!r}")
        if not retry_above_m >= 0:
            raise ValueError(f"retry_above_m must be >= 0, got {retry_above_m}")
        if not (isinstance(retry_cooldown, int) and retry_cooldown >= 0):
            raise ValueError(f"retry_cooldown must be an integer >= 0, got {retry_cooldown}")
        if not 0 <= retries <= MAX_SOFT_RETRIES:
            raise ValueError(f"retries must be in [0, {MAX_SOFT_RETRIES}], got {retries}")
        if height != 'hard' and not soft_weight > 0:
            raise ValueError(f"height {height!r} needs soft_weight > 0, got {soft_weight}")
        self.desc = desc
        #: Largest |u| of the first input: ``u_max``, or less under ``min_glide_ratio``.
        self.u_first_max = desc.input_bound()
        self.height = height
        self.retries = retries
        self.retry_above_m = retry_above_m
        self.retry_cooldown = retry_cooldown
        #: The flown steps' retry cooldown (``step(..., cooldown=)`` for another sequence).
        self.cooldown = RetryCooldown()
        self.soft_weight = soft_weight
        self._soft = None
        self.ipopt = ipopt or IpoptOptions()
        self.fallback = fallback
        self.nlp = build_collocation_nlp(
            dataclasses.replace(desc, soft_height_weight=soft_weight) if height == 'soft'
            else desc)
        self._n_hard = self.nlp.layout.n_w  # the slacks (if soft) come after
        #: [m] the next solves plan for h >= h_min + this (:meth:`set_height_margin`).
        self.height_margin = 0.0
        #: The branches' [E0, c_tilde, v0] the next solve plans for (a parametric tree's
        #: can be changed between solves: :meth:`set_branch_values`).
        self.branch_values = np.array(desc.tree.branch_values, dtype=float)
        self._solver = ca.nlpsol('kite_nmpc', 'ipopt', self.nlp.nlp,
                                 self.ipopt.casadi_options(self.ipopt.max_iter))
        self._first_solver = None
        self._w: np.ndarray | None = None       # last accepted solution
        self._plan: np.ndarray | None = None    # remaining inputs of the last good plan
        self._lam_g: np.ndarray | None = None
        #: Where the last step's time went: IPOPT ``solves`` (the first one and its
        #: retries or re-solves), their ``iterations``, ``solve_s`` [s] and of it
        #: ``evaluation_s`` [s] in function and derivative evaluations (the rest is
        #: IPOPT's linear algebra and bookkeeping).
        self.last_profile: dict = empty_profile()
        self._profile: dict = empty_profile()

    @property
    def u_max(self) -> float:
        return self.desc.u_max

    def set_branch_values(self, values: np.ndarray) -> None:
        """Plan the next solves for these branches' ``[E0, c_tilde, v0]`` (a
        parametric tree only; same shape as the tree's ``branch_values``)."""
        values = np.asarray(values, dtype=float)
        if not self.desc.parametric_tree:
            raise ValueError('the tree is not parametric (OCPDescription.parametric_tree)')
        if values.shape != self.branch_values.shape or not np.isfinite(values).all():
            raise ValueError(f'branch values must be {self.branch_values.shape} finite '
                             f'numbers, got {values.shape}')
        self.branch_values = values

    def _p(self, x0: np.ndarray) -> np.ndarray:
        """The NLP's parameters for a solve from ``x0``."""
        if not self.desc.parametric_tree:
            return x0
        return np.concatenate([np.asarray(x0, dtype=float).ravel(), self.branch_values.ravel()])

    def _thrust(self, w: np.ndarray) -> float:
        """The plan's weighted average thrust [N] over the branches planned for."""
        if self.nlp.avg_thrust_p is not None:
            return float(self.nlp.avg_thrust_p(w, self.branch_values.ravel()))
        return float(self.nlp.avg_thrust(w))

    def reset(self) -> None:
        self._w = None
        self._plan = None
        self.cooldown = RetryCooldown()

    def _solve(self, x0: np.ndarray, w0: np.ndarray, first: bool):
        solver = self._solver
        if first and self.ipopt.first_max_iter != self.ipopt.max_iter:
            if self._first_solver is None:
                self._first_solver = ca.nlpsol(
                    'kite_nmpc_first', 'ipopt', self.nlp.nlp,
                    self.ipopt.casadi_options(self.ipopt.first_max_iter))
            solver = self._first_solver
        if self.height == 'soft':
            w0 = self._seed_slacks(w0)
        t0 = time.perf_counter()
        sol = solver(x0=w0, p=self._p(x0), lbx=self.nlp.lbw, ubx=self.nlp.ubw,
                     lbg=self._lbg(self.nlp), ubg=self.nlp.ubg)
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        self._note_solve(stats, elapsed)
        return sol, stats, elapsed

    def _note_solve(self, stats: dict, elapsed: float) -> None:
        """Add one IPOPT solve to the step's profile (see :attr:`last_profile`)."""
        p = self._profile
        p['solves'] += 1
        p['iterations'] += max(int(stats.get('iter_count', 0)), 0)
        p['solve_s'] += elapsed
        p['evaluation_s'] += sum(float(stats.get(k, 0.0)) for k in EVALUATION_TIMERS)

    def _seed_slacks(self, w: np.ndarray) -> np.ndarray:
        """The guess ``w`` with each height slack set to the violation it implies."""
        w = np.array(w, dtype=float)
        h = np.asarray(self.nlp.heights(w))[:, 1:].ravel()
        w[self._n_hard:] = np.maximum(self.desc.h_min + self.height_margin - h, 0.0)
        return w

    def set_height_margin(self, margin_m: float) -> None:
        """Plan the next solves for h >= h_min + ``margin_m`` [m] (0: h_min itself); an
        adaptive tree's back-off (:mod:`kite_control.estimation.adaptive`)."""
        if not (math.isfinite(margin_m) and margin_m >= 0.0):
            raise ValueError(f'height margin must be a finite number >= 0, got {margin_m}')
        self.height_margin = float(margin_m)

    def _lbg(self, nlp) -> np.ndarray:
        """``nlp``'s lower constraint bounds with the height rows raised by the margin."""
        if self.height_margin == 0.0:
            return nlp.lbg
        lbg = np.array(nlp.lbg, dtype=float)
        lbg[nlp.layout.g_height] += self.height_margin
        return lbg

    def _violation(self, w: np.ndarray) -> float:
        """Largest height slack of a softened solution [m] (0 in the hard problem)."""
        if self.height != 'soft':
            return 0.0
        return float(np.max(w[self._n_hard:], initial=0.0))

    def _sol_violation(self, sol: dict) -> float:
        """:meth:`_violation` of an IPOPT solution dict."""
        return self._violation(np.asarray(sol['x']).ravel())

    def _softened(self, sol: dict, stats: dict, above: float = SOFT_VIOLATION_TOL_M) -> bool:
        w = np.asarray(sol['x']).ravel()
        return (bool(stats.get('success', False)) and bool(np.isfinite(w).all())
                and self._violation(w) > above)

    def _worsened(self, sol: dict, cooldown: RetryCooldown) -> bool:
        """Whether a softened step in a cooldown stretch violates h_min by more than
        :data:`COOLDOWN_BREAK_FACTOR` times the violation its retries last ended at, plus
        :data:`COOLDOWN_BREAK_M`: then it is retried anyway. A stretch where the robust
        problem has no solution keeps about the same violation from step to step; one
        that grows is a plan falling into the wrong basin (the turn flipping step by
        step while the shortfall grows), which retries can still mend."""
        v = self._sol_violation(sol)
        return v > COOLDOWN_BREAK_FACTOR * cooldown.violation_m + COOLDOWN_BREAK_M

    def _retry(self, x0: np.ndarray, sol: dict, stats: dict,
               start: np.ndarray | None = None) -> tuple[dict, dict, float]:
        """A softened solution is often a local minimum of the penalised problem while
        the robust problem is still feasible: the economic optimum is multi-modal and
        the shifted guess can sit in the wrong basin (turning the wrong way). Re-solve
        from other guesses, in turn, until one meets h_min in every scenario; keep the
        solution with the lowest penalised objective. The guesses: each scenario
        simulated from the measured state with a constant input at either bound, the
        shifted plan with the most urgent scenario's next input shared, then constant
        inputs in between and the shifted plan with the first input at either bound.
        With a ``start`` (the guess the step started from) it stands in for the shifted
        plan, and the urgent-input variant is left out."""
        lay = self.nlp.layout
        prev = self._w

        def shifted_with(u: float) -> np.ndarray:
            g = shift_solution(self.nlp, prev) if start is None else start.copy()
            g[lay.u_index[0]] = u
            return g

        m = self.u_max
        guesses = [lambda: simulated_guess(self.nlp, x0, -m),
                   lambda: simulated_guess(self.nlp, x0, m),
                   None if start is not None else
                   (lambda: shift_solution(self.nlp, prev, shared='urgent')),
                   lambda: simulated_guess(self.nlp, x0, -m / 2),
                   lambda: simulated_guess(self.nlp, x0, m / 2),
                   lambda: simulated_guess(self.nlp, x0, 0.0),
                   lambda: shifted_with(m),
                   lambda: shifted_with(-m)]
        guesses = [g for g in guesses if g is not None][:self.retries]
        best, best_stats, elapsed = sol, stats, 0.0
        for guess in guesses:
            cand, cand_stats, t = self._solve(x0, guess(), first=False)
            elapsed += t
            w = np.asarray(cand['x']).ravel()
            if not (cand_stats.get('success', False) and np.isfinite(w).all()):
                continue
            if float(cand['f']) < float(best['f']) - 1e-9:
                best, best_stats = cand, cand_stats
            if self._sol_violation(best) <= SOFT_VIOLATION_TOL_M:
                break
        return best, best_stats, elapsed

    def _soft_solve(self, x0: np.ndarray, w0: np.ndarray) -> tuple[np.ndarray | None, float]:
        """Re-solve with the height constraint softened; the solution or None."""
        if self._soft is None:
            desc = dataclasses.replace(self.desc, soft_height_weight=self.soft_weight)
            nlp = build_collocation_nlp(desc)
            solver = ca.nlpsol('kite_nmpc_soft', 'ipopt', nlp.nlp,
                               self.ipopt.casadi_options(self.ipopt.max_iter))
            self._soft = (nlp, solver)
        nlp, solver = self._soft
        w0_full = np.concatenate([w0, np.zeros(nlp.lbw.size - w0.size)])
        t0 = time.perf_counter()
        sol = solver(x0=np.clip(w0_full, nlp.lbw, nlp.ubw), p=self._p(x0), lbx=nlp.lbw,
                     ubx=nlp.ubw, lbg=self._lbg(nlp), ubg=nlp.ubg)
        elapsed = time.perf_counter() - t0
        self._note_solve(solver.stats(), elapsed)
        w = np.asarray(sol['x']).ravel()
        if not solver.stats().get('success', False) or not np.isfinite(w).all():
            return None, elapsed
        return w, elapsed

    def _nominal_seed(self, x0: np.ndarray) -> tuple[np.ndarray, float]:
        d = self.desc
        nominal = EconomicNMPC(
            dataclasses.replace(d, tree=ScenarioTree.nominal(d.N, d.nominal_parameters())),
            self.ipopt, self.fallback)
        r = nominal.step(x0)
        if nominal._w is None:
            return constant_guess(self.nlp, x0), r.solve_time_s
        return tree_guess_from(self.nlp, nominal.nlp, nominal._w), r.solve_time_s

    def step(self, x0, guess: np.ndarray | None = None,
             cooldown: RetryCooldown | None = None) -> StepResult:
        """One NMPC step at the measured state ``x0``. ``guess``: a primal point of
        this NLP (e.g. another solver's plan) to start from instead of the shifted last
        solution; the retries and the fallback work as without it. ``cooldown``: the
        retry cooldown of the sequence this step belongs to (default :attr:`cooldown`,
        the flown steps')."""
        x0 = np.asarray(x0, dtype=float).ravel()
        if x0.shape != (3,) or not np.isfinite(x0).all():
            raise ValueError(f"state must be 3 finite numbers [theta, phi, psi], got {x0}")
        if guess is not None:
            guess = np.asarray(guess, dtype=float).ravel()
            if guess.shape != self.nlp.lbw.shape or not np.isfinite(guess).all():
                raise ValueError(f"guess must be {self.nlp.lbw.size} finite numbers, "
                                 f"got shape {guess.shape}")
        cd = self.cooldown if cooldown is None else cooldown
        first = self._w is None and guess is None
        elapsed = 0.0
        self._profile = empty_profile()
        if guess is not None:
            w0 = np.clip(guess, self.nlp.lbw, self.nlp.ubw)
        elif not first:
            w0 = shift_solution(self.nlp, self._w)
        elif self.desc.tree.n_scenarios > 1:
            # Cold start of a tree: solve the nominal problem first, start every
            # scenario from its solution.
            w0, elapsed = self._nominal_seed(x0)
        else:
            w0 = constant_guess(self.nlp, x0)
        sol, stats, t_solve = self._solve(x0, w0, first)
        elapsed += t_solve
        if first and not stats.get('success', False):
            # A cold start can fail from the constant guess: try a simulated one.
            sol, stats, more = self._solve(x0, simulated_guess(self.nlp, x0), first)
            elapsed += more
        if (not first and self.height == 'soft' and self.retries > 0
                and self._softened(sol, stats, max(self.retry_above_m, SOFT_VIOLATION_TOL_M))):
            if cd.left > 0 and not self._worsened(sol, cd):
                cd.left -= 1
            else:
                sol, stats, more = self._retry(x0, sol, stats,
                                               None if guess is None else w0)
                elapsed += more
                if self._softened(sol, stats):
                    cd.left = self.retry_cooldown
                    cd.violation_m = self._sol_violation(sol)
        elif not self._softened(sol, stats):
            cd.left = 0
        status = str(stats.get('return_status', 'unknown'))
        iterations = int(stats.get('iter_count', -1))
        w = np.asarray(sol['x']).ravel()
        success = bool(stats.get('success', False)) or status in SUCCESS_STATUSES
        finite = bool(np.isfinite(w).all())
        success = success and finite
        infeasible = status in INFEASIBLE_STATUSES
        violation = self._violation(w) if finite else 0.0
        softened = success and violation > SOFT_VIOLATION_TOL_M
        if softened:
            # The least-violating plan: the hard problem has no solution at this state.
            success, infeasible = False, True
            status = softened_status(status, violation)
        heights = np.asarray(self.nlp.heights(w)) if finite else np.full((1, 2), np.nan)
        pred_min_h = float(np.min(heights[:, 1:])) if finite else math.nan
        pred_thrust = self._thrust(w) / 1e3 if finite else math.nan
        _, us = trajectories(self.nlp, w) if finite else (None, None)
        fallback = False
        soft = None
        if not success and self.height == 'soften_on_failure':
            soft, t_soft = self._soft_solve(x0, w0)
            elapsed += t_soft
        if success:
            u = float(us[0, 0])
            self._w = w
            self._plan = us[0, 1:].copy()
        elif soft is not None:
            # The soft-constrained re-solve succeeded: fly its plan, flagged.
            fallback = True
            w_soft = soft[:self.nlp.layout.n_w]
            _, us_soft = trajectories(self.nlp, w_soft)
            u = float(us_soft[0, 0])
            self._w = w_soft
            self._plan = us_soft[0, 1:].copy()
            status = f'{status}; soft re-solve succeeded'
            heights = np.asarray(self.nlp.heights(w_soft))
            pred_min_h = float(np.min(heights[:, 1:]))
            pred_thrust = self._thrust(w_soft) / 1e3
        elif softened:
            # The softened problem was solved; its plan is the least-violating one.
            fallback = True
            u = float(us[0, 0])
            self._w = w
            self._plan = us[0, 1:].copy()
        else:
            fallback = True
            if self.fallback == 'last_iterate' and finite:
                u = float(us[0, 0])
                self._w = w
            elif self._plan is not None and self._plan.size:
                u = float(self._plan[0])
                self._plan = self._plan[1:] if self._plan.size > 1 else self._plan
                if self._w is not None:
                    self._w = shift_solution(self.nlp, self._w)
            else:
                u = 0.0
                self._w = w if finite else None
        b = self.u_first_max
        u = float(np.clip(u if math.isfinite(u) else 0.0, -b, b))
        self.last_profile = self._profile
        return StepResult(u=u, status=status, success=success, infeasible=infeasible,
                          fallback=fallback, iterations=iterations, solve_time_s=elapsed,
                          predicted_min_height_m=pred_min_h,
                          predicted_avg_thrust_kN=pred_thrust)

"""Real-time economic and multi-stage NMPC: SQP / real-time iterations on the scenario tree.

The same OCP as :class:`kite_control.solvers.nmpc.EconomicNMPC` (an :class:`OCPDescription`),
solved fast:

- **Multiple shooting over the tree** (:mod:`~kite_control.solvers.fast.treemaps`). One
  state per tree node and sample, one input per inner node; the collocation states are
  replaced by an explicit RK4 integrator with ``substeps`` steps per sample (its error,
  about 1e-8 rad per sample, is far below the collocation's own). For ``R = 1`` and 8
  branches: 321 nodes, 3 states and 1 input each.
- **Derivatives from one compiled function** (:mod:`~kite_control.solvers.fast.shooting`,
  compiled by :mod:`~kite_control.solvers.fast.codegen`): dynamics, Jacobians, cost
  gradient and Lagrangian Hessian of every edge in one call.
- **Exact Hessian, convexified per node** (:mod:`~kite_control.solvers.fast.qp`). The
  Lagrangian Hessian is block diagonal over the nodes ([u; x], 4 x 4); each block's
  eigenvalues are clipped from below at ``hessian_floor`` (the economic objective makes
  the exact Hessian indefinite).
- **Tree QP by HPIPM** (:mod:`~kite_control.solvers.fast.hpipm`): a Riccati recursion over
  the tree, so the branches are decoupled inside the QP solver and the cost is linear in
  the number of nodes.
- **Preparation / feedback split** (:mod:`~kite_control.solvers.fast.sqp`).
  :meth:`FastEconomicNMPC.prepare` shifts the last solution and linearises at the
  shifted guess; :meth:`FastEconomicNMPC.step` then only sets the measured state and
  solves the QP (the real-time iteration), followed by up to ``max_iter - 1`` further
  SQP iterations while the step is not converged. With ``prepare_solver='ipopt'``
  (advanced step) the preparation solves the full NLP by IPOPT at the predicted state,
  and the step only corrects that solution for the measured state. With
  ``prepare_solver='ipopt_background'`` (:mod:`~kite_control.solvers.fast.background`)
  that IPOPT solve runs in a background thread for the state predicted
  ``background_lead`` samples ahead, so it may take that many samples, while every
  sample gets its real-time iterations from the latest plan; the solution is merged
  into the plan at the sample it was solved for (in real time only when it ends in
  time, with the lead adapted to the solve times).
- **IPOPT as reference and fallback** (:mod:`~kite_control.solvers.fast.bridge`). The
  first step (cold start) and every step whose fast solve fails (QP failure, non-finite
  values, constraint violation above the tolerances) are solved by the reference
  :class:`EconomicNMPC` on the collocation NLP of :mod:`kite_control.ocp.transcription`
  (its soft height constraint and retries included), started from the prepared guess;
  such steps are flagged ``fallback=True``. In real time (``realtime=True``) no step
  waits for IPOPT: such a step flies the fast iterate (or, when the QP failed, the
  shifted plan), also flagged ``fallback=True``.

This module holds the orchestration (:class:`FastEconomicNMPC`); its settings are
:class:`~kite_control.solvers.fast.options.FastNMPCOptions`, re-exported here.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Literal

import numpy as np

from kite_control.ocp.transcription import THRUST_SCALE, OCPDescription
from kite_control.solvers.fast import sqp
from kite_control.solvers.fast.background import BackgroundPlanner, BackgroundSolve
from kite_control.solvers.fast.bridge import IpoptBridge, reference_controller
from kite_control.solvers.fast.options import FastNMPCOptions
from kite_control.solvers.fast.qp import QPSettings, TreeQP
from kite_control.solvers.fast.shooting import (THETA_FLOOR, Evaluator,
                                                build_shooting_functions)
from kite_control.solvers.fast.sqp import Feedback, Workspace
from kite_control.solvers.fast.treemaps import Iterate, TreeMaps
from kite_control.solvers.nmpc import RetryCooldown, StepResult
from kite_plant.params import SettingsError, check_int

__all__ = ['FastEconomicNMPC', 'FastNMPCOptions', 'THETA_FLOOR']


class FastEconomicNMPC:
    """Economic NMPC (nominal or multi-stage) by SQP / real-time iterations with HPIPM.

    Same interface as :class:`kite_control.solvers.nmpc.EconomicNMPC`: ``step(x0) -> StepResult``,
    ``reset()``; plus ``prepare()``, the work between samples that needs no measurement
    (call it after applying a command; ``step`` calls it itself when it was not), and
    ``close()``. ``fallback``: what to apply when also IPOPT fails, as in ``EconomicNMPC``.
    ``last_prepare_time_s``: wall time [s] of the last preparation, ``last_wait_s`` the
    time the last preparation or step (whichever ran last) spent waiting for a
    background solve (lock-step only). ``timing``: the cost and outcome of the last
    step's SQP iterations; ``advanced_step_status``: the IPOPT status of the last
    advanced-step or background solve.

    With ``prepare_solver='ipopt_background'`` the preparation before sample j starts,
    when none is running, an IPOPT solve (the reference controller's step, with its
    height handling and retries) in a background thread for the state at sample
    j + ``background_lead`` predicted by the plan, warm-started from the plan shifted to
    that sample, and its plan made shooting-consistent at that state by ``polish_iter``
    SQP iterations, still in the thread (with its own QP and evaluation buffers). The
    plan replaces the guess in the preparation before its sample: with ``realtime=False``
    that preparation waits for it, so the closed loop does not depend on timing; with
    ``realtime=True`` nothing waits: a solve that ends more than ``late_merge_max``
    samples late is dropped, and the lead adapts to the solve times (:meth:`lead`).
    With ``merge_at='step'`` the solve is for the state of its own sample and joins at
    the start of that sample's step instead (waited for there in lock-step).
    ``background_stats`` counts merged, discarded (failed or too late) and late
    (ended after their sample) solves, the lead of each solve launched,
    with each solve's wall time.

    Parts: ``maps`` (the tree's index maps), ``functions`` (the generated shooting
    functions), ``workspace`` (the caller's evaluation buffers and QP), ``bridge`` (to
    and from the reference NLP), ``background`` (the background solves), ``reference``
    (the IPOPT controller).
    """

    def __init__(self, desc: OCPDescription, options: FastNMPCOptions | None = None,
                 fallback: Literal['shifted_plan', 'last_iterate'] = 'shifted_plan',
                 realtime: bool = False, **reference) -> None:
        if desc.periodic:
            raise SettingsError('periodic', True, "False: the fast path solves the NMPC problem")
        if desc.cost_sample != 'start':
            raise SettingsError('cost_sample', desc.cost_sample,
                                "'start' in the fast path (a stage cost on x_k and u_k)")
        self.desc = desc
        self.options = o = options or FastNMPCOptions()
        self.fallback = fallback
        self.u_max = desc.u_max
        self.maps = maps = TreeMaps.build(desc)
        self.topo, self.Nn, self.E, self.N = maps.topo, maps.Nn, maps.E, maps.N
        self.paths, self.leaf, self.inner = maps.paths, maps.leaf, maps.inner
        self.u_first_max = maps.u_first_max
        self.functions = build_shooting_functions(desc, o, maps)
        self.realtime = bool(realtime)
        self.reference = reference_controller(desc, o, fallback, self.realtime, reference)
        # A soft design's height constraint is soft in the QP too (see TreeQP).
        self.soft = self.reference.height == 'soft'
        # In real time the QP's theta / phi bounds are soft and theta has a floor (a
        # real-time fallback can leave a plan the QP cannot keep within hard bounds). In
        # lock-step they stay hard, at the NLP's [0, pi/2]: there the soft bounds changed
        # the closed loop, and on E0 = 5, c_tilde = 0.005 (ROS-free, as in the study)
        # the loop with them dived into the water at t = 34 s where the one with hard
        # bounds kept 106.84 m over the same 135 samples (and the hard-bound loop went
        # down to 57 m at t = 95 s in the study: neither is safe on that case yet).
        self._qp_settings = QPSettings(
            hpipm=o.qp, convexify=o.convexify, hessian_floor=o.hessian_floor,
            h_min=desc.h_min, L=desc.model.params.L,
            theta_low=THETA_FLOOR if self.realtime else 0.0,
            soft_weight=self.reference.soft_weight if self.soft else None,
            soft_states=self.realtime)
        self.workspace = self._make_workspace()   # the caller's; the thread has its own
        self.compiled = self.workspace.evaluator.compiled
        self.bridge = IpoptBridge(desc, maps, self.reference, o.substeps)
        self.background = BackgroundPlanner(o, self.realtime, desc.Ts, maps.N, self.bridge,
                                            self.workspace, self._make_workspace)
        self._limits = sqp.Limits.of(o, desc.h_min, desc.Ts, self.realtime)
        self._it: Iterate | None = None      # last accepted solution
        self._guess: Iterate | None = None   # prepared (shifted) guess
        self._guess_linearised = True        # the QP holds the guess's linearisation
        self._prepared = False
        self._k = 0                          # samples answered since the reset
        self.last_prepare_time_s = 0.0
        self.last_wait_s = 0.0   # of that, waiting for the background solve (lock-step)
        self.advanced_step_status = ''
        self.timing: dict[str, float] = {}

    def _make_workspace(self) -> Workspace:
        """One thread's evaluation buffers and QP (the compiled library is shared)."""
        qp = TreeQP(self.maps, self._qp_settings)
        ev = Evaluator(self.functions, self.maps, self.desc.model.params.L,
                       compile=self.options.compile)
        return Workspace(evaluator=ev, qp=qp)

    # ------------------------------------------------------------------ public API
    @property
    def background_stats(self) -> dict:
        """Counts of the background solves (``background.background_counts``)."""
        return self.background.stats

    def set_compute_slowdown(self, factor: float) -> None:
        """The slow-computer emulation (a test and benchmark knob, 1 = off): each
        background IPOPT solve ends ``factor`` times its compute time after it started,
        and a real-time step's rescue iterations stop when ``factor`` times their compute
        time has used up the rescue budget. (The caller slows the steps and preparations
        it times itself.)"""
        if not (math.isfinite(factor) and 1.0 <= factor <= 100.0):
            raise ValueError(f'compute slowdown must be in [1, 100], got {factor}')
        self.background.slowdown = float(factor)
        self._limits = sqp.Limits.of(self.options, self.desc.h_min, self.desc.Ts,
                                     self.realtime, float(factor))

    def set_fixed_lead(self, lead: int) -> None:
        """The machine-independent slow-computer emulation (a benchmark knob): this
        real-time controller's background solves are for ``lead`` samples ahead and
        waited for at their sample, and its rescue iterations have no wall-clock
        budget, so the loop is the one a computer whose background solve takes ``lead``
        samples flies, the same on any machine (:mod:`kite_control.experiments.fixed_lead`)."""
        if not self.realtime:
            raise SettingsError('realtime', self.realtime,
                                'True: a fixed lead emulates the real-time fast path')
        if self.options.prepare_solver != 'ipopt_background':
            raise SettingsError('solver.fast.prepare_solver', self.options.prepare_solver,
                                "'ipopt_background' for a fixed lead")
        check_int('lead', lead, 1, max(self.N // 2, 1))
        self.options = dataclasses.replace(self.options, adaptive_lead=False,
                                           background_lead=int(lead))
        self.background.options = self.options
        self.background.realtime = False   # (waited for at its sample)
        self._limits = dataclasses.replace(self._limits, rescue_budget_s=None)

    def lead(self) -> int:
        """Samples ahead the next background solve is for (``BackgroundPlanner.lead``)."""
        return self.background.lead()

    def reset(self) -> None:
        self.close()   # the reference controller is the background solve's until it ends
        self.reference.reset()
        self.background.cooldown = RetryCooldown()
        self._it = None
        self._guess = None
        self._guess_linearised = True
        self._prepared = False
        self._k = 0
        self.background.reset_stats()

    def close(self, timeout: float | None = None) -> bool:
        """Wait for a background solve still running (so the solver is not torn down
        under it), at most ``timeout`` seconds (None: until it ends). False when it is
        still running then (a multi-stage IPOPT solve with its retries can take tens of
        seconds; a node shutting down does not wait for it)."""
        return self.background.close(timeout)

    def prepare(self) -> None:
        """Shift the last solution one sample, iterate towards the solution for the
        predicted initial state and linearise there (no measurement needed)."""
        t0 = time.perf_counter()
        self.last_wait_s = 0.0
        if self._it is None:
            self._prepared = False
            return
        o, ws = self.options, self.workspace
        # The shifted plan's root (the predicted state) needs no simulation.
        it = self.maps.shifted(self._it)
        background = o.prepare_solver == 'ipopt_background'
        job = self._due() if background and o.merge_at == 'prepare' else None
        merged = None
        if job is not None and not o.prepare_iter:
            # The background plan replaces the shifted one: simulate and linearise only
            # the plan kept.
            merged = self._merge(job, it)
            job = None
        linearised = True
        if merged is not None:
            it = merged
        elif background and o.merge_at == 'step' and not o.prepare_iter:
            # The step merges the background plan solved for its sample; the shifted plan
            # is simulated and linearised there only where none has arrived.
            linearised = False
        else:
            if not ws.qp.assemble(it, ws.evaluator.complete_shift(it)):
                # The last plan cannot be linearised: start again from IPOPT (cold step).
                self.close()
                self._it = None
                self._prepared = False
                return
            # SQP iterations with the root held at its prediction (the weighted mean of
            # the scenarios' next states).
            x_pred = it.X[0].copy()
            it = sqp.prepare_iterations(ws, it, x_pred, o.prepare_iter)
            if o.prepare_solver == 'ipopt':
                it = self._advanced_step(it, x_pred)
            elif job is not None:
                merged = self._merge(job, it)
                if merged is not None:
                    it = merged
                else:
                    sqp.linearise(ws, it)
        if background and self.background.job is None:
            self.background.launch(it if o.merge_at == 'prepare' else self._it, self._k)
        self._guess, self._guess_linearised = it, linearised
        self._prepared = True
        self.last_prepare_time_s = time.perf_counter() - t0

    def step(self, x0) -> StepResult:
        x0 = np.asarray(x0, dtype=float).ravel()
        if x0.shape != (3,) or not np.isfinite(x0).all():
            raise ValueError(f"state must be 3 finite numbers [theta, phi, psi], got {x0}")
        t_start = time.perf_counter()
        self.last_wait_s = 0.0
        self._k += 1
        if self._it is None:
            return self._cold_step(x0, t_start)
        if not self._prepared:
            self.prepare()
        self._prepared = False
        it = self._guess.copy()
        o = self.options
        if o.merge_at == 'step' and o.prepare_solver == 'ipopt_background':
            it = self._merge_at_step(it)
            if it is None:
                return self._ipopt_step(x0, t_start, 'not_finite')
        fb = sqp.feedback(self.workspace, it, x0, self._limits, t_start)
        self.timing = fb.timing()
        if not fb.ok:
            if self.realtime:
                return self._realtime_fallback(it, x0, fb, t_start)
            return self._ipopt_step(x0, t_start, fb.reason())
        self._it = it
        u = float(np.clip(it.U[0] * self.u_max, -self.u_first_max, self.u_first_max))
        elapsed = time.perf_counter() - t_start
        return StepResult(u=u, status='fast_converged' if fb.converged else 'fast_max_iter',
                          success=True, infeasible=False, fallback=False,
                          iterations=fb.iterations, solve_time_s=elapsed,
                          predicted_min_height_m=float(fb.h.min()),
                          predicted_avg_thrust_kN=-float(fb.check[:, 3].sum()) * THRUST_SCALE
                          / 1e3)

    # ------------------------------------------------------------------ background plans
    def _due(self) -> BackgroundSolve | None:
        """The background solve due at this sample (``BackgroundPlanner.due``)."""
        job, self.last_wait_s = self.background.due(self._k)
        return job

    def _merge(self, job: BackgroundSolve, it: Iterate,
               iterations: int | None = None) -> Iterate | None:
        """``job``'s plan as this sample's guess in place of ``it``, or None."""
        merged, self.advanced_step_status = self.background.merge(job, it, self._k,
                                                                  iterations)
        return merged

    def _merge_at_step(self, it: Iterate) -> Iterate | None:
        """With ``merge_at='step'``: the background plan solved for this sample's
        predicted state (not polished) or, late in real time, shifted on and polished by
        ``merge_iter`` iterations, as the feedback's starting point, linearised; else
        ``it``, the shifted plan, simulated and linearised now where the preparation did
        not (None where it cannot be linearised)."""
        job = self._due()
        merged = None if job is None else self._merge(
            job, it, iterations=0 if job.target == self._k else None)
        if merged is not None:
            return merged
        if not self._guess_linearised or job is not None:
            if not self._guess_linearised:
                self.workspace.evaluator.complete_shift(it)
                self._guess, self._guess_linearised = it.copy(), True
            if not sqp.linearise(self.workspace, it):
                return None
        return it

    # ------------------------------------------------------------------ fallbacks
    def _realtime_fallback(self, it: Iterate, x0: np.ndarray, fb: Feedback,
                           t_start: float) -> StepResult:
        """In real time a step outside the tolerances is not re-solved by IPOPT (that
        takes many samples): it flies the iterate or the shifted plan
        (:func:`~kite_control.solvers.fast.sqp.realtime_plan`), reported infeasible when
        the plan flown misses h_min by more than ``tol_height`` (or the QP failed). The
        background solve goes on."""
        tol = self.options.tol_height
        flown = sqp.realtime_plan(self.workspace.evaluator, it, self._guess, x0, fb, tol)
        self._it = flown.plan
        u, h = flown.u, flown.h
        u = float(np.clip(u * self.u_max if math.isfinite(u) else 0.0,
                          -self.u_first_max, self.u_first_max))
        viol = self.desc.h_min - float(h.min()) if np.isfinite(h).all() else math.inf
        return StepResult(u=u, status=f'realtime_fallback({fb.reason()}):{flown.name}',
                          success=flown.usable, infeasible=not flown.usable or viol > tol,
                          fallback=True, iterations=fb.iterations,
                          solve_time_s=time.perf_counter() - t_start,
                          predicted_min_height_m=float(h.min()) if np.isfinite(h).all()
                          else math.nan, predicted_avg_thrust_kN=math.nan)

    # ------------------------------------------------------------------ IPOPT steps
    def _polished(self, it: Iterate, x0: np.ndarray) -> Iterate:
        """An IPOPT plan made shooting-consistent at ``x0`` by ``polish_iter`` SQP
        iterations (kept as it is where they fail)."""
        return sqp.polished(self.workspace, it, x0, self.options.polish_iter,
                            self.options.tol_step)

    def _advanced_step(self, it: Iterate, x_pred: np.ndarray) -> Iterate:
        """The reference IPOPT controller's step at the predicted initial state (its own
        warm start, height handling and retries); its plan, made shooting-consistent at
        ``x_pred``, replaces ``it`` when the solve succeeded and it can be linearised."""
        # (A solve for a predicted state, as the background solves are: their cooldown.)
        r = self.reference.step(x_pred, cooldown=self.background.cooldown)
        self.advanced_step_status = r.status
        new = self.bridge.solved_plan(r)
        if new is None:
            return it
        new = self._polished(new, x_pred)
        if sqp.linearise(self.workspace, new):
            return new
        sqp.linearise(self.workspace, it)
        return it

    def _cold_step(self, x0: np.ndarray, t_start: float) -> StepResult:
        """The first step: the reference EconomicNMPC's own cold start, then polishing."""
        r = self.reference.step(x0)
        w = self.reference._w
        self._guess = None
        if w is not None and np.isfinite(w).all():
            self._it = self._polished(self.bridge.from_w(w), x0)
        return dataclasses.replace(r, status=f'cold_start:{r.status}',
                                   solve_time_s=time.perf_counter() - t_start)

    def _ipopt_step(self, x0: np.ndarray, t_start: float, reason: str) -> StepResult:
        """The step the design itself takes (the reference controller's IPOPT solve, with
        its soft height constraint and retries), started from the prepared guess; a
        running background solve is waited for first (the reference is its until then)
        and dropped when this solve's plan is flown."""
        self.background.wait()
        w0 = self.bridge.to_w(self._guess)
        for xi in self.reference.nlp.layout.x:
            w0[xi[0]] = x0
        r = self.reference.step(x0, guess=w0)
        new = self.bridge.solved_plan(r)
        if new is not None:
            self._it = self._polished(new, x0)
            u = r.u
            # The background plan still queued was started from the plan this solve
            # replaced, and may turn the other way: merged a sample later, it flipped the
            # turn after each re-solve (multistage_1_fast on E0 = 7, c_tilde = 0.04,
            # lock-step: u = -5.57, 7.07, -7.07, 7.07 in a dive, down to 73.49 m). The
            # next preparation starts a new one from this plan.
            self.background.discard()
        else:
            # Shifted plan: the prepared guess holds the previous plan moved one sample.
            u = float(np.clip(self._guess.U[0] * self.u_max, -self.u_first_max,
                              self.u_first_max))
            self._it = self._guess
        return dataclasses.replace(r, u=u, status=f'ipopt_fallback({reason}):{r.status}',
                                   fallback=True, solve_time_s=time.perf_counter() - t_start)

"""Settings of the fast SQP path (YAML ``solver.fast``) and their validation.

Kept apart from the solver so that the controller factory can check a design's settings
without building (or importing) anything heavy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from kite_control.solvers.fast.hpipm import HpipmOptions
from kite_control.solvers.nmpc import IpoptOptions
from kite_plant.params import SettingsError, check_int, check_real

PREPARE_SOLVERS = ('sqp', 'ipopt', 'ipopt_background')
MERGE_POINTS = ('prepare', 'step')
INTEGRATORS = ('rk4', 'collocation')
CONVEXIFICATIONS = ('riccati', 'clip', 'abs')


def _one_of(name: str, value: object, allowed: tuple[str, ...]) -> None:
    """Refuse ``value`` unless it is one of ``allowed``, naming ``solver.fast.<name>``."""
    if value not in allowed:
        raise SettingsError(f'solver.fast.{name}', value, f"one of {list(allowed)}")


@dataclass(frozen=True)
class FastNMPCOptions:
    """Settings of the fast SQP path, one per field below (meaning, unit, range, default).

    Ranges are checked on construction; an error names the YAML key ``solver.fast.<field>``.
    "Real time" means the controller was built with ``realtime=True`` (the plant runs on
    the wall clock); the settings marked so have no effect in lock-step.
    """

    #: Shooting map of one sample. ``'rk4'``: ``substeps`` explicit RK4 steps (close to
    #: the exact flow). ``'collocation'``: the design's own collocation (scheme, degree,
    #: elements), its states found by ``newton_iter`` Newton iterations from an RK4 guess
    #: and their sensitivities by the implicit function theorem, so the fast path solves
    #: the same discretised problem as IPOPT. One of INTEGRATORS; default ``'rk4'``.
    integrator: Literal['rk4', 'collocation'] = 'rk4'
    #: Newton iterations on the collocation equations (``integrator='collocation'``)
    #: [-], 1..20; default 3.
    newton_iter: int = 3
    #: RK4 steps per sample (also the RK4 guesses of the collocation states) [-], 1..50;
    #: default 2.
    substeps: int = 2
    #: SQP iterations in ``prepare()``, with the initial state held at its prediction
    #: [-], 0..100; default 3.
    prepare_iter: int = 3
    #: SQP iterations per step (1: pure real-time iteration) [-], 1..100; default 2.
    max_iter: int = 2
    #: Real time only: the SQP iterations a step always takes; the ones after them, up
    #: to ``max_iter``, start only while the step has taken less than ``rescue_budget``
    #: x Ts (lock-step takes all ``max_iter``) [-], 1..max_iter or None (all of
    #: ``max_iter`` always); default None.
    min_iter: int | None = None
    #: Further SQP iterations for a step whose ``max_iter`` iterations end outside the
    #: tolerances while still moving (not converged), before it falls back [-], 0..100;
    #: default 0.
    rescue_iter: int = 0
    #: Real time only: rescue iterations run only while the step has taken less than
    #: this fraction of the sample time Ts [-], 0..1; default 0.25.
    rescue_budget: float = 0.25
    #: Stop iterating when the largest change of the scaled inputs falls below it [-],
    #: (0, 1]; default 1e-4.
    tol_step: float = 1e-4
    #: Smallest eigenvalue kept in each node's Hessian block (inputs scaled to [-1, 1])
    #: [-], (0, 1e3]; default 1e-6.
    hessian_floor: float = 1e-6
    #: Convexification of the exact (indefinite) Hessian: ``'clip'`` clips each node's
    #: block at ``hessian_floor``, ``'abs'`` mirrors its negative eigenvalues first,
    #: ``'riccati'`` clips only where the backward Riccati recursion needs it. Not
    #: checked (any other value acts as ``'clip'``); default ``'clip'``.
    convexify: Literal['riccati', 'clip', 'abs'] = 'clip'
    #: Largest shooting defect accepted on the prediction; above it the step falls back
    #: [rad], (0, 1]; default 0.05.
    tol_dynamics: float = 0.05
    #: Largest height violation (below h_min) accepted on the simulated prediction; above
    #: it the step falls back [m], 0..100; default 0.5.
    tol_height: float = 0.5
    #: SQP iterations after an IPOPT solve, making its plan consistent with the shooting
    #: discretisation (with ``'ipopt_background'``: run in the background thread, at the
    #: state solved for) [-], 0..100; default 5.
    polish_iter: int = 5
    #: ``'sqp'``: prepare by ``prepare_iter`` SQP iterations only. ``'ipopt'`` (advanced
    #: step): also solve the full NLP by IPOPT at the predicted state and linearise at
    #: that solution, so the step's few SQP iterations start in the basin a converged
    #: solve would pick (SQP iterations alone stay in the shifted plan's basin, and the
    #: economic optimum jumps between basins as the horizon moves).
    #: ``'ipopt_background'``: that solve runs in a background thread for the state
    #: ``background_lead`` samples ahead (see ``FastEconomicNMPC``). One of
    #: PREPARE_SOLVERS; default ``'sqp'``.
    prepare_solver: Literal['sqp', 'ipopt', 'ipopt_background'] = 'sqp'
    #: Samples ahead of the state a background solve is for [samples], 1..50; default 4.
    background_lead: int = 4
    #: Real time only: the lead is ``lead_margin`` x the recent solve times
    #: (``FastEconomicNMPC.lead``) instead of ``background_lead``; default True.
    adaptive_lead: bool = True
    #: Real time only: the adaptive lead's margin over the solve times [-], 1..10;
    #: default 1.25.
    lead_margin: float = 1.25
    #: Real time only: a background solve ending more than this many samples after its
    #: sample is dropped [samples], 0..50; default 0.
    late_merge_max: int = 0
    #: Real time only: the design's soft retries capped at this (None: not capped)
    #: [-], 0..8 or None; default 0.
    realtime_retries: int | None = 0
    #: Real time only: IPOPT options on top of ``ipopt`` (e.g. ``tol``, ``mu_init``), a
    #: mapping of option name to value (``tol`` in (0, 1]) or None; default None.
    realtime_ipopt: dict | None = None
    #: SQP iterations polishing a merged background plan to the newest prediction of its
    #: sample's state (``merge_at='prepare'``) [-], 0..100; default 1.
    merge_iter: int = 1
    #: Where a background plan joins: ``'prepare'`` (the preparation after the sample it
    #: was solved for, polished there by ``merge_iter`` iterations) or ``'step'`` (the
    #: start of the step of that sample: its feedback iterations start from the plan
    #: solved for the predicted state, with no polish and no shifted plan linearised in
    #: the preparation). One of MERGE_POINTS; default ``'prepare'``.
    merge_at: Literal['prepare', 'step'] = 'prepare'
    #: gcc-compile the derivative functions (cached on disk; casadi's VM without gcc);
    #: default True.
    compile: bool = True  # noqa: A003 - public option, YAML solver.fast.compile
    #: HPIPM settings (YAML ``solver.fast.qp``, each one given replacing its default).
    #: mu0 100: 13 instead of 18 IPM iterations on multistage_1's tree QP (11 instead of
    #: 12 on standard_1's), the solution as close to a 1e-10 solve.
    qp: HpipmOptions = field(default_factory=lambda: HpipmOptions(mode='speed', iter_max=60,
                                                                  mu0=100.0))
    #: Settings of the IPOPT reference / fallback / background solver (the design's).
    ipopt: IpoptOptions = field(default_factory=IpoptOptions)

    def __post_init__(self) -> None:
        self.qp.check('solver.fast.qp')
        check_int('solver.fast.substeps', self.substeps, 1, 50)
        check_int('solver.fast.newton_iter', self.newton_iter, 1, 20)
        _one_of('integrator', self.integrator, INTEGRATORS)
        _one_of('convexify', self.convexify, CONVEXIFICATIONS)
        check_int('solver.fast.max_iter', self.max_iter, 1, 100)
        if self.min_iter is not None:
            check_int('solver.fast.min_iter', self.min_iter, 1, self.max_iter)
        check_int('solver.fast.rescue_iter', self.rescue_iter, 0, 100)
        check_real('solver.fast.rescue_budget', self.rescue_budget, 0.0, 1.0)
        check_int('solver.fast.prepare_iter', self.prepare_iter, 0, 100)
        check_int('solver.fast.polish_iter', self.polish_iter, 0, 100)
        check_real('solver.fast.tol_step', self.tol_step, 0.0, 1.0, low_open=True)
        check_real('solver.fast.hessian_floor', self.hessian_floor, 0.0, 1e3, low_open=True)
        check_real('solver.fast.tol_dynamics', self.tol_dynamics, 0.0, 1.0, low_open=True)
        check_real('solver.fast.tol_height', self.tol_height, 0.0, 100.0)
        check_int('solver.fast.background_lead', self.background_lead, 1, 50)
        if not isinstance(self.adaptive_lead, bool):
            raise SettingsError('solver.fast.adaptive_lead', self.adaptive_lead, 'true or false')
        check_real('solver.fast.lead_margin', self.lead_margin, 1.0, 10.0)
        check_int('solver.fast.late_merge_max', self.late_merge_max, 0, 50)
        if self.realtime_retries is not None:
            check_int('solver.fast.realtime_retries', self.realtime_retries, 0, 8)
        if self.realtime_ipopt is not None:
            if not isinstance(self.realtime_ipopt, dict) or not all(
                    isinstance(k, str) for k in self.realtime_ipopt):
                raise SettingsError('solver.fast.realtime_ipopt', self.realtime_ipopt,
                                    'a mapping of IPOPT option names to values, or null')
            if 'tol' in self.realtime_ipopt:
                check_real('solver.fast.realtime_ipopt.tol', self.realtime_ipopt['tol'],
                           0.0, 1.0, low_open=True)
        check_int('solver.fast.merge_iter', self.merge_iter, 0, 100)
        _one_of('merge_at', self.merge_at, MERGE_POINTS)
        _one_of('prepare_solver', self.prepare_solver, PREPARE_SOLVERS)

"""SQP / real-time iterations on the scenario tree, and the acceptance test of a step.

Every function here works on one thread's :class:`Workspace` (its evaluation buffers and
its QP), so the same iterations run in the caller's thread (preparation, feedback) and
in the background thread (polishing an IPOPT plan). An iteration linearises at the
iterate (:func:`linearise`), solves the tree QP with the root at the given state and
takes the full step.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from kite_control.solvers.fast.hpipm import HPIPM_STATUS, HPIPM_SUCCESS, HPIPM_USABLE
from kite_control.solvers.fast.options import FastNMPCOptions
from kite_control.solvers.fast.qp import TreeQP
from kite_control.solvers.fast.shooting import Evaluator
from kite_control.solvers.fast.treemaps import Iterate

NOT_FINITE = -1   # step status: the iterate could not be linearised (not finite)


@dataclass
class Workspace:
    """One thread's evaluation buffers and QP."""

    evaluator: Evaluator
    qp: TreeQP


def linearise(ws: Workspace, it: Iterate) -> bool:
    """Evaluate at ``it`` and assemble the QP there; False where not finite."""
    return ws.qp.assemble(it, ws.evaluator.evaluate(it))


def polish(ws: Workspace, it: Iterate, x0: np.ndarray, iterations: int,
           tol_step: float) -> Iterate | None:
    """Up to ``iterations`` SQP iterations at fixed ``x0`` from a copy of ``it`` (an IPOPT
    solution, made shooting-consistent), stopping below ``tol_step``; None where an
    iteration fails."""
    cand = it.copy()
    for _ in range(iterations):
        if not linearise(ws, cand):
            return None
        status, _ = ws.qp.solve(cand, x0)
        if status not in HPIPM_USABLE:
            return None
        step = ws.qp.apply_step(cand)
        if not cand.finite():
            return None
        if step < tol_step:
            break
    return cand


def polished(ws: Workspace, it: Iterate, x0: np.ndarray, iterations: int,
             tol_step: float) -> Iterate:
    """``it`` after :func:`polish`, or ``it`` itself where the polish fails."""
    new = polish(ws, it, x0, iterations, tol_step)
    return it if new is None else new


def prepare_iterations(ws: Workspace, it: Iterate, x_pred: np.ndarray,
                       iterations: int) -> Iterate:
    """Up to ``iterations`` SQP iterations from ``it`` (linearised in ``ws``) with the
    root held at ``x_pred``; the last iterate that could be linearised, linearised."""
    for _ in range(iterations):
        status, _ = ws.qp.solve(it, x_pred)
        if status not in HPIPM_USABLE:
            break
        cand = it.copy()
        ws.qp.apply_step(cand)
        if not (cand.finite() and linearise(ws, cand)):
            linearise(ws, it)
            break
        it = cand
    return it


@dataclass(frozen=True)
class Limits:
    """How far a step iterates and what it accepts: ``max_iter``, ``rescue_iter``,
    ``tol_step``, ``tol_dynamics`` [rad], ``tol_height`` [m] as in ``FastNMPCOptions``;
    ``h_min`` [m]; ``rescue_budget_s``: wall time after which no iteration after the
    first ``min_iter`` and no rescue iteration starts (None: no limit, lock-step)."""

    max_iter: int
    rescue_iter: int
    tol_step: float
    tol_dynamics: float
    tol_height: float
    h_min: float
    rescue_budget_s: float | None
    min_iter: int = 1

    @classmethod
    def of(cls, o: FastNMPCOptions, h_min: float, Ts: float, realtime: bool,
           slowdown: float = 1.0) -> 'Limits':
        """The limits of a step; in real time the rescue budget as a computer ``slowdown``
        times slower spends it (the emulation's: there the same iterations take that
        much longer)."""
        return cls(o.max_iter, o.rescue_iter, o.tol_step, o.tol_dynamics, o.tol_height,
                   h_min, o.rescue_budget * Ts / slowdown if realtime else None,
                   o.max_iter if o.min_iter is None else o.min_iter)


@dataclass
class Feedback:
    """The outcome of a step's SQP iterations (:func:`feedback`).

    ``status_qp``: the last QP's status (or NOT_FINITE); ``iterations``: SQP iterations;
    ``converged``: the last step was below ``tol_step``; ``ok``: inside the tolerances.
    ``defect`` [rad] / ``violation`` [m]: the largest shooting defect and height
    violation (inf when not checked); ``h`` / ``roll``: heights and states of the plan
    simulated from the measured state, ``check``: the edge values (F, c) at the
    iterate (None when not checked). ``eval_s`` / ``qp_s`` / ``qp_iterations``: costs.
    """

    status_qp: int = HPIPM_SUCCESS
    iterations: int = 0
    converged: bool = False
    ok: bool = False
    defect: float = math.inf
    violation: float = math.inf
    h: np.ndarray | None = None
    roll: np.ndarray | None = None
    check: np.ndarray | None = None
    eval_s: float = 0.0
    qp_s: float = 0.0
    qp_iterations: int = 0

    @property
    def qp_usable(self) -> bool:
        return self.status_qp in HPIPM_USABLE

    def timing(self) -> dict[str, float]:
        """The step's ``timing`` record."""
        return {'eval_s': self.eval_s, 'qp_s': self.qp_s, 'qp_iterations': self.qp_iterations,
                'sqp_iterations': self.iterations, 'defect': self.defect,
                'height_violation_m': self.violation}

    def reason(self) -> str:
        """Why a step was not accepted, as reported in its status."""
        if self.status_qp == NOT_FINITE:
            return 'not_finite'
        if not self.qp_usable:
            return f"qp:{HPIPM_STATUS.get(self.status_qp, self.status_qp)}"
        return f"defect={self.defect:.1e},violation={self.violation:.2f}m"


def _late(limits: Limits, t_start: float) -> bool:
    """The step's wall-clock budget (real time) is spent."""
    return (limits.rescue_budget_s is not None
            and time.perf_counter() - t_start > limits.rescue_budget_s)


def feedback(ws: Workspace, it: Iterate, x0: np.ndarray, limits: Limits,
             t_start: float) -> Feedback:
    """A step's SQP iterations from ``it`` (linearised in ``ws``, moved in place) with the
    root at the measured ``x0``: up to ``max_iter`` (the first is the real-time
    iteration; in real time those after ``min_iter`` only within ``rescue_budget_s``
    of ``t_start``), then the acceptance test: the shooting defects and the height of the
    plan as it would fly (simulated from ``x0``, not its states: a defect of 0.005 rad
    per sample is 2 m of height at L = 400 m). A step outside the tolerances but still
    moving had its linearisation off: up to ``rescue_iter`` more iterations (a
    converged miss is the QP's answer), within ``rescue_budget_s`` of ``t_start``."""
    fb = Feedback()
    ev, qp = ws.evaluator, ws.qp
    limit = limits.max_iter
    while True:
        while fb.iterations < limit:
            if fb.iterations >= limits.min_iter and _late(limits, t_start):
                break
            fb.iterations += 1
            if fb.iterations > 1:
                t1 = time.perf_counter()
                linearised = linearise(ws, it)
                fb.eval_s += time.perf_counter() - t1
                if not linearised:
                    fb.status_qp = NOT_FINITE
                    break
            t1 = time.perf_counter()
            fb.status_qp, k = qp.solve(it, x0)
            fb.qp_s += time.perf_counter() - t1
            fb.qp_iterations += k
            if not fb.qp_usable:
                break
            step = qp.apply_step(it)
            if not np.isfinite(step):
                break
            if step < limits.tol_step:
                fb.converged = True
                break
        t1 = time.perf_counter()
        fb.ok = fb.qp_usable and it.finite()
        fb.defect = fb.violation = math.inf
        fb.h = fb.roll = None
        if fb.ok:
            fb.check = ev.evaluate(it, full=False)
            fb.defect = float(np.max(np.abs(fb.check[:, 0:3] - it.X[1:])))
            fb.h, fb.roll = ev.rollout(it, x0)
            fb.violation = (float(limits.h_min - fb.h.min()) if np.isfinite(fb.h).all()
                            else math.inf)
            fb.ok = fb.defect <= limits.tol_dynamics and fb.violation <= limits.tol_height
        fb.eval_s += time.perf_counter() - t1
        late = _late(limits, t_start)
        if (fb.ok or fb.converged or fb.iterations != limit or limit > limits.max_iter
                or late or not limits.rescue_iter or not fb.qp_usable or not it.finite()):
            return fb
        limit += limits.rescue_iter


@dataclass(frozen=True)
class Flown:
    """The plan a real-time fallback flies (:func:`realtime_plan`): ``plan`` anchored at
    the measurement, named ``'iterate'`` or ``'shifted_plan'``; ``u``: its first scaled
    input (before anchoring); ``h``: its heights simulated from the measured state [m];
    ``usable``: the QP solved and the iterate is finite."""

    plan: Iterate
    name: str
    u: float
    h: np.ndarray
    usable: bool


def realtime_plan(ev: Evaluator, it: Iterate, guess: Iterate, x0: np.ndarray, fb: Feedback,
                  tol_height: float) -> Flown:
    """Of the step's iterate ``it`` (when the QP solved and it is finite) and the prepared
    (shifted) plan ``guess``, the one a real-time step outside the tolerances flies: the
    iterate unless the plan's inputs, simulated from the measured ``x0``, keep the kite
    more than ``tol_height`` higher (on a loaded machine an iterate predicting -270 m was
    flown for 271 steps). The plan kept is re-anchored at the measurement: its states
    become its inputs simulated from x0, so the next prediction is of the input flown,
    and a run of fallbacks does not drift away from the kite (in a real-time run the
    root of such a plan was 0.19 rad off after a few samples)."""
    usable = fb.qp_usable and it.finite()
    h_it, roll_it = (fb.h, fb.roll) if usable else (None, None)
    if usable and h_it is None:
        h_it, roll_it = ev.rollout(it, x0)
    h_guess, roll_guess = ev.rollout(guess, x0)
    low_it = float(h_it.min()) if h_it is not None and np.isfinite(h_it).all() else -math.inf
    low_guess = float(h_guess.min()) if np.isfinite(h_guess).all() else -math.inf
    if usable and low_guess <= low_it + tol_height:
        kept, h, roll, name = it, h_it, roll_it, 'iterate'
    else:
        kept, h, roll, name = guess, h_guess, roll_guess, 'shifted_plan'
    u = float(kept.U[0])
    return Flown(plan=ev.anchored(kept, x0, roll), name=name, u=u, h=h, usable=usable)

"""The background IPOPT solve of ``prepare_solver='ipopt_background'`` and its merging.

:class:`BackgroundPlanner` keeps at most one solve running: launched by a preparation
for the state predicted ``lead()`` samples ahead (warm-started from the plan shifted to
that sample), it runs the reference controller's step in a daemon thread and polishes
its plan there by SQP iterations (in the thread's own workspace). The solve is due at
its sample: :meth:`BackgroundPlanner.due` hands it over (waiting for it in lock-step),
:meth:`BackgroundPlanner.merge` turns it into the guess of that sample (shifted on if it
ended late), or drops it.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from kite_control.solvers.fast import sqp
from kite_control.solvers.fast.bridge import IpoptBridge
from kite_control.solvers.fast.options import FastNMPCOptions
from kite_control.solvers.fast.sqp import Workspace
from kite_control.solvers.fast.treemaps import Iterate
from kite_control.solvers.nmpc import RetryCooldown, StepResult


def background_counts() -> dict:
    """Fresh ``background_stats``: solves merged, late (ended after their sample, merged
    or not) and discarded, each solve's wall time [s] and the lead of each launched."""
    return {'merged': 0, 'late': 0, 'discarded': 0, 'solve_s': [], 'leads': []}


class BackgroundSolve:
    """One call of ``fn(*args)`` in a daemon thread, due at sample ``target``. CasADi
    releases the GIL while IPOPT runs, so the real-time iterations go on beside it.
    ``slowdown`` > 1 (a test and benchmark knob) makes it end that many times its
    compute time after it started, as on a slower computer."""

    def __init__(self, fn: Callable[..., Any], args: tuple, target: int,
                 slowdown: float = 1.0) -> None:
        self.target = target
        self.slowdown = slowdown
        self.result = None
        self.error: BaseException | None = None
        self.elapsed_s = math.nan
        self._done = threading.Event()
        self._t0 = time.perf_counter()
        threading.Thread(target=self._run, args=(fn, args), daemon=True,
                         name='kite-nmpc-background-ipopt').start()

    def _run(self, fn: Callable[..., Any], args: tuple) -> None:
        try:
            self.result = fn(*args)
            if self.slowdown > 1.0:
                # The slow-computer emulation: the solve ends as late as it would there.
                time.sleep((self.slowdown - 1.0) * (time.perf_counter() - self._t0))
        except BaseException as err:  # handed to the main thread at the merge
            self.error = err
        finally:
            self.elapsed_s = time.perf_counter() - self._t0
            self._done.set()

    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._done.wait(timeout)


class BackgroundPlanner:
    """The queue of background solves of one controller.

    ``bridge``: the IPOPT controller (only the thread touches it while a solve runs) and
    its NLP <-> tree conversions; ``workspace``: the caller's (for shifting
    and merging); ``make_workspace``: builds the thread's own, at its first polish.
    ``job``: the solve queued (running or finished), ``stats``: ``background_counts()``;
    ``cooldown``: the reference controller's retry cooldown of the solves for predicted
    states (the flown IPOPT steps keep their own: one that follows a background solve
    whose retries all failed is still retried).
    """

    def __init__(self, options: FastNMPCOptions, realtime: bool, Ts: float, N: int,
                 bridge: IpoptBridge, workspace: Workspace,
                 make_workspace: Callable[[], Workspace]) -> None:
        self.options, self.realtime, self.Ts, self.N = options, realtime, Ts, N
        self.bridge = bridge
        self.workspace, self._make_workspace = workspace, make_workspace
        self._thread_ws: Workspace | None = None   # the background thread's, made there
        self.job: BackgroundSolve | None = None
        self.stats = background_counts()
        self.cooldown = RetryCooldown()
        #: The slow-computer emulation of the background solves (1 = off).
        self.slowdown = 1.0

    def reset_stats(self) -> None:
        self.stats = background_counts()

    def close(self, timeout: float | None = None) -> bool:
        """Wait for the queued solve at most ``timeout`` s (None: until it ends) and drop
        it; False when it is still running then."""
        if self.job is not None:
            if not self.job.wait(timeout):
                return False
            self.job = None
        return True

    def wait(self) -> None:
        """Wait for the queued solve to end, keeping it queued (the reference controller
        is the thread's until then)."""
        if self.job is not None:
            self.job.wait()

    def due(self, j: int) -> tuple[BackgroundSolve | None, float]:
        """(The finished solve due at sample ``j`` (or, in real time, overdue), taken off
        the queue, or None; the time spent waiting for it [s]). In lock-step the solve
        due now is waited for."""
        job, waited = self.job, 0.0
        if job is not None and job.target == j and not self.realtime:
            t0 = time.perf_counter()
            job.wait()
            waited = time.perf_counter() - t0
        if job is not None and job.done() and job.target <= j:
            self.job = None
            return job, waited
        return None, waited

    def discard(self) -> None:
        """Drop the finished solve still queued (counted as discarded); its errors still
        reach the caller."""
        job, self.job = self.job, None
        if job is not None:
            self._result(job)
            self.stats['discarded'] += 1

    def _result(self, job: BackgroundSolve) -> tuple[StepResult, Iterate | None]:
        """A finished solve's ``(StepResult, plan or None)``, its wall time counted; its
        error, if it raised one, re-raised here."""
        if job.error is not None:
            raise RuntimeError(f'background IPOPT solve failed: {job.error!r}') from job.error
        self.stats['solve_s'].append(job.elapsed_s)
        return job.result

    def lead(self) -> int:
        """Samples ahead the next solve is for: ``background_lead``; in real time with
        ``adaptive_lead``, once solves have ended, ``lead_margin`` x the median wall time
        of the last 5, in samples (a solve launched after the command of sample k for
        sample k + L has L x Ts), between 1 and N / 2. A lead longer than the solves
        need costs: in a ROS-free multistage_1 loop with real-time fallbacks and every
        solve waited for, 90 samples flew 256.58 kN with lead 2, 226.68 with lead 4
        (lock-step, IPOPT re-solving the failed steps: 261.19).
        """
        o = self.options
        recent = self.stats['solve_s'][-5:]
        if not (self.realtime and o.adaptive_lead and recent):
            return o.background_lead
        need = math.ceil(o.lead_margin * float(np.median(recent)) / self.Ts)
        return int(min(max(need, 1), max(self.N // 2, 1)))

    def launch(self, it: Iterate, j: int) -> None:
        """Start the solve due ``lead()`` samples after sample ``j``, from ``it`` (the
        plan the preparation keeps; with ``merge_at='step'`` the last step's own plan,
        one sample earlier, since that solve is merged a sample sooner)."""
        lead = self.lead()
        self.stats['leads'].append(lead)
        ev = self.workspace.evaluator
        plan = it
        for _ in range(lead - 1):
            plan = ev.advance(plan)[0]
        x_target = ev.maps.shifted(plan).X[0].copy()   # the root: no simulation needed
        self.bridge.ensure()
        plan = plan.copy() if plan is it else plan   # the thread's own
        self.job = BackgroundSolve(self.solve_ahead, (x_target, plan), j + lead,
                                   self.slowdown)

    def solve_ahead(self, x_target: np.ndarray,
                    plan: Iterate) -> tuple[StepResult, Iterate | None]:
        """(In the background thread.) The reference controller's step at the
        predicted state, warm-started from the plan (converted to the collocation NLP
        here; the reference shifts it once more itself), and its solution made
        shooting-consistent there by ``polish_iter`` SQP iterations (in the thread's own
        workspace); only this thread touches the reference controller while a job runs.
        Its retries pause by the planner's own :attr:`cooldown`: with one shared with the
        flown steps, multistage_1_fast on the campaign's draw 4 (lock-step) skipped the
        retries of the IPOPT step it flew at sample 397, where a background solve's had
        just failed, and flew +7.07 into a plan 9.41 m under h_min; the kite went down
        to 92.83 m."""
        ref = self.bridge.reference
        ref._w, ref._plan = self.bridge.to_w(plan), None
        r = ref.step(x_target, cooldown=self.cooldown)
        solved = self.bridge.solved_plan(r)
        o = self.options
        if solved is not None and o.polish_iter:
            if self._thread_ws is None:
                self._thread_ws = self._make_workspace()
            solved = sqp.polished(self._thread_ws, solved, x_target, o.polish_iter,
                                  o.tol_step)
        return r, solved

    def merge(self, job: BackgroundSolve, it: Iterate, j: int,
              iterations: int | None = None) -> tuple[Iterate | None, str]:
        """(The plan of ``job`` as the guess of sample ``j`` (``it``: the guess it
        replaces, whose root is the newest prediction of the sample's state), shifted on
        when late, polished there by ``iterations`` (default ``merge_iter``) SQP
        iterations and linearised; or None where it failed, is too late or cannot be
        linearised; and the IPOPT status of the solve)."""
        r, new = self._result(job)
        stats = self.stats
        late = j - job.target
        stats['late'] += int(late > 0)
        max_late = min(self.options.late_merge_max, self.N - 1) if self.realtime else self.N - 1
        if new is None or late > max_late:
            # Failed, or later than late_merge_max samples: shifting a tree plan moves
            # its root to the scenarios' weighted mean while every branch goes on from
            # its own states, so the shooting defects grow with the branches' spread
            # (multistage_1, ROS-free lock-step loop with every merge forced 2 samples
            # late: 0.64 rad median before the polish, 243.54 against 259.42 kN over 60
            # samples; the same loop discarding those plans: 258.91 kN).
            stats['discarded'] += 1
            return None, r.status
        ws = self.workspace
        for _ in range(late):
            new = ws.evaluator.advance(new)[0]
        # Polished in the thread at the state it was solved for (predicted lead samples
        # ago); merge_iter SQP iterations take it to the newest prediction of this
        # sample's state.
        x_pred = it.X[0].copy()
        n = self.options.merge_iter if iterations is None else iterations
        new = sqp.polished(ws, new, x_pred, n, self.options.tol_step)
        if not sqp.linearise(ws, new):
            # The caller linearises the plan it keeps instead.
            stats['discarded'] += 1
            return None, r.status
        stats['merged'] += 1
        return new, r.status

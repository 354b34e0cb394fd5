"""One implementation flying one closed loop of ``kite-bench`` (ROS-free): the timed step,
the plant sample, the fast path's preparation, in the order the controller node keeps
them, and the benchmark's true plant (:func:`make_plant`)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from kite_control.solvers.nmpc import StepResult
from kite_plant.params import KiteParameters
from kite_plant.simulator import DEFAULT_X_INIT_DEG, PlantSimulator
from kite_plant.wind import SinusoidWind

TRUE_E0 = 5.0
TRUE_C_TILDE = 0.028
WIND = SinusoidWind(mean=10.0, amplitude=5.0, frequency=0.1)


@dataclass
class Contender:
    """One implementation flying one closed loop.

    ``key``: ``ours_ipopt``, ``ours_fast`` or ``do_mpc``. ``solver_time`` gives the
    solver's own time of the last step [s]. ``prepare`` is the fast path's
    measurement-free preparation, called (and timed) before each ``step``.
    """

    key: str
    label: str
    controller: Any
    plant: PlantSimulator
    setup_s: float
    solver_time: Callable[[StepResult], float]
    prepare: Callable[[], None] | None = None
    #: Real-time pacing [s]: a step starts no sooner than this after the previous one, as
    #: on the wall clock (the background IPOPT solve gets the sample it would get there).
    pace_s: float | None = None
    size: dict = field(default_factory=dict)
    warmup: dict = field(default_factory=dict)
    error: str | None = None
    results: list[StepResult] = field(default_factory=list)
    step_s: list[float] = field(default_factory=list)       # prepare + step [s]
    wait_s: list[float] = field(default_factory=list)       # of prepare: background wait
    feedback_s: list[float] = field(default_factory=list)   # step() alone [s]
    solver_s: list[float] = field(default_factory=list)
    thrust_N: list[float] = field(default_factory=list)
    heights_m: list[float] = field(default_factory=list)
    paced_s: list[float] = field(default_factory=list)      # time slept before each step
    #: Per step, where an IPOPT step's time went (``EconomicNMPC.last_profile``).
    profiles: list[dict] = field(default_factory=list)
    #: The slow-computer emulation: each step and preparation takes this many times its
    #: compute time (a sleep after it, counted as the controller's time per sample).
    slowdown: float = 1.0
    #: An online estimator fed this loop's states and inputs, timed per sample (the
    #: estimator node's work: ``kite_control.estimation.online``), or None.
    estimator: Any = None
    estimator_s: list[float] = field(default_factory=list)
    _last_start: float | None = field(default=None, init=False, repr=False)  # of the last step

    def take_step(self) -> None:
        """One timed step of the controller, one plant sample, then (fast path) the
        timed preparation for the next sample, in the order the controller node keeps:
        the command goes out first, the preparation runs while the plant flies."""
        slept = 0.0
        if self.pace_s is not None and self._last_start is not None:
            slept = max(self._last_start + self.pace_s - time.perf_counter(), 0.0)
            if slept > 0.0:
                time.sleep(slept)
        self._last_start = time.perf_counter()
        self.paced_s.append(slept)
        x = self.plant.current.y
        t0 = time.perf_counter()
        r = self.controller.step(x)
        elapsed = time.perf_counter() - t0
        # In lock-step the step or the preparation may wait for the background IPOPT
        # solve (another core's work, timed on its own): the foreground work excludes it.
        wait_step = float(getattr(self.controller, 'last_wait_s', 0.0)) if self.prepare else 0.0
        t_step = self._slowed(elapsed, wait_step)
        profile = getattr(self.controller, 'last_profile', None)
        if isinstance(profile, dict):
            self.profiles.append(dict(profile))
        if self.estimator is not None:
            t0 = time.perf_counter()
            t = self.plant.current.t
            self.estimator.measured(t, x)
            self.estimator.applied(t, r.u)
            self.estimator_s.append(time.perf_counter() - t0)
        tr = self.plant.step(r.u)
        t_prep = wait_prep = 0.0
        if self.prepare is not None:
            t0 = time.perf_counter()
            self.prepare()
            wait_prep = float(getattr(self.controller, 'last_wait_s', 0.0))
            t_prep = self._slowed(time.perf_counter() - t0, wait_prep)
        self.results.append(r)
        self.feedback_s.append(t_step - wait_step)
        self.wait_s.append(wait_step + wait_prep)
        self.step_s.append(t_step - wait_step + t_prep - wait_prep)
        self.solver_s.append(float(self.solver_time(r)))
        self.thrust_N.append(tr.thrust)
        self.heights_m.append(tr.next.height)

    def _slowed(self, elapsed: float, wait: float) -> float:
        """``elapsed`` [s] as the emulated slower computer takes it (the lock-step wait
        for the background solve, ``wait``, is not compute): sleeps the difference."""
        if self.slowdown <= 1.0:
            return elapsed
        extra = (self.slowdown - 1.0) * max(elapsed - wait, 0.0)
        time.sleep(extra)
        return elapsed + extra


def make_plant(Ts: float, E0: float = TRUE_E0, c_tilde: float = TRUE_C_TILDE
               ) -> PlantSimulator:
    """The true plant of the benchmark (the same for every implementation); ``E0``,
    ``c_tilde``: another true plant in the benchmark's wind and start."""
    return PlantSimulator(params=KiteParameters(E0=E0, c_tilde=c_tilde), wind=WIND,
                          x0=np.radians(DEFAULT_X_INIT_DEG), Ts=Ts)

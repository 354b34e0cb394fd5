"""Real-time economic and multi-stage NMPC: SQP / real-time iterations on the scenario tree.

The same OCP as :class:`kite_control.solvers.nmpc.EconomicNMPC` (an :class:`OCPDescription`),
solved fast:

- **Multiple shooting over the tree.** One state per tree node and sample, one input per
  inner node; the collocation states are replaced by an explicit RK4 integrator with
  ``substeps`` steps per sample (its error, about 1e-8 rad per sample, is far below the
  collocation's own). For ``R = 1`` and 8 branches: 321 nodes, 3 states and 1 input each.
- **Exact Hessian, convexified per node.** The Lagrangian Hessian is block diagonal over
  the nodes ([u; x], 4 x 4); each block's eigenvalues are clipped from below at
  ``hessian_floor`` (the economic objective makes the exact Hessian indefinite).
- **Tree QP by HPIPM** (:mod:`kite_control.solvers.fast.hpipm`): a Riccati recursion over the
  tree, so the branches are decoupled inside the QP solver and the cost is linear in the
  number of nodes.
- **Derivatives from one compiled function** (:mod:`kite_control.solvers.fast.codegen`): dynamics,
  Jacobians, cost gradient and Lagrangian Hessian of every edge in one call.
- **Preparation / feedback split.** :meth:`FastEconomicNMPC.prepare` shifts the last
  solution and linearises at the shifted guess; :meth:`FastEconomicNMPC.step` then only
  sets the measured state and solves the QP (the real-time iteration), followed by up
  to ``max_iter - 1`` further SQP iterations while the step is not converged. With
  ``prepare_solver='ipopt'`` (advanced step) the preparation solves the full NLP by
  IPOPT at the predicted state, and the step only corrects that solution for the
  measured state. With ``prepare_solver='ipopt_background'`` that IPOPT solve runs in a
  background thread for the state predicted ``background_lead`` samples ahead, so it may
  take that many samples, while every sample gets its real-time iterations from the
  latest plan; the solution is merged into the plan at the sample it was solved for
  (in real time only when it ends in time, with the lead adapted to the solve times).
- **IPOPT as reference and fallback.** The first step (cold start) and every step whose
  fast solve fails (QP failure, non-finite values, constraint violation above the
  tolerances) are solved by the reference :class:`EconomicNMPC` on the collocation NLP
  of :mod:`kite_control.ocp.transcription` (its soft height constraint and retries
  included), started from the prepared guess; such steps are flagged
  ``fallback=True``. In real time (``realtime=True``) no step waits for IPOPT: such a
  step flies the fast iterate (or, when the QP failed, the shifted plan), also flagged
  ``fallback=True``.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np

from kite_control.solvers.fast.codegen import CompiledFunction
from kite_control.solvers.fast.hpipm import HPIPM_STATUS, HpipmOptions, ScenarioTreeQPStructure, TreeOcpQp
from kite_control.solvers.nmpc import MAX_SOFT_RETRIES, EconomicNMPC, IpoptOptions, StepResult
from kite_control.ocp.transcription import (THRUST_SCALE, OCPDescription, collocation_coefficients,
                                        trajectories)
from kite_plant.params import SettingsError, check_int, check_real

H_SCALE = 100.0  # height constraint scaling [m]
_BIG = 1e4       # "infinite" upper bound of the scaled height constraint
SLACK_CURVATURE = 1e-4  # quadratic weight of the QP's slacks (regularisation)
# L1 weight per rad and scenario of the QP's theta / phi slacks (the height slack's is
# 1 per metre: a rad of theta is some 300 m). On multistage_1's QP 1e4 took HPIPM to its
# 60-iteration limit (35.6 ms); 1e2 takes 16 iterations, 9.5 ms (8.8 ms with hard bounds).
STATE_SLACK_WEIGHT = 1e2
# The QP's floor under theta [rad] (20 m of height at L = 400 m): the NLP's is 0, where
# the model's 1 / sin(theta) makes a linearisation worthless (at a real-time plan whose
# pessimistic scenario went down to theta = 2e-15 the QP's dynamics offsets reached 1e12).
THETA_FLOOR = 0.05
# The state box of the QP and of anchoring: theta <= pi/2 (overhead), |phi| <= pi/2.
THETA_MAX = PHI_MAX = math.pi / 2
PREPARE_SOLVERS = ('sqp', 'ipopt', 'ipopt_background')
MERGE_POINTS = ('prepare', 'step')
NOT_FINITE = -1   # step status: the iterate could not be linearised (not finite)
INTEGRATORS = ('rk4', 'collocation')


@dataclass(frozen=True)
class FastNMPCOptions:
    """Settings of the fast SQP path.

    ``integrator``: the shooting map of one sample. ``'rk4'``: ``substeps`` explicit
    RK4 steps (close to the exact flow). ``'collocation'``: the design's own collocation
    (scheme, degree, elements), the collocation states found by ``newton_iter`` Newton
    iterations from an RK4 guess and their sensitivities by the implicit function
    theorem, so the fast path solves the same discretised problem as IPOPT.
    ``substeps``: RK4 steps per sample. ``prepare_iter``: SQP iterations in
    :meth:`FastEconomicNMPC.prepare`, with the initial state at its prediction.
    ``max_iter``: SQP iterations per step (1 = pure
    real-time iteration). ``rescue_iter``: further SQP iterations for a step whose
    ``max_iter`` iterations end outside the tolerances below while still moving (not
    converged), before it falls back; in real time only while the step has taken less
    than ``rescue_budget`` x Ts. ``tol_step``: stop iterating when the largest change of the
    inputs [-] falls below it. ``hessian_floor``: smallest eigenvalue kept in each
    node's Hessian block (inputs scaled to [-1, 1]). ``convexify``: ``'clip'`` clips
    each node's block, ``'abs'`` mirrors its negative eigenvalues, ``'riccati'`` clips
    only where the backward Riccati recursion needs it. ``tol_dynamics`` [rad] and
    ``tol_height`` [m]: largest defect of the shooting constraints and largest height
    violation accepted on the prediction; above them the step goes to IPOPT.
    ``polish_iter``: SQP iterations after an IPOPT solve, to make the iterate
    consistent with the shooting discretisation. ``prepare_solver``: ``'sqp'`` prepares
    with ``prepare_iter`` SQP iterations only; ``'ipopt'`` (advanced step) also solves
    the full NLP by IPOPT at the predicted state and linearises at that solution, so the
    step's few SQP iterations start in the basin a converged solve would pick (SQP
    iterations alone stay in the shifted plan's basin, and the economic optimum jumps
    between basins as the horizon moves); ``'ipopt_background'`` solves it in a
    background thread for the state ``background_lead`` samples ahead (see
    :class:`FastEconomicNMPC`); ``polish_iter`` then runs in that thread, at the state
    solved for, and ``merge_iter`` SQP iterations in the preparation that merges the
    plan, at the newest prediction of the sample's state. ``merge_at``: where a
    background plan joins: ``'prepare'`` (the preparation after the sample it was
    solved for, polished there by ``merge_iter`` iterations to the next prediction) or
    ``'step'`` (the start of the step of that sample: its feedback iterations start from
    the plan solved for the predicted state, with no polish and no shifted plan
    linearised in the preparation). ``compile``: gcc-compile the
    derivative functions (cached). ``qp``: HPIPM settings (YAML ``solver.fast.qp``,
    each given one replacing its default). ``ipopt``: settings of
    the IPOPT reference/fallback solver.

    In real time only: with ``adaptive_lead`` the background lead is ``lead_margin`` x
    the recent solve times (:meth:`FastEconomicNMPC.lead`); a solve that ends more than
    ``late_merge_max`` samples after its sample is dropped; the design's soft retries
    are capped at ``realtime_retries`` (None: not capped); IPOPT takes the options
    ``realtime_ipopt`` (e.g. ``tol``, ``mu_init``) on top of ``ipopt``.
    """

    integrator: Literal['rk4', 'collocation'] = 'rk4'
    newton_iter: int = 3
    substeps: int = 2
    prepare_iter: int = 3
    max_iter: int = 2
    rescue_iter: int = 0
    rescue_budget: float = 0.25
    tol_step: float = 1e-4
    hessian_floor: float = 1e-6
    convexify: Literal['riccati', 'clip', 'abs'] = 'clip'
    tol_dynamics: float = 0.05
    tol_height: float = 0.5
    polish_iter: int = 5
    prepare_solver: Literal['sqp', 'ipopt', 'ipopt_background'] = 'sqp'
    background_lead: int = 4
    adaptive_lead: bool = True
    lead_margin: float = 1.25
    late_merge_max: int = 0
    realtime_retries: int | None = 0
    realtime_ipopt: dict | None = None
    merge_iter: int = 1
    merge_at: Literal['prepare', 'step'] = 'prepare'
    compile: bool = True
    # mu0 100: 13 instead of 18 IPM iterations on multistage_1's tree QP (11 instead of 12
    # on standard_1's), the solution as close to a 1e-10 solve.
    qp: HpipmOptions = field(default_factory=lambda: HpipmOptions(mode='speed', iter_max=60,
                                                                  mu0=100.0))
    ipopt: IpoptOptions = field(default_factory=IpoptOptions)

    def __post_init__(self) -> None:
        self.qp.check('solver.fast.qp')
        check_int('solver.fast.substeps', self.substeps, 1, 50)
        check_int('solver.fast.newton_iter', self.newton_iter, 1, 20)
        if self.integrator not in INTEGRATORS:
            raise SettingsError('solver.fast.integrator', self.integrator,
                                f"one of {list(INTEGRATORS)}")
        check_int('solver.fast.max_iter', self.max_iter, 1, 100)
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
        if self.merge_at not in MERGE_POINTS:
            raise SettingsError('solver.fast.merge_at', self.merge_at,
                                f"one of {list(MERGE_POINTS)}")
        if self.prepare_solver not in PREPARE_SOLVERS:
            raise SettingsError('solver.fast.prepare_solver', self.prepare_solver,
                                f"one of {list(PREPARE_SOLVERS)}")


@dataclass
class _Workspace:
    """One thread's QP and evaluation buffers."""

    qp: TreeOcpQp
    f_edge: CompiledFunction
    f_check: CompiledFunction
    f_roll: CompiledFunction
    edge_in: np.ndarray
    edge_out: np.ndarray
    check_out: np.ndarray
    roll_x0: np.ndarray
    roll_u: np.ndarray
    roll_p: np.ndarray
    roll_out: np.ndarray


@dataclass
class _Iterate:
    """Primal-dual point on the tree: states X (Nn, 3) [rad], scaled inputs U (Nn,),
    dynamics multipliers PI (Nn - 1, 3), height multipliers LAM (Nn,)."""

    X: np.ndarray
    U: np.ndarray
    PI: np.ndarray
    LAM: np.ndarray

    def finite(self) -> bool:
        return bool(np.isfinite(self.X).all() and np.isfinite(self.U).all()
                    and np.isfinite(self.PI).all() and np.isfinite(self.LAM).all())

    def copy(self) -> '_Iterate':
        return _Iterate(self.X.copy(), self.U.copy(), self.PI.copy(), self.LAM.copy())


def _background_counts() -> dict:
    # late: solves that ended after their sample (merged or not); leads: samples ahead
    # of each solve launched
    return {'merged': 0, 'late': 0, 'discarded': 0, 'solve_s': [], 'leads': []}


class _BackgroundSolve:
    """One call of ``fn(*args)`` in a daemon thread, due at sample ``target``. CasADi
    releases the GIL while IPOPT runs, so the real-time iterations go on beside it."""

    def __init__(self, fn, args: tuple, target: int) -> None:
        self.target = target
        self.result = None
        self.error: BaseException | None = None
        self.elapsed_s = math.nan
        self._done = threading.Event()
        self._t0 = time.perf_counter()
        threading.Thread(target=self._run, args=(fn, args), daemon=True,
                         name='kite-nmpc-background-ipopt').start()

    def _run(self, fn, args: tuple) -> None:
        try:
            self.result = fn(*args)
        except BaseException as err:  # handed to the main thread at the merge
            self.error = err
        finally:
            self.elapsed_s = time.perf_counter() - self._t0
            self._done.set()

    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._done.wait(timeout)


def _rk4(ode, x, u, p, h: float, steps: int):
    dt = h / steps
    for _ in range(steps):
        k1 = ode(x, u, p)
        k2 = ode(x + dt / 2 * k1, u, p)
        k3 = ode(x + dt / 2 * k2, u, p)
        k4 = ode(x + dt * k3, u, p)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _collocation_guesses(ode, x, u, p, h_el: float, tau, n_el: int, point_steps: int,
                         element_steps: int):
    """RK4 values at the collocation points (``point_steps`` steps from each element's
    start) and at the inner element ends (``element_steps`` steps per element)."""
    pts, ends, xs = [], [], x
    for e in range(n_el):
        for j in range(1, len(tau)):
            pts.append(_rk4(ode, xs, u, p, h_el * tau[j], point_steps))
        xs = _rk4(ode, xs, u, p, h_el, element_steps)
        if e < n_el - 1:
            ends.append(xs)
    return pts, ends


class FastEconomicNMPC:
    """Economic NMPC (nominal or multi-stage) by SQP / real-time iterations with HPIPM.

    Same interface as :class:`kite_control.solvers.nmpc.EconomicNMPC`: ``step(x0) -> StepResult``,
    ``reset()``; plus ``prepare()``, the work between samples that needs no measurement
    (call it after applying a command; ``step`` calls it itself when it was not).
    ``fallback``: what to apply when also IPOPT fails, as in ``EconomicNMPC``.
    ``last_prepare_time_s``: wall time [s] of the last preparation, ``last_wait_s`` the
    time the last preparation or step (whichever ran last) spent waiting for a
    background solve (lock-step only).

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
        self.options = options or FastNMPCOptions()
        self.fallback = fallback
        self.u_max = desc.u_max
        self._build_tree()
        self._build_functions()
        # IPOPT: the reference controller takes the cold start, the background solves
        # and the fallback steps. (``reference``: the height-constraint keywords of
        # EconomicNMPC, e.g. the soft constraint and retries of the multi-stage designs)
        self.realtime = bool(realtime)
        ipopt = self.options.ipopt
        if self.realtime and self.options.realtime_ipopt:
            rt = dict(self.options.realtime_ipopt)
            ipopt = dataclasses.replace(ipopt, tol=float(rt.pop('tol', ipopt.tol)),
                                        extra={**ipopt.extra, **rt})
        if self.realtime and self.options.realtime_retries is not None:
            # In real time IPOPT solves only in the background (and the cold start), and
            # each soft retry is one more full solve that its plan waits for.
            reference = {**reference, 'retries': min(
                reference.get('retries', MAX_SOFT_RETRIES), self.options.realtime_retries)}
        self.reference = EconomicNMPC(desc, ipopt, fallback, **reference)
        # A soft design's height constraint is soft in the QP too, with the NLP's L1
        # weight per metre and scenario through the node, so the QP has a solution where
        # the tree cannot keep h_min.
        self.soft = self.reference.height == 'soft'
        # In real time the QP's theta / phi bounds are soft and theta has a floor (a
        # real-time fallback can leave a plan the QP cannot keep within hard bounds). In
        # lock-step they stay hard, at the NLP's [0, pi/2]: there the soft bounds changed
        # the closed loop, and on E0 = 5, c_tilde = 0.005 (ROS-free, as in the study)
        # the loop with them dived into the water at t = 34 s where the one with hard
        # bounds kept 106.84 m over the same 135 samples (and the hard-bound loop went
        # down to 57 m at t = 95 s in the study: neither is safe on that case yet).
        self._theta_low = THETA_FLOOR if self.realtime else 0.0
        self._ws = self._workspace()   # the caller's; the background thread has its own
        self.compiled = self._ws.f_edge.compiled
        self._rows_h = None
        self._it: _Iterate | None = None      # last accepted solution
        self._guess: _Iterate | None = None   # prepared (shifted) guess
        self._guess_linearised = True         # the QP holds the guess's linearisation
        self._prepared = False
        self.last_prepare_time_s = 0.0
        self.last_wait_s = 0.0   # of that, waiting for the background solve (lock-step)
        self.advanced_step_status = ''
        self.timing: dict[str, float] = {}
        self._k = 0                              # samples answered since the reset
        self._job: _BackgroundSolve | None = None
        self._bg_ws: _Workspace | None = None    # the background thread's, made there
        self.background_stats = _background_counts()

    # ------------------------------------------------------------------ set-up
    def _build_tree(self) -> None:
        tree = self.desc.tree
        if tree.shared_inputs != 1:
            raise SettingsError('shared_inputs', tree.shared_inputs,
                                "1 with solver.backend fast (its tree QP shares the first "
                                "input only)")
        md = len(tree.branch_values)
        R = tree.robust_horizon if md > 1 else 0
        self._structure = ScenarioTreeQPStructure(md, R, tree.N)
        topo = self._structure.topology
        Nn = topo.Nn
        N = tree.N
        # Branch history of every node (realisation taken at robust stages 0..R-1).
        hist: list[tuple[int, ...]] = [()] * Nn
        for n in range(1, Nn):
            d = int(topo.dad[n])
            hist[n] = hist[d] + ((int(topo.idxkid[n]),) if topo.stage[n] <= R else ())
        node_of = {(int(topo.stage[n]), hist[n]): n for n in range(Nn)}
        # Largest |u| per node, scaled: the design's bound on every input (u_max, or less
        # under min_glide_ratio) at the nodes of stages 0..N-1; the leaves keep u_max.
        self.u_first_max = self.desc.input_bound()
        self.u_bound = np.where(np.asarray(topo.stage) < N, self.u_first_max / self.desc.u_max,
                                1.0)
        S = tree.n_scenarios
        paths = np.zeros((S, N + 1), dtype=int)
        for s in range(S):
            h = tuple(int(b) for b in tree.histories[s]) if R else ()
            for k in range(N + 1):
                paths[s, k] = node_of[(k, h[:min(k, R)])]
        w_node = np.zeros(Nn)
        self.node_scenarios = np.zeros(Nn)   # scenarios through each node
        for s in range(S):
            np.add.at(w_node, paths[s], tree.weights[s])
            np.add.at(self.node_scenarios, paths[s], 1.0)
        # Edge e leads into node e + 1; its parameters are the branch of the sample.
        E = Nn - 1
        kid = np.arange(1, Nn)
        self.edge_dad = topo.dad[kid].astype(int)
        self.edge_p = np.zeros((E, 3))
        for e, n in enumerate(kid):
            k = int(topo.stage[n])
            b = hist[n][min(k - 1, R - 1)] if R else 0
            self.edge_p[e] = tree.branch_values[b]
        self.edge_w = w_node[kid]
        self.topo, self.Nn, self.E, self.N = topo, Nn, E, N
        # Nodes per stage; for each kid at stage k + 1 the position of its parent among
        # the stage-k nodes (for the backward Riccati sweep of the convexification).
        self._stage_nodes = [np.flatnonzero(topo.stage == k) for k in range(N + 1)]
        self._dad_local = [None] + [
            np.searchsorted(self._stage_nodes[k - 1], topo.dad[self._stage_nodes[k]])
            for k in range(1, N + 1)]
        # Where every stage-k node has one kid: the kid of each node, in node order.
        self._kid_order = [None] + [np.argsort(dl) for dl in self._dad_local[1:]]
        self.paths = paths
        self.leaf = topo.nkids == 0
        self.inner = ~self.leaf
        # Shift maps: the new value at node n is the weighted mean over the scenarios
        # through n of the old value one sample later along the same scenario.
        dst, src, wt = [], [], []
        for s in range(S):
            for k in range(N + 1):
                dst.append(paths[s, k])
                src.append(paths[s, min(k + 1, N)])
                wt.append(tree.weights[s])
        dst, src, wt = np.array(dst), np.array(src), np.array(wt)
        tot = np.zeros(Nn)
        np.add.at(tot, dst, wt)
        self._shift = (dst, src, wt / tot[dst])
        # Inputs: node at stage k takes the input of stage k + 1 (the last stage repeats).
        src_u = np.array([paths[s, min(k + 1, N - 1)] for s in range(S) for k in range(N + 1)])
        self._shift_u_src = src_u

    def _build_functions(self) -> None:
        desc, o = self.desc, self.options
        model = desc.model
        x = ca.SX.sym('x', 3)
        us = ca.SX.sym('us')
        p = ca.SX.sym('p', 3)
        w = ca.SX.sym('w')
        pi = ca.SX.sym('pi', 3)
        u = desc.u_max * us
        c = -w * model.thrust(x, u, p) / (self.N * THRUST_SCALE)
        z = ca.vertcat(us, x)
        gc = ca.gradient(c, z)
        if o.integrator == 'collocation':
            F, A, B, H = self._collocation_sample(x, us, p, pi, c)
        else:
            F = _rk4(model.ode, x, u, p, desc.Ts, o.substeps)
            A = ca.jacobian(F, x)
            B = ca.jacobian(F, us)
            H = ca.hessian(c + ca.dot(pi, F), z)[0]
        inp = ca.vertcat(x, us, p, w, pi)
        full = ca.vertcat(F, ca.vec(A), B, c, gc, ca.vec(H))
        edge = ca.Function('kite_edge', [inp], [ca.densify(full)])
        check = ca.Function('kite_edge_value', [inp], [ca.densify(ca.vertcat(F, c))])
        self._n_full = full.numel()
        E = self.E
        self._edge_map, self._check_map = edge.map(E), check.map(E)
        # Every scenario's states simulated from the root with the plan's inputs along
        # its path (the plan's own states may carry shooting defects).
        step = ca.Function('kite_step', [x, us, p], [F])
        self._roll_map = step.mapaccum('kite_rollout', self.N).map(self.paths.shape[0])

    def _workspace(self) -> '_Workspace':
        """The buffers of one thread's evaluations and QP solves (the compiled library
        is shared; its work arrays and the QP are not)."""
        o, E, N, S = self.options, self.E, self.N, self.paths.shape[0]
        ws = _Workspace(
            qp=TreeOcpQp(self._structure, 3, 1, (0, 1), 1, o.qp, soft=self.soft,
                          soft_states=self.realtime),
            f_edge=CompiledFunction(self._edge_map, compile=o.compile),
            f_check=CompiledFunction(self._check_map, compile=o.compile),
            f_roll=CompiledFunction(self._roll_map, compile=o.compile),
            edge_in=np.zeros((E, 11)), edge_out=np.zeros((E, self._n_full)),
            check_out=np.zeros((E, 4)), roll_x0=np.zeros((S, 3)), roll_u=np.zeros((S * N, 1)),
            roll_p=self.edge_p[self.paths[:, 1:].ravel() - 1].copy(),
            roll_out=np.zeros((S * N, 3)))
        ws.edge_in[:, 4:7] = self.edge_p
        ws.edge_in[:, 7] = self.edge_w
        self._init_qp_constants(ws.qp)
        return ws

    def _collocation_sample(self, x, us, p, pi, c):
        """One sample of the design's collocation as a shooting map: the end state F,
        its Jacobians A (x) and B (scaled u), and the Hessian over z = [us; x] of
        c + pi' F, with the collocation states Z eliminated.

        With residuals G(z, Z) = 0: dZ/dz = -G_Z^-1 G_z; the reduced Hessian is
        T' hess_{z,Z}(c + pi' F + lam' G) T with T = [I; dZ/dz] and lam solving
        F_Z' pi + G_Z' lam = 0. Z itself comes from Newton iterations started at RK4
        values at the collocation times (unrolled, so everything stays one SX function)."""
        desc = self.desc
        model, d, n_el = desc.model, desc.degree, desc.elements
        C, D, tau = collocation_coefficients(d, desc.scheme)
        h = desc.Ts / n_el
        nZ = 3 * d * n_el
        u = desc.u_max * us
        z = ca.vertcat(us, x)
        Zs = ca.SX.sym('Z', nZ)

        def residuals(Z):
            G, xs = [], x
            for e in range(n_el):
                pts = [xs] + [Z[3 * (e * d + j):3 * (e * d + j + 1)] for j in range(d)]
                for j in range(1, d + 1):
                    G.append(h * model.ode(pts[j], u, p) - sum(C[r, j] * pts[r]
                                                               for r in range(d + 1)))
                xs = sum(D[r] * pts[r] for r in range(d + 1))
            return ca.vertcat(*G), xs

        G, F = residuals(Zs)
        GZ = ca.jacobian(G, Zs)
        S = -ca.solve(GZ, ca.jacobian(G, z))            # dZ/dz
        J = ca.jacobian(F, z) + ca.jacobian(F, Zs) @ S  # dF/dz
        lam_s = ca.SX.sym('lam', nZ)
        lam = -ca.solve(GZ.T, ca.jacobian(F, Zs).T @ pi)
        Hfull = ca.hessian(c + ca.dot(pi, F) + ca.dot(lam_s, G), ca.vertcat(z, Zs))[0]
        T = ca.vertcat(ca.SX.eye(4), S)
        H = ca.substitute(T.T @ Hfull @ T, lam_s, lam)
        # Z: RK4 guesses at the collocation times, then Newton on G.
        guess, _ = _collocation_guesses(model.ode, x, u, p, h, tau, n_el, 1,
                                        self.options.substeps)
        Z = ca.vertcat(*guess)
        newton = ca.Function('colloc_newton', [Zs, x, us, p], [Zs - ca.solve(GZ, G)])
        for _ in range(self.options.newton_iter):
            Z = newton(Z, x, us, p)
        out = ca.substitute([F, J[:, 1:4], J[:, 0], H], [Zs], [Z])
        return out[0], out[1], out[2], out[3]

    def _init_qp_constants(self, qp: TreeOcpQp) -> None:
        qp.lb[:, 0] = -self.u_bound
        qp.ub[:, 0] = self.u_bound
        qp.ug[1:, 0] = _BIG
        # theta and phi bounds: soft in the real-time QP (bounds a kite in flight never
        # touches), so a QP linearised at a stale plan still has a solution.
        sx = slice(0, qp.g_slack)
        qp.zl[1:, sx] = qp.zu[1:, sx] = STATE_SLACK_WEIGHT * self.node_scenarios[1:, None]
        qp.Zl[1:, sx] = qp.Zu[1:, sx] = SLACK_CURVATURE
        if self.soft:
            # Slack in H_SCALE metres; the NLP charges soft_weight per metre per scenario.
            g = qp.g_slack
            qp.zl[1:, g] = qp.zu[1:, g] = (H_SCALE * self.reference.soft_weight
                                           * self.node_scenarios[1:])
            qp.Zl[1:, g] = qp.Zu[1:, g] = SLACK_CURVATURE

    # ------------------------------------------------------------------ evaluation
    def _evaluate(self, it: _Iterate, full: bool = True,
                  ws: '_Workspace | None' = None) -> np.ndarray:
        ws = ws or self._ws
        ein = ws.edge_in
        d = self.edge_dad
        ein[:, 0:3] = it.X[d]
        ein[:, 3] = it.U[d]
        if full:
            ein[:, 8:11] = it.PI
            ws.f_edge([ein], [ws.edge_out])
            return ws.edge_out
        ws.f_check([ein], [ws.check_out])
        return ws.check_out

    def _rollout(self, it: _Iterate, x0: np.ndarray):
        """(heights (S * N,), states (S, N, 3), a copy) of every scenario's samples 1..N
        simulated from ``x0`` with the inputs of ``it`` along its path."""
        ws = self._ws
        ws.roll_x0[:] = x0
        ws.roll_u[:, 0] = it.U[self.paths[:, :-1].ravel()]
        ws.f_roll([ws.roll_x0, ws.roll_u, ws.roll_p], [ws.roll_out])
        return (self._heights(ws.roll_out)[0],
                ws.roll_out.reshape(self.paths.shape[0], self.N, 3).copy())

    def _anchored(self, it: _Iterate, x0: np.ndarray,
                  roll: np.ndarray | None = None) -> _Iterate:
        """A copy of ``it`` with its root at ``x0`` and its states replaced by its inputs
        simulated from ``x0`` along every scenario (``roll``, from ``_rollout``, when
        already simulated), up to where a scenario's simulation leaves theta in
        [THETA_FLOOR, THETA_MAX], |phi| <= PHI_MAX (a crash: the plan's own states are
        kept from there, a linearisation there being worthless)."""
        if roll is None:
            roll = self._rollout(it, x0)[1]
        with np.errstate(invalid='ignore'):
            inside = ((roll[:, :, 0] >= THETA_FLOOR) & (roll[:, :, 0] <= THETA_MAX)
                      & (np.abs(roll[:, :, 1]) <= PHI_MAX) & np.isfinite(roll).all(axis=2))
        valid = np.logical_and.accumulate(inside, axis=1)
        new = it.copy()
        new.X[0] = x0
        new.X[self.paths[:, 1:][valid]] = roll[valid]
        return new

    def _heights(self, X: np.ndarray):
        L = self.desc.model.params.L
        st, sp = np.sin(X[:, 0]), np.sin(X[:, 1])
        ct_, cp = np.cos(X[:, 0]), np.cos(X[:, 1])
        h = L * st * cp
        dh = np.stack([L * ct_ * cp, -L * st * sp, np.zeros_like(h)], axis=1)
        return h, dh, (st, sp, ct_, cp)

    def _assemble(self, it: _Iterate, out: np.ndarray, ws: '_Workspace | None' = None) -> bool:
        """Fill the QP (all but the root state bound) from an evaluation at ``it``;
        False, with the QP left as it was, where the point or its evaluation is not
        finite (an iterate far off, e.g. after a wild full SQP step)."""
        if not (it.finite() and np.isfinite(out).all()):
            return False
        qp, Nn, E = (ws or self._ws).qp, self.Nn, self.E
        d = self.edge_dad
        F = out[:, 0:3]
        qp.A_T[:] = out[:, 3:12].reshape(E, 3, 3)
        qp.B_T[:, 0, :] = out[:, 12:15]
        qp.b[:] = F - it.X[1:]
        g = np.zeros((Nn, 4))
        np.add.at(g, d, out[:, 16:20])
        Hn = np.zeros((Nn, 4, 4))
        np.add.at(Hn, d, out[:, 20:36].reshape(E, 4, 4))
        # Height constraint h(x) >= h_min on every node after the root (scaled).
        h, dh, (st, sp, ct_, cp) = self._heights(it.X)
        L = self.desc.model.params.L
        lam = it.LAM[1:] / H_SCALE
        # Hessian of -lam * h over (theta, phi).
        Hn[1:, 1, 1] += lam * h[1:]
        Hn[1:, 2, 2] += lam * h[1:]
        Hn[1:, 1, 2] += lam * L * ct_[1:] * sp[1:]
        Hn[1:, 2, 1] += lam * L * ct_[1:] * sp[1:]
        # Leaves have no input: keep the u row out of the eigen-decomposition.
        Hn[self.leaf, 0, 0] = 1.0
        if self.options.convexify == 'riccati':
            Hc = self._convexify_riccati(Hn, out)
        else:
            ev, V = np.linalg.eigh(Hn)
            if self.options.convexify == 'abs':
                np.abs(ev, out=ev)
            np.maximum(ev, self.options.hessian_floor, out=ev)
            Hc = np.einsum('nij,nj,nkj->nik', V, ev, V)
        qp.R[:, 0, 0] = Hc[:, 0, 0]
        qp.S[:, :, 0] = Hc[:, 1:, 0]
        qp.Q[:] = Hc[:, 1:, 1:]
        qp.r[:, 0] = g[:, 0]
        qp.q[:] = g[:, 1:]
        # Bounds: inputs within their node's bound (scaled), theta in [0, THETA_MAX] (in
        # real time [THETA_FLOOR, THETA_MAX], soft), |phi| <= PHI_MAX (soft in real time).
        qp.lb[:, 0] = -self.u_bound - it.U
        qp.ub[:, 0] = self.u_bound - it.U
        inner = np.arange(1, Nn)
        off = qp.nu_n[inner]
        qp.lb[inner, off] = self._theta_low - it.X[1:, 0]
        qp.ub[inner, off] = THETA_MAX - it.X[1:, 0]
        qp.lb[inner, off + 1] = -PHI_MAX - it.X[1:, 1]
        qp.ub[inner, off + 1] = PHI_MAX - it.X[1:, 1]
        qp.C_T[1:, :, 0] = dh[1:] / H_SCALE
        qp.lg[1:, 0] = (self.desc.h_min - h[1:]) / H_SCALE
        return True

    def _convexify_riccati(self, Hn: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Modify the Hessian only as far as the backward Riccati recursion needs.

        Backwards over the stages: ``M_n = H_n + sum_kids G' P_kid G`` with
        ``G = [B A]``; the eigenvalues of ``M_n`` are clipped at ``hessian_floor``, the
        change is added to ``H_n``, and ``P_n`` is the Schur complement of the clipped
        ``M_n`` with respect to the input. Where the recursion is already positive
        definite (the reduced Hessian is), the Hessian is kept exact.
        """
        E = self.E
        G = np.empty((E, 3, 4))
        G[:, :, 0] = out[:, 12:15]
        G[:, :, 1:] = out[:, 3:12].reshape(E, 3, 3).transpose(0, 2, 1)
        P = np.zeros((self.Nn, 3, 3))
        Hc = Hn.copy()
        floor = self.options.hessian_floor
        for k in range(self.N, -1, -1):
            nodes = self._stage_nodes[k]
            M = Hn[nodes]
            if k < self.N:
                kids = self._stage_nodes[k + 1]
                Gk = G[kids - 1]
                C = np.einsum('nji,njk,nkl->nil', Gk, P[kids], Gk)
                if len(kids) == len(nodes):
                    M = M + C[self._kid_order[k + 1]]
                else:
                    M = M.copy()
                    np.add.at(M, self._dad_local[k + 1], C)
            ev, V = np.linalg.eigh(M)
            np.maximum(ev, floor, out=ev)
            Mt = np.einsum('nij,nj,nkj->nik', V, ev, V)
            Hc[nodes] += Mt - M
            if k == self.N:
                P[nodes] = Mt[:, 1:, 1:]
            else:
                P[nodes] = Mt[:, 1:, 1:] - (Mt[:, 1:, 0:1] * Mt[:, 0:1, 1:]) / Mt[:, 0:1, 0:1]
        return Hc

    def _solve_qp(self, it: _Iterate, x0: np.ndarray,
                  ws: '_Workspace | None' = None) -> tuple[int, int]:
        qp = (ws or self._ws).qp
        qp.lb[0, 1:4] = x0 - it.X[0]
        qp.ub[0, 1:4] = x0 - it.X[0]
        return qp.solve()

    def _apply_step(self, it: _Iterate, alpha: float = 1.0,
                    ws: '_Workspace | None' = None) -> float:
        qp = (ws or self._ws).qp
        du = qp.u_sol[:, 0] * self.inner
        it.X += alpha * qp.x_sol
        it.U += alpha * du
        it.PI += alpha * (qp.pi_sol - it.PI)
        lam = np.r_[0.0, qp.lam_lg[1:, 0] - qp.lam_ug[1:, 0]]
        it.LAM += alpha * (lam - it.LAM)
        return float(np.max(np.abs(du)))

    # ------------------------------------------------------------------ public API
    def reset(self) -> None:
        self.close()   # the reference controller is the background solve's until it ends
        self.reference.reset()
        self._it = None
        self._guess = None
        self._guess_linearised = True
        self._prepared = False
        self._k = 0
        self.background_stats = _background_counts()

    def close(self, timeout: float | None = None) -> bool:
        """Wait for a background solve still running (so the solver is not torn down
        under it), at most ``timeout`` seconds (None: until it ends). False when it is
        still running then (a multi-stage IPOPT solve with its retries can take tens of
        seconds; a node shutting down does not wait for it)."""
        if self._job is not None:
            if not self._job.wait(timeout):
                return False
            self._job = None
        return True

    def prepare(self) -> None:
        """Shift the last solution one sample, iterate towards the solution for the
        predicted initial state and linearise there (no measurement needed)."""
        t0 = time.perf_counter()
        self.last_wait_s = 0.0
        if self._it is None:
            self._prepared = False
            return
        o = self.options
        # The shifted plan's root (the predicted state) needs no simulation.
        it = self._shifted(self._it)
        background = o.prepare_solver == 'ipopt_background'
        job = self._due_background() if background and o.merge_at == 'prepare' else None
        merged = None
        if job is not None and not o.prepare_iter:
            # The background plan replaces the shifted one: simulate and linearise only
            # the plan kept.
            merged = self._merge(job, it, self._k)
            job = None
        linearised = True
        if merged is not None:
            it = merged
        elif background and o.merge_at == 'step' and not o.prepare_iter:
            # The step merges the background plan solved for its sample; the shifted plan
            # is simulated and linearised there only where none has arrived.
            linearised = False
        else:
            out = self._complete_shift(it)
            if not self._assemble(it, out):
                # The last plan cannot be linearised: start again from IPOPT (cold step).
                self.close()
                self._it = None
                self._prepared = False
                return
            # SQP iterations with the root held at its prediction (the weighted mean of
            # the scenarios' next states).
            x_pred = it.X[0].copy()
            for _ in range(o.prepare_iter):
                status, _ = self._solve_qp(it, x_pred)
                if status not in (0, 1):
                    break
                cand = it.copy()
                self._apply_step(cand)
                if not (cand.finite() and self._assemble(cand, self._evaluate(cand))):
                    self._assemble(it, self._evaluate(it))
                    break
                it = cand
            if o.prepare_solver == 'ipopt':
                it = self._advanced_step(it, x_pred)
            elif job is not None:
                merged = self._merge(job, it, self._k)
                if merged is not None:
                    it = merged
                else:
                    self._assemble(it, self._evaluate(it))
        if background and self._job is None:
            self._launch(it if o.merge_at == 'prepare' else self._it, self._k)
        self._guess, self._guess_linearised = it, linearised
        self._prepared = True
        self.last_prepare_time_s = time.perf_counter() - t0

    def _advanced_step(self, it: _Iterate, x_pred: np.ndarray) -> _Iterate:
        """The reference IPOPT controller's step at the predicted initial state (its own
        warm start, height handling and retries); its plan (made shooting-consistent by
        ``polish_iter`` SQP iterations) replaces ``it`` when the solve succeeded."""
        r = self.reference.step(x_pred)
        self.advanced_step_status = r.status
        w = self.reference._w
        if not (r.success or r.infeasible) or w is None or not np.isfinite(w).all():
            return it
        adopted = self._adopt(self._from_w(w, None), x_pred)
        if adopted is None:
            self._assemble(it, self._evaluate(it))
            return it
        return adopted

    def _adopt(self, new: _Iterate, x_pred: np.ndarray) -> _Iterate | None:
        """An IPOPT plan as the guess: made shooting-consistent at ``x_pred`` by
        ``polish_iter`` SQP iterations (kept as it is if they fail), linearised (None
        if it cannot be)."""
        new = self._polished(new, x_pred)
        return new if self._assemble(new, self._evaluate(new)) else None

    # ------------------------------------------------------------------ background IPOPT
    def _due_background(self) -> '_BackgroundSolve | None':
        """The finished background solve due at this sample (or, in real time, overdue),
        taken off the queue; in lock-step the solve due now is waited for."""
        j = self._k
        job = self._job
        if job is not None and job.target == j and not self.realtime:
            t0 = time.perf_counter()
            job.wait()
            self.last_wait_s = time.perf_counter() - t0
        if job is not None and job.done() and job.target <= j:
            self._job = None
            return job
        return None

    def _discard_background(self) -> None:
        """Drop the finished background solve still queued (counted as discarded); its
        errors still reach the caller."""
        job, self._job = self._job, None
        if job is not None:
            self._job_result(job)
            self.background_stats['discarded'] += 1

    def _job_result(self, job: '_BackgroundSolve'):
        """A finished background solve's ``(StepResult, plan or None)``, its wall time
        counted; its error, if it raised one, re-raised here."""
        if job.error is not None:
            raise RuntimeError(f'background IPOPT solve failed: {job.error!r}') from job.error
        self.background_stats['solve_s'].append(job.elapsed_s)
        return job.result

    def _launch(self, it: _Iterate, j: int) -> None:
        """Start the background solve due ``background_lead`` samples on, from ``it``
        (the plan the preparation keeps; with ``merge_at='step'`` the last step's own
        plan, one sample earlier, since that solve is merged a sample sooner)."""
        lead = self.lead()
        self.background_stats['leads'].append(lead)
        plan = it
        for _ in range(lead - 1):
            plan = self._advance(plan)[0]
        x_target = self._shifted(plan).X[0].copy()   # the root: no simulation needed
        self._ensure_maps()
        plan = plan.copy() if plan is it else plan   # the thread's own
        self._job = _BackgroundSolve(self._solve_ahead, (x_target, plan), j + lead)

    def lead(self) -> int:
        """Samples ahead the next background solve is for: ``background_lead``; in real
        time with ``adaptive_lead``, once solves have ended, ``lead_margin`` x the
        median wall time of the last 5, in samples (a solve launched after the command of
        sample k for sample k + L has L x Ts), between 1 and N / 2. A lead longer than
        the solves need costs: in a ROS-free multistage_1 loop with real-time fallbacks
        and every solve waited for, 90 samples flew 256.58 kN with lead 2, 226.68 with
        lead 4 (lock-step, IPOPT re-solving the failed steps: 261.19).
        """
        o = self.options
        recent = self.background_stats['solve_s'][-5:]
        if not (self.realtime and o.adaptive_lead and recent):
            return o.background_lead
        need = math.ceil(o.lead_margin * float(np.median(recent)) / self.desc.Ts)
        return int(min(max(need, 1), max(self.N // 2, 1)))

    def _solve_ahead(self, x_target: np.ndarray, plan: _Iterate):
        """(In the background thread.) The reference controller's step at the
        predicted state, warm-started from the plan (converted to the collocation NLP
        here; the reference shifts it once more itself), and its solution made
        shooting-consistent there by ``polish_iter`` SQP iterations (in the thread's own
        workspace); only this thread touches the reference controller while a job runs."""
        ref = self.reference
        ref._w, ref._plan = self._to_w(plan), None
        r = ref.step(x_target)
        w = None if ref._w is None else ref._w.copy()
        solved = None
        if (r.success or r.infeasible) and w is not None and np.isfinite(w).all():
            solved = self._from_w(w, None)
            if self.options.polish_iter:
                if self._bg_ws is None:
                    self._bg_ws = self._workspace()
                solved = self._polished(solved, x_target, self._bg_ws)
        return r, solved

    def _merge(self, job: '_BackgroundSolve', it: _Iterate, j: int,
               iterations: int | None = None) -> _Iterate | None:
        r, new = self._job_result(job)
        stats = self.background_stats
        self.advanced_step_status = r.status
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
            return None
        for _ in range(late):
            new = self._advance(new)[0]
        # Polished in the thread at the state it was solved for (predicted lead samples
        # ago); merge_iter SQP iterations take it to the newest prediction of this
        # sample's state.
        x_pred = it.X[0].copy()
        new = self._polished(new, x_pred, iterations=self.options.merge_iter
                             if iterations is None else iterations)
        if not self._assemble(new, self._evaluate(new)):
            # The caller linearises the plan it keeps instead.
            stats['discarded'] += 1
            return None
        stats['merged'] += 1
        return new

    def _advance(self, old: _Iterate) -> tuple[_Iterate, np.ndarray]:
        """The iterate shifted one sample, its new last samples simulated from the
        shifted last states; and the evaluation at it (a shared buffer: use it before
        the next evaluation)."""
        it = self._shifted(old)
        return it, self._complete_shift(it)

    def _complete_shift(self, it: _Iterate) -> np.ndarray:
        """Simulate a shifted iterate's new last samples from its shifted last states;
        returns the evaluation at it (a shared buffer). (Leaves feed no edge, so the
        evaluation stays valid once they are set.)"""
        out = self._evaluate(it)
        it.X[self.leaf] = out[self.leaf[1:], 0:3]
        return out

    def _shifted(self, old: _Iterate) -> _Iterate:
        dst, src, wt = self._shift
        X = np.zeros_like(old.X)
        np.add.at(X, dst, wt[:, None] * old.X[src])
        U = np.zeros_like(old.U)
        np.add.at(U, dst, wt * old.U[self._shift_u_src])
        LAM = np.zeros_like(old.LAM)
        np.add.at(LAM, dst, wt * old.LAM[src])
        # Edge multipliers live on the kid nodes.
        pin = np.zeros((self.Nn, 3))
        pin[1:] = old.PI
        PIn = np.zeros_like(pin)
        np.add.at(PIn, dst, wt[:, None] * pin[src])
        LAM[0] = 0.0
        return _Iterate(X, U, PIn[1:], LAM)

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
            # The background plan solved for this sample's predicted state (shifted on
            # if late) is the feedback's starting point, linearised there.
            # A late plan (real time), shifted on, is polished by merge_iter iterations
            # to this sample's prediction first.
            job = self._due_background()
            merged = None if job is None else self._merge(
                job, it, self._k, iterations=0 if job.target == self._k else None)
            if merged is not None:
                it = merged
            elif not self._guess_linearised or job is not None:
                if not self._guess_linearised:
                    self._complete_shift(it)
                    self._guess, self._guess_linearised = it.copy(), True
                if not self._assemble(it, self._evaluate(it)):
                    return self._ipopt_step(x0, t_start, 'not_finite')
        t_eval = t_qp = 0.0
        status_qp, qp_iters, n_iter, converged = 0, 0, 0, False
        limit = o.max_iter
        while True:
            while n_iter < limit:
                n_iter += 1
                if n_iter > 1:
                    t1 = time.perf_counter()
                    linearised = self._assemble(it, self._evaluate(it))
                    t_eval += time.perf_counter() - t1
                    if not linearised:
                        status_qp = NOT_FINITE
                        break
                t1 = time.perf_counter()
                status_qp, k = self._solve_qp(it, x0)
                t_qp += time.perf_counter() - t1
                qp_iters += k
                if status_qp not in (0, 1):
                    break
                step = self._apply_step(it)
                if not np.isfinite(step):
                    break
                if step < o.tol_step:
                    converged = True
                    break
            t1 = time.perf_counter()
            ok = status_qp in (0, 1) and it.finite()
            defect = viol = math.inf
            h = roll = None
            if ok:
                chk = self._evaluate(it, full=False)
                defect = float(np.max(np.abs(chk[:, 0:3] - it.X[1:])))
                # The height check on the plan as it would fly (simulated), not on its
                # states: a defect of 0.005 rad per sample is 2 m of height at L = 400 m.
                h, roll = self._rollout(it, x0)
                viol = float(self.desc.h_min - h.min()) if np.isfinite(h).all() else math.inf
                ok = defect <= o.tol_dynamics and viol <= o.tol_height
            t_eval += time.perf_counter() - t1
            # Outside the tolerances but still moving: the linearisation was off, so up
            # to rescue_iter more SQP iterations (a converged miss is the QP's answer).
            # In real time only while the step has used less than rescue_budget of Ts.
            late = (self.realtime and
                    time.perf_counter() - t_start > o.rescue_budget * self.desc.Ts)
            if (ok or converged or n_iter != limit or limit > o.max_iter or late
                    or not o.rescue_iter or status_qp not in (0, 1) or not it.finite()):
                break
            limit += o.rescue_iter
        self.timing = {'eval_s': t_eval, 'qp_s': t_qp, 'qp_iterations': qp_iters,
                       'sqp_iterations': n_iter, 'defect': defect, 'height_violation_m': viol}
        if not ok:
            if status_qp == NOT_FINITE:
                reason = 'not_finite'
            elif status_qp not in (0, 1):
                reason = f"qp:{HPIPM_STATUS.get(status_qp, status_qp)}"
            else:
                reason = f"defect={defect:.1e},violation={viol:.2f}m"
            if self.realtime:
                return self._realtime_fallback(it, x0, h, roll, status_qp, t_start, reason)
            return self._ipopt_step(x0, t_start, reason)
        self._it = it
        u = float(np.clip(it.U[0] * self.u_max, -self.u_first_max, self.u_first_max))
        elapsed = time.perf_counter() - t_start
        return StepResult(u=u, status='fast_converged' if converged else 'fast_max_iter',
                          success=True, infeasible=False, fallback=False, iterations=n_iter,
                          solve_time_s=elapsed, predicted_min_height_m=float(h.min()),
                          predicted_avg_thrust_kN=-float(chk[:, 3].sum()) * THRUST_SCALE / 1e3)

    def _realtime_fallback(self, it: _Iterate, x0: np.ndarray, h: np.ndarray | None,
                           roll: np.ndarray | None, status_qp: int, t_start: float,
                           reason: str) -> StepResult:
        """In real time a step outside the tolerances is not re-solved by IPOPT (that
        takes many samples): of the iterate (when the QP solved and it is finite) and the
        prepared (shifted) plan, the iterate is flown unless the plan's inputs, simulated
        from the measured state, keep the kite more than ``tol_height`` higher (on a
        loaded machine an iterate predicting -270 m was flown for 271 steps); the step
        is reported infeasible when the plan flown misses h_min by more than
        ``tol_height`` (or the QP failed). The background solve goes on."""
        usable = status_qp in (0, 1) and it.finite()
        h_it, roll_it = (h, roll) if usable else (None, None)
        if usable and h_it is None:
            h_it, roll_it = self._rollout(it, x0)
        h_guess, roll_guess = self._rollout(self._guess, x0)
        low_it = float(h_it.min()) if h_it is not None and np.isfinite(h_it).all() else -math.inf
        low_guess = float(h_guess.min()) if np.isfinite(h_guess).all() else -math.inf
        if usable and low_guess <= low_it + self.options.tol_height:
            kept, h, roll, plan = it, h_it, roll_it, 'iterate'
        else:
            kept, h, roll, plan = self._guess, h_guess, roll_guess, 'shifted_plan'
        u = float(kept.U[0])
        # The plan kept is re-anchored at the measurement: its states become its inputs
        # simulated from x0, so the next prediction is of the input flown, and a run of
        # fallbacks does not drift away from the kite (in a real-time run the root of
        # such a plan was 0.19 rad off after a few samples).
        self._it = self._anchored(kept, x0, roll)
        u = float(np.clip(u * self.u_max if math.isfinite(u) else 0.0,
                          -self.u_first_max, self.u_first_max))
        viol = self.desc.h_min - float(h.min()) if np.isfinite(h).all() else math.inf
        infeasible = not usable or viol > self.options.tol_height
        return StepResult(u=u, status=f'realtime_fallback({reason}):{plan}', success=usable,
                          infeasible=infeasible, fallback=True,
                          iterations=self.timing.get('sqp_iterations', 0),
                          solve_time_s=time.perf_counter() - t_start,
                          predicted_min_height_m=float(h.min()) if np.isfinite(h).all()
                          else math.nan, predicted_avg_thrust_kN=math.nan)

    # ------------------------------------------------------------------ IPOPT path
    def _build_maps(self) -> None:
        """Index maps between the tree iterate and the collocation NLP."""
        lay = self.reference.nlp.layout
        d, n_el = self.desc.degree, self.desc.elements
        rows_h = lay.g_height.reshape(len(lay.x), self.N)
        self._rows_h = rows_h
        self._rows_cont = rows_h[:, :, None] - 3 + np.arange(3)   # x_end - x_{k+1} rows
        _, _, tau = collocation_coefficients(d, self.desc.scheme)
        # Collocation-point guess: RK4 from the sample state over the point's time.
        x = ca.SX.sym('x', 3)
        us = ca.SX.sym('us')
        p = ca.SX.sym('p', 3)
        h_el = self.desc.Ts / n_el
        sub = self.options.substeps
        pts, ends = _collocation_guesses(self.desc.model.ode, x, self.u_max * us, p, h_el, tau,
                                         n_el, sub, sub)
        self._f_colloc = ca.Function('colloc_guess', [x, us, p], [ca.horzcat(*pts, *ends)]).map(
            self.N * len(lay.x))

    def _to_w(self, it: _Iterate) -> np.ndarray:
        nlp = self.reference.nlp
        lay = nlp.layout
        w = np.zeros(nlp.lbw.size)
        S, N = len(lay.x), self.N
        P = self.paths
        for s in range(S):
            w[lay.x[s]] = it.X[P[s]]
        uval = np.zeros(nlp.lbw.size)
        for s in range(S):
            uval[lay.u[s]] = it.U[P[s, :N]] * self.u_max
        w[lay.u_index] = uval[lay.u_index]
        xk = np.concatenate([it.X[P[s, :N]] for s in range(S)])
        uk = np.concatenate([it.U[P[s, :N]] for s in range(S)])
        pk = np.concatenate([np.array([self.desc.tree.parameters(s, k) for k in range(N)])
                             for s in range(S)])
        d, n_el = self.desc.degree, self.desc.elements
        m = n_el * d + n_el - 1
        pts = np.asarray(self._f_colloc(xk.T, uk[None, :], pk.T))   # 3 x (S N m)
        pts = pts.reshape(3, S * N, m).transpose(1, 2, 0)
        for s in range(S):
            blk = pts[s * N:(s + 1) * N]
            w[lay.xc[s].reshape(N, n_el * d, 3)] = blk[:, :n_el * d]
            if lay.xe[s].size:
                w[lay.xe[s]] = blk[:, n_el * d:].reshape(lay.xe[s].shape)
        return np.clip(w, nlp.lbw, nlp.ubw)   # a soft NLP's height slacks start at 0

    def _from_w(self, w: np.ndarray, lam_g: np.ndarray | None) -> _Iterate:
        xs, us = trajectories(self.reference.nlp, w)
        S, N = xs.shape[0], self.N
        X = np.zeros((self.Nn, 3))
        U = np.zeros(self.Nn)
        PIn = np.zeros((self.Nn, 3))
        LAM = np.zeros(self.Nn)
        P = self.paths
        for s in range(S):
            X[P[s]] = xs[s]
            U[P[s, :N]] = us[s] / self.u_max
        # Multipliers of shared nodes add up over the scenarios through them.
        for s in range(S if lam_g is not None else 0):
            np.add.at(PIn, P[s, 1:], lam_g[self._rows_cont[s]])
            np.add.at(LAM, P[s, 1:], -lam_g[self._rows_h[s]] * H_SCALE)
        return _Iterate(X, U, PIn[1:], LAM)

    def _polished(self, it: _Iterate, x0: np.ndarray, ws: '_Workspace | None' = None,
                  iterations: int | None = None) -> _Iterate:
        """``it`` after :meth:`_polish`, or ``it`` itself where the polish fails."""
        polished = self._polish(it, x0, ws, iterations)
        return it if polished is None else polished

    def _polish(self, it: _Iterate, x0: np.ndarray, ws: '_Workspace | None' = None,
                iterations: int | None = None) -> _Iterate | None:
        """SQP iterations (``polish_iter`` unless given) at fixed x0 from an IPOPT
        solution (shooting-consistent point)."""
        cand = it.copy()
        n = self.options.polish_iter if iterations is None else iterations
        for _ in range(n):
            if not self._assemble(cand, self._evaluate(cand, ws=ws), ws):
                return None
            status, _ = self._solve_qp(cand, x0, ws)
            if status not in (0, 1):
                return None
            step = self._apply_step(cand, ws=ws)
            if not cand.finite():
                return None
            if step < self.options.tol_step:
                break
        return cand

    def _cold_step(self, x0: np.ndarray, t_start: float) -> StepResult:
        """The first step: the reference EconomicNMPC's own cold start, then polishing."""
        r = self.reference.step(x0)
        w = self.reference._w
        self._guess = None
        if w is not None and np.isfinite(w).all():
            self._ensure_maps()
            it = self._from_w(w, None)
            self._it = self._polished(it, x0)
        return dataclasses.replace(r, status=f'cold_start:{r.status}',
                                   solve_time_s=time.perf_counter() - t_start)

    def _ensure_maps(self) -> None:
        if self._rows_h is None:
            self._build_maps()

    def _ipopt_step(self, x0: np.ndarray, t_start: float, reason: str) -> StepResult:
        """The step the design itself takes (the reference controller's IPOPT solve, with
        its soft height constraint and retries), started from the prepared guess; a
        running background solve is waited for first (the reference is its until then)
        and dropped when this solve's plan is flown."""
        if self._job is not None:
            self._job.wait()
        self._ensure_maps()
        nlp = self.reference.nlp
        w0 = self._to_w(self._guess)
        for xi in nlp.layout.x:
            w0[xi[0]] = x0
        r = self.reference.step(x0, guess=w0)
        w = self.reference._w
        flown = (r.success or r.infeasible) and w is not None and np.isfinite(w).all()
        if flown:
            it = self._from_w(w, None)
            self._it = self._polished(it, x0)
            u = r.u
            # The background plan still queued was started from the plan this solve
            # replaced, and may turn the other way: merged a sample later, it flipped the
            # turn after each re-solve (multistage_1_fast on E0 = 7, c_tilde = 0.04,
            # lock-step: u = -5.57, 7.07, -7.07, 7.07 in a dive, down to 73.49 m). The
            # next preparation starts a new one from this plan.
            self._discard_background()
        else:
            # Shifted plan: the prepared guess holds the previous plan moved one sample.
            u = float(np.clip(self._guess.U[0] * self.u_max, -self.u_first_max,
                              self.u_first_max))
            self._it = self._guess
        return dataclasses.replace(r, u=u, status=f'ipopt_fallback({reason}):{r.status}',
                                   fallback=True, solve_time_s=time.perf_counter() - t_start)

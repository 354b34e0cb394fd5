"""Direct collocation of the kite OCP over a scenario tree (SPEC section 2).

The problem is first described as data (:class:`OCPDescription`), then turned into a
CasADi NLP (:func:`build_collocation_nlp`) with a layout that maps the decision
vector back to trajectories. One transcription serves the nominal NMPC (a tree with
one scenario), the multi-stage NMPC and the periodic OCP.

Per sample: ``elements`` finite elements, each with ``degree`` Radau (or Legendre)
collocation points; the input is constant over the sample. Objective: maximise the
weighted mean over scenarios of the average thrust over the horizon, thrust taken at
the start of each sample with that sample's input (``cost_sample='start'``) or at its
end (``'end'``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np

from kite_control.ocp.tree import ScenarioTree
from kite_plant.model import KiteModel
from kite_plant.params import DEFAULTS, TS_DEFAULT

THRUST_SCALE = 1e5  # objective scaling [N]


@dataclass(frozen=True)
class OCPDescription:
    """Everything that defines the kite OCP, independent of the solver.

    ``Ts`` [s] sample time, ``tree`` the scenario tree (horizon ``tree.N``),
    ``degree``/``elements`` of the collocation, ``h_min`` [m], ``u_max`` input bound,
    ``periodic``: x(N) = x(0) with x(0) free (periodic OCP) instead of x(0) fixed;
    ``nominal_p``: the design's nominal ``[E0, c_tilde, v0]`` (seeds a tree's cold start);
    ``soft_height_weight`` > 0 makes the height constraint soft (L1 penalty per metre of
    violation and predicted sample, in units of the scaled objective: 1 = 100 kN of
    average thrust). ``parametric_tree``: the branches' ``[E0, c_tilde, v0]`` are NLP
    parameters after the initial state (``p = [x0, branch_values.ravel()]``), so an
    adaptive tree changes them between solves; else they are constants.
    """

    model: KiteModel
    tree: ScenarioTree
    Ts: float = TS_DEFAULT
    degree: int = 3
    elements: int = 1
    scheme: Literal['radau', 'legendre'] = 'radau'
    h_min: float = DEFAULTS.h_min
    u_max: float = 10.0
    cost_sample: Literal['start', 'end'] = 'start'
    periodic: bool = False
    nominal_p: tuple[float, float, float] | None = None
    soft_height_weight: float = 0.0
    min_glide_ratio: float | None = None
    parametric_tree: bool = False

    @property
    def N(self) -> int:
        return self.tree.N

    def input_bound(self) -> float:
        """Largest |u| of every input of every scenario: ``u_max``, and with
        ``min_glide_ratio`` the smallest ``sqrt((E0 - min_glide_ratio) / c_tilde)`` of the
        tree's scenarios: ``E = E0 - c_tilde u^2`` stays at or above it in every scenario
        (the model has the kite fly backwards, climbing, where E < 0). One bound for all
        inputs, not only those of the scenarios that need it: in the closed loop each
        later input of a scenario is some step's first input, which is common to all
        scenarios and so held to the smallest bound. (With the bound on that corner's
        inputs alone, multistage_2 on E0 = 7, c_tilde = 0.005 dived with its first input
        at the bound and went down to 98.97 m.)"""
        tree = self.tree
        bound = float(self.u_max)
        if self.min_glide_ratio is not None:
            for s in range(tree.n_scenarios):
                for k in range(tree.N):
                    E0, c = float(tree.parameters(s, k)[0]), float(tree.parameters(s, k)[1])
                    if c > 0.0:
                        room = max(E0 - self.min_glide_ratio, 0.0)
                        bound = min(bound, math.sqrt(room / c))
        return bound

    def nominal_parameters(self) -> np.ndarray:
        """The design's nominal ``[E0, c_tilde, v0]`` (the mean of the branches if unset)."""
        if self.nominal_p is not None:
            return np.asarray(self.nominal_p, dtype=float)
        return self.tree.branch_values.mean(axis=0)


@dataclass
class NLPLayout:
    """Index maps into the decision vector ``w``.

    ``x[s]``: (N+1, 3) indices of the sample states of scenario s;
    ``xc[s]``: (N, elements, degree, 3) indices of the collocation states;
    ``u[s]``: (N,) index of the input scenario s applies at each stage;
    ``u_nodes``: the distinct input nodes in ``w`` order.
    """

    n_w: int
    x: list[np.ndarray] = field(default_factory=list)
    xc: list[np.ndarray] = field(default_factory=list)
    xe: list[np.ndarray] = field(default_factory=list)
    u: list[np.ndarray] = field(default_factory=list)
    u_nodes: list[tuple] = field(default_factory=list)
    u_index: np.ndarray | None = None
    g_height: np.ndarray | None = None  # indices of the height constraints in g


@dataclass
class CollocationNLP:
    """The NLP ``min f(w, p) s.t. lbg <= g(w, p) <= ubg, lbw <= w <= ubw``.

    ``p`` is the initial state (3 values; unused when periodic).
    """

    nlp: dict
    lbw: np.ndarray
    ubw: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    layout: NLPLayout
    description: OCPDescription
    avg_thrust: ca.Function  # w -> weighted average thrust [N] (the tree's own values)
    heights: ca.Function     # w -> heights at samples 0..N of every scenario (S, N+1)
    #: (w, branch values raveled) -> weighted average thrust [N]; parametric trees only
    avg_thrust_p: ca.Function | None = None


def collocation_coefficients(degree: int,
                             scheme: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (C, D, tau): derivative matrix C[j, r], end weights D[j], points tau.

    tau[0] = 0 is the element start; tau[1..d] the collocation points on (0, 1].
    """
    tau = np.append(0.0, ca.collocation_points(degree, scheme))
    C = np.zeros((degree + 1, degree + 1))
    D = np.zeros(degree + 1)
    for j in range(degree + 1):
        p = np.poly1d([1.0])
        for r in range(degree + 1):
            if r != j:
                p *= np.poly1d([1.0, -tau[r]]) / (tau[j] - tau[r])
        D[j] = p(1.0)
        dp = np.polyder(p)
        for r in range(degree + 1):
            C[j, r] = dp(tau[r])
    return C, D, tau


def build_collocation_nlp(desc: OCPDescription) -> CollocationNLP:
    """Transcribe ``desc`` into a CasADi SX NLP with its bounds and layout."""
    model, tree = desc.model, desc.tree
    N, d, n_el = desc.N, desc.degree, desc.elements
    S = tree.n_scenarios
    h_el = desc.Ts / n_el
    C, D, _ = collocation_coefficients(d, desc.scheme)

    w_syms: list[ca.SX] = []
    lbw: list[float] = []
    ubw: list[float] = []
    count = 0

    def new_var(name: str, n: int, lb, ub) -> tuple[ca.SX, np.ndarray]:
        nonlocal count
        v = ca.SX.sym(name, n)
        w_syms.append(v)
        lbw.extend(np.broadcast_to(lb, (n,)).tolist())
        ubw.extend(np.broadcast_to(ub, (n,)).tolist())
        idx = np.arange(count, count + n)
        count += n
        return v, idx

    x_lb = np.array([0.0, -np.pi / 2, -np.inf])
    x_ub = np.array([np.pi / 2, np.pi / 2, np.inf])
    p_x0 = ca.SX.sym('x0', 3)
    p_branch = (ca.SX.sym('branches', tree.branch_values.size) if desc.parametric_tree
                else None)

    layout = NLPLayout(n_w=0)
    # Inputs first: one variable per node of the tree.
    nodes = tree.input_nodes()
    layout.u_nodes = nodes
    u_vars: dict[tuple, ca.SX] = {}
    u_idx: dict[tuple, int] = {}
    u_bound = desc.input_bound()
    for key in nodes:
        v, idx = new_var('u', 1, -u_bound, u_bound)
        u_vars[key] = v
        u_idx[key] = int(idx[0])
    layout.u_index = np.array([u_idx[k] for k in nodes])

    g: list[ca.SX] = []
    lbg: list[float] = []
    ubg: list[float] = []
    g_count = 0
    height_rows: list[int] = []
    thrust_terms: list[ca.SX] = []
    height_terms: list[ca.SX] = []
    height_exprs: list[ca.SX] = []

    def add_g(expr: ca.SX, lb, ub) -> np.ndarray:
        nonlocal g_count
        n = expr.numel()
        g.append(expr)
        lbg.extend(np.broadcast_to(lb, (n,)).tolist())
        ubg.extend(np.broadcast_to(ub, (n,)).tolist())
        rows = np.arange(g_count, g_count + n)
        g_count += n
        return rows

    for s in range(S):
        X = []
        xi = np.zeros((N + 1, 3), dtype=int)
        xci = np.zeros((N, n_el, d, 3), dtype=int)
        xei = np.zeros((N, max(n_el - 1, 0), 3), dtype=int)
        ui = np.zeros(N, dtype=int)
        x0_var, idx = new_var(f'x{s}_0', 3, x_lb, x_ub)
        xi[0] = idx
        X.append(x0_var)
        if not desc.periodic:
            add_g(x0_var - p_x0, 0.0, 0.0)
        scen_thrust = []
        scen_height = [model.height(x0_var)]
        for k in range(N):
            key = tree.input_node(s, k)
            u_k = u_vars[key]
            ui[k] = u_idx[key]
            if p_branch is None:
                p_k = ca.DM(tree.parameters(s, k))
            else:
                b = tree.branch_index(s, k)
                p_k = p_branch[3 * b:3 * b + 3]
            x_start = X[k]
            for e in range(n_el):
                xc_vars = []
                for j in range(d):
                    v, idx = new_var(f'xc{s}_{k}_{e}_{j}', 3, x_lb, x_ub)
                    xci[k, e, j] = idx
                    xc_vars.append(v)
                pts = [x_start] + xc_vars
                for j in range(1, d + 1):
                    xp = sum(C[r, j] * pts[r] for r in range(d + 1))
                    f_j = model.ode(pts[j], u_k, p_k)
                    add_g(h_el * f_j - xp, 0.0, 0.0)
                x_end = sum(D[r] * pts[r] for r in range(d + 1))
                if e < n_el - 1:
                    v, idx = new_var(f'xe{s}_{k}_{e}', 3, x_lb, x_ub)
                    xei[k, e] = idx
                    add_g(x_end - v, 0.0, 0.0)
                    x_start = v
            if k < N - 1 or not desc.periodic:
                v, idx = new_var(f'x{s}_{k + 1}', 3, x_lb, x_ub)
                xi[k + 1] = idx
                add_g(x_end - v, 0.0, 0.0)
                X.append(v)
            else:
                # Periodic: x(N) = x(0), the sample state N is x(0) itself.
                xi[N] = xi[0]
                add_g(x_end - X[0], 0.0, 0.0)
                X.append(X[0])
            # Stage cost.
            x_cost = X[k] if desc.cost_sample == 'start' else X[k + 1]
            scen_thrust.append(model.thrust(x_cost, u_k, p_k))
            scen_height.append(model.height(X[k + 1]))
            # Height constraint on the predicted states (samples 1..N); in the periodic
            # problem every sample of the orbit is predicted (samples 1..N include 0).
            rows = add_g(model.height(X[k + 1]), desc.h_min, np.inf)
            height_rows.extend(rows.tolist())
            height_exprs.append(model.height(X[k + 1]))
        thrust_terms.append(ca.sum1(ca.vertcat(*scen_thrust)) / N)
        height_terms.append(ca.horzcat(*scen_height))
        layout.x.append(xi)
        layout.xc.append(xci)
        layout.xe.append(xei)
        layout.u.append(ui)

    avg = sum(float(tree.weights[s]) * thrust_terms[s] for s in range(S))
    layout.n_w = count
    layout.g_height = np.array(height_rows, dtype=int)
    f = -avg / THRUST_SCALE
    if desc.soft_height_weight > 0:
        # Soft height constraint: h + slack >= h_min, slack >= 0, L1 penalty. The slacks
        # come after every other variable, so the layout of the hard problem still holds.
        slack, _ = new_var('height_slack', len(height_rows), 0.0, np.inf)
        g_all = ca.vertcat(*g)
        h_rows = ca.vertcat(*height_exprs)
        g_all[layout.g_height.tolist()] = h_rows + slack
        f = f + desc.soft_height_weight * ca.sum1(slack)
        g = [g_all]
    w = ca.vertcat(*w_syms)
    p = p_x0 if p_branch is None else ca.vertcat(p_x0, p_branch)
    nlp = {'x': w, 'p': p, 'f': f, 'g': ca.vertcat(*g)}
    avg_p = None
    if p_branch is None:
        avg_thrust = ca.Function('avg_thrust', [w], [avg])
    else:
        avg_p = ca.Function('avg_thrust_p', [w, p_branch], [avg])
        avg_thrust = ca.Function('avg_thrust', [w],
                                 [avg_p(w, ca.DM(tree.branch_values.ravel()))])
    return CollocationNLP(
        nlp=nlp, lbw=np.array(lbw), ubw=np.array(ubw), lbg=np.array(lbg), ubg=np.array(ubg),
        layout=layout, description=desc, avg_thrust=avg_thrust,
        heights=ca.Function('heights', [w], [ca.vertcat(*height_terms)]),
        avg_thrust_p=avg_p,
    )


def trajectories(nlp: CollocationNLP, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample states (S, N+1, 3) and inputs (S, N) of a solution vector."""
    w = np.asarray(w).ravel()
    xs = np.stack([w[xi] for xi in nlp.layout.x])
    us = np.stack([w[ui] for ui in nlp.layout.u])
    return xs, us


def shift_solution(nlp: CollocationNLP, w: np.ndarray, shared: str = 'mean',
                   margin_m: float = 0.5) -> np.ndarray:
    """Shift a solution one sample ahead (the warm start of the next NMPC step).

    Every trajectory moves one sample earlier and its last sample is repeated. An input
    that becomes shared by several scenarios (in a tree with robust horizon 1, the new
    first input) takes, with ``shared='urgent'``, the shifted input of the scenario whose
    height constraint is predicted to become active first (within ``margin_m`` of h_min;
    its next input is the one the safety of the whole tree hangs on), and the weighted
    mean of the shifted inputs when no constraint is near; ``shared='mean'`` always
    takes the weighted mean.
    """
    if shared not in ('urgent', 'mean'):
        raise ValueError(f"shared must be 'urgent' or 'mean', got {shared!r}")
    w = np.asarray(w, dtype=float).ravel()
    out = w.copy()
    lay = nlp.layout
    desc = nlp.description
    N = desc.N
    shift = np.r_[np.arange(1, N), N - 1]
    shift_x = np.r_[np.arange(1, N + 1), N]
    for s in range(len(lay.x)):
        out[lay.x[s]] = w[lay.x[s][shift_x]]
        out[lay.xc[s]] = w[lay.xc[s][shift]]
        if lay.xe[s].size:
            out[lay.xe[s]] = w[lay.xe[s][shift]]
    # Inputs: per scenario shifted values, averaged onto shared nodes.
    weights = desc.tree.weights
    acc = np.zeros(w.size)
    wsum = np.zeros(w.size)
    for s in range(len(lay.u)):
        shifted = w[lay.u[s][shift]]
        np.add.at(acc, lay.u[s], weights[s] * shifted)
        np.add.at(wsum, lay.u[s], weights[s])
    mask = wsum > 0
    out[mask] = acc[mask] / wsum[mask]
    if shared == 'urgent' and len(lay.u) > 1:
        heights = np.asarray(nlp.heights(w))[:, 2:]   # samples 2..N: 1..N-1 after the shift
        near = heights <= desc.h_min + margin_m
        first = np.where(near.any(axis=1), near.argmax(axis=1), N)
        s = int(np.argmin(first))
        if first[s] < N:
            # Every node the urgent scenario shares takes its own shifted input.
            nodes = lay.u[s]
            out[nodes] = w[nodes[shift]]
    return out

"""The shooting maps of the fast path: generated, compiled and evaluated over the tree.

:func:`build_shooting_functions` writes one sample of the design's OCP as CasADi
functions mapped over the tree's edges (the end state by RK4 or by the design's
collocation, its Jacobians, the stage cost, its gradient and the Lagrangian Hessian) and
over its scenarios (the plan's rollout). :class:`Evaluator` holds one thread's compiled
copies of them with their buffers, and what is computed from them alone: the
evaluation at an iterate, the rollout of a plan, the completion of a shifted plan and
the anchoring of a plan at a measured state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from kite_control.ocp.transcription import THRUST_SCALE, OCPDescription, collocation_coefficients
from kite_control.solvers.fast.codegen import CompiledFunction
from kite_control.solvers.fast.options import FastNMPCOptions
from kite_control.solvers.fast.treemaps import Iterate, TreeMaps

# The QP's floor under theta [rad] (20 m of height at L = 400 m): the NLP's is 0, where
# the model's 1 / sin(theta) makes a linearisation worthless (at a real-time plan whose
# pessimistic scenario went down to theta = 2e-15 the QP's dynamics offsets reached 1e12).
THETA_FLOOR = 0.05
# The state box of the QP and of anchoring: theta <= pi/2 (overhead), |phi| <= pi/2.
THETA_MAX = PHI_MAX = math.pi / 2
# Columns of an edge evaluation (one row per edge): the input row holds x (0:3), the
# scaled u (3), p (4:7), the weight (7) and the multipliers pi (8:11).
EDGE_INPUTS = 11


def rk4(ode, x, u, p, h: float, steps: int):
    """``steps`` explicit RK4 steps of ``ode`` over ``h`` seconds (symbolic or numeric)."""
    dt = h / steps
    for _ in range(steps):
        k1 = ode(x, u, p)
        k2 = ode(x + dt / 2 * k1, u, p)
        k3 = ode(x + dt / 2 * k2, u, p)
        k4 = ode(x + dt * k3, u, p)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def collocation_guesses(ode, x, u, p, h_el: float, tau, n_el: int, point_steps: int,
                        element_steps: int):
    """RK4 values at the collocation points (``point_steps`` steps from each element's
    start) and at the inner element ends (``element_steps`` steps per element)."""
    pts, ends, xs = [], [], x
    for e in range(n_el):
        for j in range(1, len(tau)):
            pts.append(rk4(ode, xs, u, p, h_el * tau[j], point_steps))
        xs = rk4(ode, xs, u, p, h_el, element_steps)
        if e < n_el - 1:
            ends.append(xs)
    return pts, ends


@dataclass(frozen=True)
class ShootingFunctions:
    """The generated functions: ``edge`` (all derivatives, ``n_full`` values per edge:
    F 0:3, A 3:12, B 12:15, c 15, grad c 16:20, H 20:36, column-major), ``check`` (F and
    c only) over the E edges, ``rollout`` (every scenario simulated from its root)."""

    edge: ca.Function
    check: ca.Function
    rollout: ca.Function
    n_full: int


def build_shooting_functions(desc: OCPDescription, options: FastNMPCOptions,
                             maps: TreeMaps) -> ShootingFunctions:
    """The shooting map of one sample (``options.integrator``) with its derivatives, mapped
    over ``maps``' edges and scenarios."""
    model = desc.model
    x = ca.SX.sym('x', 3)
    us = ca.SX.sym('us')
    p = ca.SX.sym('p', 3)
    w = ca.SX.sym('w')
    pi = ca.SX.sym('pi', 3)
    u = desc.u_max * us
    c = -w * model.thrust(x, u, p) / (maps.N * THRUST_SCALE)
    z = ca.vertcat(us, x)
    gc = ca.gradient(c, z)
    if options.integrator == 'collocation':
        F, A, B, H = _collocation_sample(desc, options, x, us, p, pi, c)
    else:
        F = rk4(model.ode, x, u, p, desc.Ts, options.substeps)
        A = ca.jacobian(F, x)
        B = ca.jacobian(F, us)
        H = ca.hessian(c + ca.dot(pi, F), z)[0]
    inp = ca.vertcat(x, us, p, w, pi)
    full = ca.vertcat(F, ca.vec(A), B, c, gc, ca.vec(H))
    edge = ca.Function('kite_edge', [inp], [ca.densify(full)])
    check = ca.Function('kite_edge_value', [inp], [ca.densify(ca.vertcat(F, c))])
    # Every scenario's states simulated from the root with the plan's inputs along
    # its path (the plan's own states may carry shooting defects).
    step = ca.Function('kite_step', [x, us, p], [F])
    return ShootingFunctions(edge=edge.map(maps.E), check=check.map(maps.E),
                             rollout=step.mapaccum('kite_rollout', maps.N).map(
                                 maps.paths.shape[0]),
                             n_full=full.numel())


def _collocation_sample(desc: OCPDescription, options: FastNMPCOptions, x, us, p, pi, c):
    """One sample of the design's collocation as a shooting map: the end state F,
    its Jacobians A (x) and B (scaled u), and the Hessian over z = [us; x] of
    c + pi' F, with the collocation states Z eliminated.

    With residuals G(z, Z) = 0: dZ/dz = -G_Z^-1 G_z; the reduced Hessian is
    T' hess_{z,Z}(c + pi' F + lam' G) T with T = [I; dZ/dz] and lam solving
    F_Z' pi + G_Z' lam = 0. Z itself comes from Newton iterations started at RK4
    values at the collocation times (unrolled, so everything stays one SX function)."""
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
    guess, _ = collocation_guesses(model.ode, x, u, p, h, tau, n_el, 1, options.substeps)
    Z = ca.vertcat(*guess)
    newton = ca.Function('colloc_newton', [Zs, x, us, p], [Zs - ca.solve(GZ, G)])
    for _ in range(options.newton_iter):
        Z = newton(Z, x, us, p)
    out = ca.substitute([F, J[:, 1:4], J[:, 0], H], [Zs], [Z])
    return out[0], out[1], out[2], out[3]


def heights(L: float, X: np.ndarray):
    """(heights h = L sin(theta) cos(phi) [m], their gradients over the states
    (n, 3), and (sin theta, sin phi, cos theta, cos phi)) of the states ``X`` (n, 3)."""
    st, sp = np.sin(X[:, 0]), np.sin(X[:, 1])
    ct_, cp = np.cos(X[:, 0]), np.cos(X[:, 1])
    h = L * st * cp
    dh = np.stack([L * ct_ * cp, -L * st * sp, np.zeros_like(h)], axis=1)
    return h, dh, (st, sp, ct_, cp)


class Evaluator:
    """One thread's compiled shooting functions and their buffers (the compiled library
    is shared between threads; its work arrays and these buffers are not)."""

    def __init__(self, functions: ShootingFunctions, maps: TreeMaps, L: float,
                 compile: bool = True) -> None:  # noqa: A002 - public keyword argument
        E, N, S = maps.E, maps.N, maps.paths.shape[0]
        self.maps, self.L = maps, L
        self.f_edge = CompiledFunction(functions.edge, compile=compile)
        self.f_check = CompiledFunction(functions.check, compile=compile)
        self.f_roll = CompiledFunction(functions.rollout, compile=compile)
        self.compiled = self.f_edge.compiled
        self.edge_in = np.zeros((E, EDGE_INPUTS))
        self.edge_out = np.zeros((E, functions.n_full))
        self.check_out = np.zeros((E, 4))
        self.roll_x0 = np.zeros((S, 3))
        self.roll_u = np.zeros((S * N, 1))
        self.roll_p = maps.edge_p[maps.paths[:, 1:].ravel() - 1].copy()
        self.roll_out = np.zeros((S * N, 3))
        self.edge_in[:, 4:7] = maps.edge_p
        self.edge_in[:, 7] = maps.edge_w

    def evaluate(self, it: Iterate, full: bool = True) -> np.ndarray:
        """The edge functions at ``it``: all derivatives (``full``) or only F and c (a
        shared buffer: use it before the next evaluation)."""
        ein = self.edge_in
        d = self.maps.edge_dad
        ein[:, 0:3] = it.X[d]
        ein[:, 3] = it.U[d]
        if full:
            ein[:, 8:11] = it.PI
            self.f_edge([ein], [self.edge_out])
            return self.edge_out
        self.f_check([ein], [self.check_out])
        return self.check_out

    def rollout(self, it: Iterate, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(heights (S * N,), states (S, N, 3), a copy) of every scenario's samples 1..N
        simulated from ``x0`` with the inputs of ``it`` along its path."""
        paths = self.maps.paths
        self.roll_x0[:] = x0
        self.roll_u[:, 0] = it.U[paths[:, :-1].ravel()]
        self.f_roll([self.roll_x0, self.roll_u, self.roll_p], [self.roll_out])
        return (heights(self.L, self.roll_out)[0],
                self.roll_out.reshape(paths.shape[0], self.maps.N, 3).copy())

    def complete_shift(self, it: Iterate) -> np.ndarray:
        """Simulate a shifted iterate's new last samples from its shifted last states;
        returns the evaluation at it (a shared buffer). (Leaves feed no edge, so the
        evaluation stays valid once they are set.)"""
        out = self.evaluate(it)
        leaf = self.maps.leaf
        it.X[leaf] = out[leaf[1:], 0:3]
        return out

    def advance(self, old: Iterate) -> tuple[Iterate, np.ndarray]:
        """The iterate shifted one sample, its new last samples simulated from the
        shifted last states; and the evaluation at it (a shared buffer: use it before
        the next evaluation)."""
        it = self.maps.shifted(old)
        return it, self.complete_shift(it)

    def anchored(self, it: Iterate, x0: np.ndarray,
                 roll: np.ndarray | None = None) -> Iterate:
        """A copy of ``it`` with its root at ``x0`` and its states replaced by its inputs
        simulated from ``x0`` along every scenario (``roll``, from :meth:`rollout`, when
        already simulated), up to where a scenario's simulation leaves theta in
        [THETA_FLOOR, THETA_MAX], |phi| <= PHI_MAX (a crash: the plan's own states are
        kept from there, a linearisation there being worthless)."""
        if roll is None:
            roll = self.rollout(it, x0)[1]
        with np.errstate(invalid='ignore'):
            inside = ((roll[:, :, 0] >= THETA_FLOOR) & (roll[:, :, 0] <= THETA_MAX)
                      & (np.abs(roll[:, :, 1]) <= PHI_MAX) & np.isfinite(roll).all(axis=2))
        valid = np.logical_and.accumulate(inside, axis=1)
        new = it.copy()
        new.X[0] = x0
        new.X[self.maps.paths[:, 1:][valid]] = roll[valid]
        return new

"""Between the tree iterate and the reference IPOPT controller's collocation NLP.

The reference :class:`~kite_control.solvers.nmpc.EconomicNMPC` solves the design's
collocation NLP (:mod:`kite_control.ocp.transcription`), one copy of every variable per
scenario. :class:`IpoptBridge` writes a tree iterate as that NLP's primal vector (the
collocation states guessed by RK4 from each sample's state) and reads a solution back
onto the tree (with the multipliers, where given, summed over the scenarios through a
shared node).
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np

from kite_control.ocp.transcription import (OCPDescription, collocation_coefficients,
                                            trajectories)
from kite_control.solvers.fast.options import FastNMPCOptions
from kite_control.solvers.fast.qp import H_SCALE
from kite_control.solvers.fast.shooting import collocation_guesses
from kite_control.solvers.fast.treemaps import Iterate, TreeMaps
from kite_control.solvers.nmpc import MAX_SOFT_RETRIES, EconomicNMPC, StepResult


def reference_controller(desc: OCPDescription, options: FastNMPCOptions, fallback: str,
                         realtime: bool, height: dict) -> EconomicNMPC:
    """The IPOPT controller of the cold start, the background solves and the fallback
    steps (``height``: the height-constraint keywords of EconomicNMPC, e.g. the soft
    constraint and retries of the multi-stage designs); in real time with
    ``realtime_ipopt`` on top of the design's IPOPT settings and its soft retries capped
    at ``realtime_retries``."""
    ipopt = options.ipopt
    if realtime and options.realtime_ipopt:
        rt = dict(options.realtime_ipopt)
        ipopt = dataclasses.replace(ipopt, tol=float(rt.pop('tol', ipopt.tol)),
                                    extra={**ipopt.extra, **rt})
    if realtime and options.realtime_retries is not None:
        # In real time IPOPT solves only in the background (and the cold start), and
        # each soft retry is one more full solve that its plan waits for.
        height = {**height, 'retries': min(height.get('retries', MAX_SOFT_RETRIES),
                                           options.realtime_retries)}
    return EconomicNMPC(desc, ipopt, fallback, **height)


class IpoptBridge:
    """Conversions between :class:`Iterate` and the primal vector ``w`` of the
    ``reference`` controller's NLP. Its maps are built at first use (:meth:`ensure`)."""

    def __init__(self, desc: OCPDescription, maps: TreeMaps, reference: EconomicNMPC,
                 substeps: int) -> None:
        self.desc, self.maps, self.reference = desc, maps, reference
        self.nlp = reference.nlp
        self.substeps = substeps
        self.u_max = desc.u_max
        self._rows_h: np.ndarray | None = None
        self._rows_cont: np.ndarray | None = None
        self._f_colloc: ca.Function | None = None

    def ensure(self) -> None:
        """Build the index maps and the collocation guess function, once. (Call it in the
        caller's thread before a background thread may use the bridge.)"""
        if self._rows_h is not None:
            return
        lay = self.nlp.layout
        N, n_el = self.maps.N, self.desc.elements
        rows_h = lay.g_height.reshape(len(lay.x), N)
        self._rows_h = rows_h
        self._rows_cont = rows_h[:, :, None] - 3 + np.arange(3)   # x_end - x_{k+1} rows
        _, _, tau = collocation_coefficients(self.desc.degree, self.desc.scheme)
        # Collocation-point guess: RK4 from the sample state over the point's time.
        x = ca.SX.sym('x', 3)
        us = ca.SX.sym('us')
        p = ca.SX.sym('p', 3)
        h_el = self.desc.Ts / n_el
        sub = self.substeps
        pts, ends = collocation_guesses(self.desc.model.ode, x, self.u_max * us, p, h_el, tau,
                                        n_el, sub, sub)
        self._f_colloc = ca.Function('colloc_guess', [x, us, p], [ca.horzcat(*pts, *ends)]).map(
            N * len(lay.x))

    def to_w(self, it: Iterate) -> np.ndarray:
        """``it`` as the NLP's primal vector, within its bounds (a soft NLP's height
        slacks start at 0)."""
        self.ensure()
        nlp = self.nlp
        lay = nlp.layout
        w = np.zeros(nlp.lbw.size)
        S, N = len(lay.x), self.maps.N
        P = self.maps.paths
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
        return np.clip(w, nlp.lbw, nlp.ubw)

    def from_w(self, w: np.ndarray, lam_g: np.ndarray | None = None) -> Iterate:
        """The NLP's solution ``w`` on the tree; the multipliers from ``lam_g`` (the NLP's
        constraint multipliers), or 0 without them."""
        self.ensure()
        xs, us = trajectories(self.nlp, w)
        maps = self.maps
        S, N = xs.shape[0], maps.N
        X = np.zeros((maps.Nn, 3))
        U = np.zeros(maps.Nn)
        PIn = np.zeros((maps.Nn, 3))
        LAM = np.zeros(maps.Nn)
        P = maps.paths
        for s in range(S):
            X[P[s]] = xs[s]
            U[P[s, :N]] = us[s] / self.u_max
        # Multipliers of shared nodes add up over the scenarios through them.
        for s in range(S if lam_g is not None else 0):
            np.add.at(PIn, P[s, 1:], lam_g[self._rows_cont[s]])
            np.add.at(LAM, P[s, 1:], -lam_g[self._rows_h[s]] * H_SCALE)
        return Iterate(X, U, PIn[1:], LAM)

    def solved_plan(self, r: StepResult) -> Iterate | None:
        """The reference controller's last solution on the tree when its step ``r`` flies
        a solution (succeeded, or infeasible but softened) and it is finite, else None."""
        w = self.reference._w
        if not (r.success or r.infeasible) or w is None or not np.isfinite(w).all():
            return None
        return self.from_w(w)

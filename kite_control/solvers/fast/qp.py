"""The SQP's tree QP: assembled from an evaluation, convexified, solved by HPIPM.

:class:`TreeQP` owns one :class:`~kite_control.solvers.fast.hpipm.TreeOcpQp` (one
thread's) and fills it from an evaluation of the shooting maps at an iterate
(:meth:`TreeQP.assemble`): the dynamics' Jacobians and defects, the Lagrangian Hessian
per node with its eigenvalues clipped from below (the economic objective makes it
indefinite), the height constraint linearised and scaled, and the input and state box.
:meth:`TreeQP.solve` sets the root to the measured state; :meth:`TreeQP.apply_step`
moves the iterate by the solution.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kite_control.solvers.fast.hpipm import HpipmOptions, TreeOcpQp
from kite_control.solvers.fast.shooting import PHI_MAX, THETA_MAX, heights
from kite_control.solvers.fast.treemaps import Iterate, TreeMaps

H_SCALE = 100.0  # height constraint scaling [m]
_BIG = 1e4       # "infinite" upper bound of the scaled height constraint
SLACK_CURVATURE = 1e-4  # quadratic weight of the QP's slacks (regularisation)
# L1 weight per rad and scenario of the QP's theta / phi slacks (the height slack's is
# 1 per metre: a rad of theta is some 300 m). On multistage_1's QP 1e4 took HPIPM to its
# 60-iteration limit (35.6 ms); 1e2 takes 16 iterations, 9.5 ms (8.8 ms with hard bounds).
STATE_SLACK_WEIGHT = 1e2


@dataclass(frozen=True)
class QPSettings:
    """What the QP is built from besides the tree.

    ``hpipm``: the solver's settings. ``convexify`` / ``hessian_floor``: as in
    ``FastNMPCOptions``. ``h_min`` [m] and ``L`` [m]: the height constraint and the
    tether length. ``theta_low`` [rad]: theta's lower bound (0, or THETA_FLOOR in real
    time). ``soft_weight``: L1 weight per metre and scenario of a soft height
    constraint (None: hard). ``soft_states``: the theta / phi bounds are soft.
    """

    hpipm: HpipmOptions
    convexify: str
    hessian_floor: float
    h_min: float
    L: float
    theta_low: float
    soft_weight: float | None
    soft_states: bool


class TreeQP:
    """One thread's tree QP of the SQP (see the module docstring)."""

    def __init__(self, maps: TreeMaps, settings: QPSettings) -> None:
        self.maps, self.settings = maps, settings
        soft = settings.soft_weight is not None
        self.qp = TreeOcpQp(maps.structure, 3, 1, (0, 1), 1, settings.hpipm, soft=soft,
                            soft_states=settings.soft_states)
        self._init_constants()

    def _init_constants(self) -> None:
        """The entries no linearisation changes: the upper height bound and the slacks'
        weights (the input bounds are reset at every assembly)."""
        qp, maps = self.qp, self.maps
        qp.lb[:, 0] = -maps.u_bound
        qp.ub[:, 0] = maps.u_bound
        qp.ug[1:, 0] = _BIG
        # theta and phi bounds: soft in the real-time QP (bounds a kite in flight never
        # touches), so a QP linearised at a stale plan still has a solution.
        sx = slice(0, qp.g_slack)
        qp.zl[1:, sx] = qp.zu[1:, sx] = STATE_SLACK_WEIGHT * maps.node_scenarios[1:, None]
        qp.Zl[1:, sx] = qp.Zu[1:, sx] = SLACK_CURVATURE
        if self.settings.soft_weight is not None:
            # A soft design's height constraint is soft in the QP too, with the NLP's L1
            # weight per metre and scenario through the node, so the QP has a solution
            # where the tree cannot keep h_min. Slack in H_SCALE metres.
            g = qp.g_slack
            qp.zl[1:, g] = qp.zu[1:, g] = (H_SCALE * self.settings.soft_weight
                                           * maps.node_scenarios[1:])
            qp.Zl[1:, g] = qp.Zu[1:, g] = SLACK_CURVATURE

    def assemble(self, it: Iterate, out: np.ndarray) -> bool:
        """Fill the QP (all but the root state bound) from an evaluation ``out`` at ``it``
        (``Evaluator.evaluate``); False, with the QP left as it was, where the point or its
        evaluation is not finite (an iterate far off, e.g. after a wild full SQP step)."""
        if not (it.finite() and np.isfinite(out).all()):
            return False
        qp, maps, o = self.qp, self.maps, self.settings
        Nn, E = maps.Nn, maps.E
        d = maps.edge_dad
        F = out[:, 0:3]
        qp.A_T[:] = out[:, 3:12].reshape(E, 3, 3)
        qp.B_T[:, 0, :] = out[:, 12:15]
        qp.b[:] = F - it.X[1:]
        g = np.zeros((Nn, 4))
        np.add.at(g, d, out[:, 16:20])
        Hn = np.zeros((Nn, 4, 4))
        np.add.at(Hn, d, out[:, 20:36].reshape(E, 4, 4))
        # Height constraint h(x) >= h_min on every node after the root (scaled).
        h, dh, (st, sp, ct_, cp) = heights(o.L, it.X)
        L = o.L
        lam = it.LAM[1:] / H_SCALE
        # Hessian of -lam * h over (theta, phi).
        Hn[1:, 1, 1] += lam * h[1:]
        Hn[1:, 2, 2] += lam * h[1:]
        Hn[1:, 1, 2] += lam * L * ct_[1:] * sp[1:]
        Hn[1:, 2, 1] += lam * L * ct_[1:] * sp[1:]
        # Leaves have no input: keep the u row out of the eigen-decomposition.
        Hn[maps.leaf, 0, 0] = 1.0
        if o.convexify == 'riccati':
            Hc = self._convexify_riccati(Hn, out)
        else:
            ev, V = np.linalg.eigh(Hn)
            if o.convexify == 'abs':
                np.abs(ev, out=ev)
            np.maximum(ev, o.hessian_floor, out=ev)
            Hc = np.einsum('nij,nj,nkj->nik', V, ev, V)
        qp.R[:, 0, 0] = Hc[:, 0, 0]
        qp.S[:, :, 0] = Hc[:, 1:, 0]
        qp.Q[:] = Hc[:, 1:, 1:]
        qp.r[:, 0] = g[:, 0]
        qp.q[:] = g[:, 1:]
        # Bounds: inputs within their node's bound (scaled), theta in [0, THETA_MAX] (in
        # real time [THETA_FLOOR, THETA_MAX], soft), |phi| <= PHI_MAX (soft in real time).
        qp.lb[:, 0] = -maps.u_bound - it.U
        qp.ub[:, 0] = maps.u_bound - it.U
        inner = np.arange(1, Nn)
        off = qp.nu_n[inner]
        qp.lb[inner, off] = o.theta_low - it.X[1:, 0]
        qp.ub[inner, off] = THETA_MAX - it.X[1:, 0]
        qp.lb[inner, off + 1] = -PHI_MAX - it.X[1:, 1]
        qp.ub[inner, off + 1] = PHI_MAX - it.X[1:, 1]
        qp.C_T[1:, :, 0] = dh[1:] / H_SCALE
        qp.lg[1:, 0] = (o.h_min - h[1:]) / H_SCALE
        return True

    def _convexify_riccati(self, Hn: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Modify the Hessian only as far as the backward Riccati recursion needs.

        Backwards over the stages: ``M_n = H_n + sum_kids G' P_kid G`` with
        ``G = [B A]``; the eigenvalues of ``M_n`` are clipped at ``hessian_floor``, the
        change is added to ``H_n``, and ``P_n`` is the Schur complement of the clipped
        ``M_n`` with respect to the input. Where the recursion is already positive
        definite (the reduced Hessian is), the Hessian is kept exact.
        """
        maps = self.maps
        E, N = maps.E, maps.N
        G = np.empty((E, 3, 4))
        G[:, :, 0] = out[:, 12:15]
        G[:, :, 1:] = out[:, 3:12].reshape(E, 3, 3).transpose(0, 2, 1)
        P = np.zeros((maps.Nn, 3, 3))
        Hc = Hn.copy()
        floor = self.settings.hessian_floor
        for k in range(N, -1, -1):
            nodes = maps.stage_nodes[k]
            M = Hn[nodes]
            if k < N:
                kids = maps.stage_nodes[k + 1]
                Gk = G[kids - 1]
                C = np.einsum('nji,njk,nkl->nil', Gk, P[kids], Gk)
                if len(kids) == len(nodes):
                    M = M + C[maps.kid_order[k + 1]]
                else:
                    M = M.copy()
                    np.add.at(M, maps.dad_local[k + 1], C)
            ev, V = np.linalg.eigh(M)
            np.maximum(ev, floor, out=ev)
            Mt = np.einsum('nij,nj,nkj->nik', V, ev, V)
            Hc[nodes] += Mt - M
            if k == N:
                P[nodes] = Mt[:, 1:, 1:]
            else:
                P[nodes] = Mt[:, 1:, 1:] - (Mt[:, 1:, 0:1] * Mt[:, 0:1, 1:]) / Mt[:, 0:1, 0:1]
        return Hc

    def solve(self, it: Iterate, x0: np.ndarray) -> tuple[int, int]:
        """Solve the assembled QP with the root state at ``x0``: ``(status, iterations)``,
        the status one of the ``HPIPM_*`` statuses."""
        qp = self.qp
        qp.lb[0, 1:4] = x0 - it.X[0]
        qp.ub[0, 1:4] = x0 - it.X[0]
        return qp.solve()

    def apply_step(self, it: Iterate, alpha: float = 1.0) -> float:
        """Move ``it`` by ``alpha`` x the last solution (multipliers towards the QP's);
        returns the largest change of a scaled input."""
        qp = self.qp
        du = qp.u_sol[:, 0] * self.maps.inner
        it.X += alpha * qp.x_sol
        it.U += alpha * du
        it.PI += alpha * (qp.pi_sol - it.PI)
        lam = np.r_[0.0, qp.lam_lg[1:, 0] - qp.lam_ug[1:, 0]]
        it.LAM += alpha * (lam - it.LAM)
        return float(np.max(np.abs(du)))

"""Initial guesses of the collocation NLP's decision vector (ROS-free): every state at
the measured one, every scenario from a one-scenario solution, or each scenario simulated
with a constant input."""

from __future__ import annotations

import casadi as ca
import numpy as np

from kite_control.ocp.transcription import CollocationNLP, collocation_coefficients


def constant_guess(nlp: CollocationNLP, x0: np.ndarray, u: float = 0.0) -> np.ndarray:
    """Every state of every scenario at ``x0``, every input at ``u``."""
    lay = nlp.layout
    w = np.zeros(nlp.lbw.size)
    for s in range(len(lay.x)):
        for idx in (lay.x[s], lay.xc[s].reshape(-1, 3), lay.xe[s].reshape(-1, 3)):
            w[idx] = x0
    w[lay.u_index] = u
    return np.clip(w, nlp.lbw, nlp.ubw)


def tree_guess_from(nlp: CollocationNLP, nominal: CollocationNLP, w_nom: np.ndarray) -> np.ndarray:
    """Every scenario of ``nlp`` starts from the one-scenario solution ``w_nom``."""
    lay, src = nlp.layout, nominal.layout
    w = np.zeros(nlp.lbw.size)
    for s in range(len(lay.x)):
        w[lay.x[s]] = w_nom[src.x[0]]
        w[lay.xc[s]] = w_nom[src.xc[0]]
        if lay.xe[s].size:
            w[lay.xe[s]] = w_nom[src.xe[0]]
        w[lay.u[s]] = w_nom[src.u[0]]
    return np.clip(w, nlp.lbw, nlp.ubw)


def simulated_guess(nlp: CollocationNLP, x0: np.ndarray, u: float = 0.0) -> np.ndarray:
    """A guess from simulating each scenario with constant input ``u`` (RK4 per point)."""
    desc = nlp.description
    lay = nlp.layout
    w = np.zeros(nlp.lbw.size)
    d, n_el = desc.degree, desc.elements
    _, _, tau = collocation_coefficients(desc.degree, desc.scheme)
    h_el = desc.Ts / n_el
    ode = desc.model.ode
    for s in range(desc.tree.n_scenarios):
        x = np.array(x0, dtype=float)
        w[lay.x[s][0]] = x
        for k in range(desc.N):
            p = desc.tree.parameters(s, k)
            for e in range(n_el):
                xs = x.copy()
                for j in range(d):
                    w[lay.xc[s][k, e, j]] = _inside(_rk4(ode, xs, u, p, h_el * tau[j + 1]))
                x = _inside(_rk4(ode, xs, u, p, h_el))
                if e < n_el - 1:
                    w[lay.xe[s][k, e]] = x
            x = _inside(x)
            if not desc.periodic or k < desc.N - 1:
                w[lay.x[s][k + 1]] = x
    w[lay.u_index] = u
    return np.clip(w, nlp.lbw, nlp.ubw)


_EDGE = 0.02  # rad kept from the model's edges (theta = 0 or 90 deg, phi = +-90 deg)
_LOW = np.array([_EDGE, -np.pi / 2 + _EDGE, -1e3])
_HIGH = np.array([np.pi / 2 - _EDGE, np.pi / 2 - _EDGE, 1e3])


def _inside(x: np.ndarray) -> np.ndarray:
    """``x`` kept inside the model's domain, where tan and 1/sin stay finite (a guess
    simulated with a bad constant input can leave it)."""
    x = np.where(np.isfinite(x), x, 0.5 * (_LOW + _HIGH))
    return np.clip(x, _LOW, _HIGH)


def _rk4(ode: ca.Function, x: np.ndarray, u: float, p: np.ndarray, h: float, steps: int = 4):
    if h == 0:
        return x.copy()
    dt = h / steps
    x = x.copy()
    for _ in range(steps):
        k1 = np.asarray(ode(x, u, p)).ravel()
        k2 = np.asarray(ode(x + dt / 2 * k1, u, p)).ravel()
        k3 = np.asarray(ode(x + dt / 2 * k2, u, p)).ravel()
        k4 = np.asarray(ode(x + dt * k3, u, p)).ravel()
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x

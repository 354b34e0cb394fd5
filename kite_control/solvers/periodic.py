"""The periodic OCP (SPEC section 2): the best figure-eight orbit.

Maximise the average thrust over ``N_p`` samples subject to the model, the input
bounds, ``h >= h_min`` at every sample and ``x(N_p) = x(0)`` with ``x(0)`` free.
Solved from lemniscate initial guesses, both flight directions and both vertical senses
(down through the centre of the eight or up); the best is kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from kite_control.ocp.transcription import (OCPDescription, build_collocation_nlp,
                                            collocation_coefficients, trajectories)
from kite_control.ocp.tree import ScenarioTree
from kite_control.solvers.nmpc import IpoptOptions
from kite_plant.model import KiteModel
from kite_plant.params import TS_DEFAULT, KiteParameters


@dataclass(frozen=True)
class PeriodicOrbit:
    """A solved orbit: states (N_p + 1, 3) [rad], inputs (N_p,), average thrust [N]."""

    samples: int
    Ts: float
    x: np.ndarray
    u: np.ndarray
    avg_thrust: float
    status: str
    success: bool
    iterations: int

    @property
    def avg_thrust_kN(self) -> float:
        return self.avg_thrust / 1e3


def lemniscate_guess(model: KiteModel, p: np.ndarray, samples: int, Ts: float,
                     direction: int, sense: int = -1, theta_c: float = math.radians(28.0),
                     theta_a: float = math.radians(8.0), phi_a: float = math.radians(45.0),
                     t_fine: np.ndarray | None = None):
    """States and inputs along a figure eight in (phi, theta), consistent with the model's
    kinematics: psi from the direction of flight, u from the turn rate.

    ``direction`` (+1/-1) the sense of travel in phi; ``sense`` -1 flies down through
    the centre of the eight and up on the sides, +1 the opposite."""
    E0, c, v0 = p
    L = model.params.L
    T = samples * Ts
    w = 2 * math.pi / T

    def at(t):
        phi = direction * phi_a * np.sin(w * t)
        theta = theta_c + sense * theta_a * np.sin(2 * w * t)
        dphi = direction * phi_a * w * np.cos(w * t)
        dtheta = sense * 2 * theta_a * w * np.cos(2 * w * t)
        va = v0 * E0 * np.cos(theta)
        # theta_dot = va/L (cos psi - tan theta / E), phi_dot = -va/(L sin theta) sin psi
        cpsi = dtheta * L / va + np.tan(theta) / E0
        spsi = -dphi * L * np.sin(theta) / va
        psi = np.unwrap(np.arctan2(spsi, cpsi))
        return theta, phi, psi, va

    t = np.arange(samples + 1) * Ts
    theta, phi, psi, va = at(t)
    dt = 1e-4
    _, phi2, psi2, _ = at(t + dt)
    dpsi = (psi2 - psi) / dt
    phidot = (phi2 - phi) / dt
    u = (dpsi - phidot * np.cos(theta)) * L / va
    x = np.stack([theta, phi, psi], axis=1)
    if t_fine is not None:
        th_f, ph_f, ps_f, _ = at(t_fine)
        return x, np.clip(u[:-1], -10, 10), np.stack([th_f, ph_f, ps_f], axis=1)
    return x, np.clip(u[:-1], -10, 10), None


def solve_periodic(samples: int = 80, params: KiteParameters | None = None, Ts: float = TS_DEFAULT,
                   degree: int = 3, elements: int = 1,
                   ipopt: IpoptOptions | None = None) -> PeriodicOrbit:
    """Solve the periodic OCP over ``samples`` samples from both flight directions."""
    params = params or KiteParameters()
    ipopt = ipopt or IpoptOptions(max_iter=3000)
    model = KiteModel.create(params)
    p = KiteModel.uncertain_vector(params)
    tree = ScenarioTree.nominal(samples, p)
    desc = OCPDescription(model=model, tree=tree, Ts=Ts, degree=degree, elements=elements,
                          h_min=params.h_min, u_max=params.u_max, periodic=True)
    nlp = build_collocation_nlp(desc)
    solver = ca.nlpsol('kite_periodic', 'ipopt', nlp.nlp, ipopt.casadi_options(ipopt.max_iter))
    _, _, tau = collocation_coefficients(degree, desc.scheme)
    best: PeriodicOrbit | None = None
    for direction, sense in ((1, -1), (-1, -1), (1, 1), (-1, 1)):
        lay = nlp.layout
        t_fine = np.concatenate([
            (k + (e + tau[1:]) / elements) * Ts for k in range(samples) for e in range(elements)])
        t_el = np.concatenate([
            (k + (e + 1) / elements) * Ts for k in range(samples) for e in range(elements - 1)]) \
            if elements > 1 else np.zeros(0)
        x, u, xc = lemniscate_guess(model, p, samples, Ts, direction, sense,
                                    t_fine=np.concatenate([t_fine, t_el]))
        w0 = np.zeros(lay.n_w)
        w0[lay.x[0][:samples]] = x[:samples]
        n_c = samples * elements * degree
        w0[lay.xc[0].reshape(-1, 3)] = xc[:n_c]
        if elements > 1:
            w0[lay.xe[0].reshape(-1, 3)] = xc[n_c:]
        w0[lay.u[0]] = u
        sol = solver(x0=np.clip(w0, nlp.lbw, nlp.ubw), p=np.zeros(3), lbx=nlp.lbw,
                     ubx=nlp.ubw, lbg=nlp.lbg, ubg=nlp.ubg)
        stats = solver.stats()
        w = np.asarray(sol['x']).ravel()
        xs, us = trajectories(nlp, w)
        orbit = PeriodicOrbit(samples=samples, Ts=Ts, x=xs[0], u=us[0],
                              avg_thrust=float(nlp.avg_thrust(w)),
                              status=str(stats['return_status']),
                              success=bool(stats['success']),
                              iterations=int(stats['iter_count']))
        if orbit.success and (best is None or not best.success
                              or orbit.avg_thrust > best.avg_thrust):
            best = orbit
        elif best is None:
            best = orbit
    assert best is not None
    return best

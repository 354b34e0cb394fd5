"""The kite model of SPEC section 1, defined once for the plant and every controller.

States ``x = [theta, phi, psi]`` [rad], input ``u`` (steering deflection [-]) and the
uncertain parameters ``p = [E0, c_tilde, v0]`` (glide ratio [-], steering loss [-],
wind speed at the boat [m/s]). The fixed geometry (L, A, rho, beta) comes from
:class:`KiteParameters`.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from kite_plant.params import KiteParameters

STATE_NAMES = ('theta', 'phi', 'psi')
INPUT_NAMES = ('u',)
UNCERTAIN_NAMES = ('E0', 'c_tilde', 'v0')


def kite_equations(x, u, p, params: KiteParameters):
    """Symbolic right-hand side, thrust [N] and height [m].

    Works on casadi SX/MX symbols and on plain floats alike.
    Returns ``(xdot, T_F, h)``.
    """
    theta, phi, psi = x[0], x[1], x[2]
    E0, c_tilde, v0 = p[0], p[1], p[2]
    L, A, rho, beta = params.L, params.A, params.rho, params.beta
    E = E0 - c_tilde * u ** 2
    va = v0 * E * ca.cos(theta)
    phi_dot = -va / (L * ca.sin(theta)) * ca.sin(psi)
    theta_dot = va / L * (ca.cos(psi) - ca.tan(theta) / E)
    psi_dot = va / L * u + phi_dot * ca.cos(theta)
    PD = rho * v0 ** 2 / 2
    T_F = (PD * A * ca.cos(theta) ** 2 * (E + 1) * ca.sqrt(E ** 2 + 1)
           * (ca.cos(theta) * ca.cos(beta) + ca.sin(theta) * ca.sin(beta) * ca.sin(phi)))
    h = L * ca.sin(theta) * ca.cos(phi)
    return ca.vertcat(theta_dot, phi_dot, psi_dot), T_F, h


def state_problem(x) -> str | None:
    """Why ``x = [theta, phi, psi]`` [rad] is not a usable kite state, or None.

    theta must lie in (0, pi/2) (between the water and the zenith), |phi| <= pi/2, and
    every value must be finite.
    """
    try:
        theta, phi, psi = (float(v) for v in x)
    except (TypeError, ValueError):
        return f'state must be three numbers [theta, phi, psi], got {x!r}'
    if not all(np.isfinite([theta, phi, psi])):
        return f'state not finite ({[theta, phi, psi]})'
    if not 0.0 < theta < np.pi / 2:
        return f'theta = {theta:g} rad outside (0, pi/2)'
    if abs(phi) > np.pi / 2:
        return f'phi = {phi:g} rad outside [-pi/2, pi/2]'
    return None


@dataclass(frozen=True)
class KiteModel:
    """CasADi functions of the kite model for fixed geometry ``params``.

    ``ode(x, u, p) -> xdot`` [rad/s], ``thrust(x, u, p) -> T_F`` [N],
    ``height(x) -> h`` [m], with ``p = [E0, c_tilde, v0]``.
    """

    params: KiteParameters
    ode: ca.Function
    thrust: ca.Function
    height: ca.Function

    nx = 3
    nu = 1
    np_ = 3

    @classmethod
    def create(cls, params: KiteParameters | None = None) -> 'KiteModel':
        params = params or KiteParameters()
        x = ca.SX.sym('x', 3)
        u = ca.SX.sym('u')
        p = ca.SX.sym('p', 3)
        xdot, T_F, h = kite_equations(x, u, p, params)
        return cls(
            params=params,
            ode=ca.Function('kite_ode', [x, u, p], [xdot], ['x', 'u', 'p'], ['xdot']),
            thrust=ca.Function('kite_thrust', [x, u, p], [T_F], ['x', 'u', 'p'], ['T_F']),
            height=ca.Function('kite_height', [x], [h], ['x'], ['h']),
        )

    @staticmethod
    def uncertain_vector(params: KiteParameters) -> np.ndarray:
        """``p = [E0, c_tilde, v0]`` of a parameter set."""
        return np.array([params.E0, params.c_tilde, params.v0])

    def thrust_value(self, x, u: float, p) -> float:
        """Thrust [N] at numeric state, input and uncertain parameters."""
        return float(self.thrust(x, u, p))

    def height_value(self, x) -> float:
        """Height [m] at a numeric state."""
        return float(self.height(x))

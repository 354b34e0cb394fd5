"""The recovery law (ROS-free): the one steering law that turns the kite back up.

Flown by the height-safety monitor when it overrides the controller, and by the plant
itself when no command has come for ``recovery_after`` samples in a row (a kite-pod
autopilot that does not depend on the rest of the loop).

Steer the heading toward ``psi_ref = atan(k_phi * phi) / 2`` (toward psi = 0, i.e.
upward, tilted back toward phi = 0) with ``u = sat(k_psi * wrap(psi_ref - psi))``; with
psi near 0, ``theta_dot = va/L (cos psi - tan theta / E) > 0``, so theta climbs toward
atan(E) and the height grows.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from kite_plant.params import check_real


def recovery_law(x, k_psi: float, k_phi: float, u_max: float):
    """The law on a casadi state column ``x = [theta, phi, psi]`` [rad] -> u."""
    psi_ref = 0.5 * ca.atan(k_phi * x[1])
    d = psi_ref - x[2]
    err = ca.atan2(ca.sin(d), ca.cos(d))
    return ca.fmin(ca.fmax(k_psi * err, -u_max), u_max)


@dataclass(frozen=True)
class RecoveryLaw:
    """Gains ``k_psi`` [1/rad], ``k_phi`` [-] and the input bound ``u_max``."""

    k_psi: float = 8.0
    k_phi: float = 1.0
    u_max: float = 10.0

    def __post_init__(self) -> None:
        check_real('k_psi', self.k_psi, 0.0, 1000.0, low_open=True)
        check_real('k_phi', self.k_phi, 0.0, 100.0)
        check_real('u_max', self.u_max, 0.0, 100.0, low_open=True)
        xs = ca.SX.sym('x', 3)
        object.__setattr__(self, '_f', ca.Function(
            'recovery_law', [xs], [recovery_law(xs, self.k_psi, self.k_phi, self.u_max)]))

    def expression(self, x):
        return recovery_law(x, self.k_psi, self.k_phi, self.u_max)

    def __call__(self, x) -> float:
        return float(self._f(np.asarray(x, dtype=float)))

"""The kite model against values computed by hand from SPEC section 1."""

import math

import numpy as np
import pytest

from kite_plant.model import KiteModel
from kite_plant.params import KiteParameters, SettingsError


def hand_model(x, u, E0=5.0, c=0.028, v0=10.0, L=400.0, A=300.0, rho=1.0, beta=0.0):
    theta, phi, psi = x
    E = E0 - c * u ** 2
    va = v0 * E * math.cos(theta)
    phi_dot = -va / (L * math.sin(theta)) * math.sin(psi)
    theta_dot = va / L * (math.cos(psi) - math.tan(theta) / E)
    psi_dot = va / L * u + phi_dot * math.cos(theta)
    T = (rho * v0 ** 2 / 2 * A * math.cos(theta) ** 2 * (E + 1) * math.sqrt(E ** 2 + 1)
         * (math.cos(theta) * math.cos(beta) + math.sin(theta) * math.sin(beta) * math.sin(phi)))
    h = L * math.sin(theta) * math.cos(phi)
    return np.array([theta_dot, phi_dot, psi_dot]), T, h


@pytest.mark.parametrize('x_deg,u,p', [
    ((30.0, 20.0, 10.0), 2.0, (5.0, 0.028, 10.0)),
    ((20.0, 30.0, 0.0), 0.0, (5.0, 0.028, 10.0)),
    ((45.0, -40.0, 200.0), -7.5, (3.0, 0.04, 15.0)),
])
def test_model_matches_hand_computed_rhs_thrust_and_height(x_deg, u, p):
    model = KiteModel.create()
    x = np.radians(x_deg)
    xdot, T, h = hand_model(x, u, *p)
    np.testing.assert_allclose(np.asarray(model.ode(x, u, p)).ravel(), xdot, rtol=1e-12)
    assert model.thrust_value(x, u, p) == pytest.approx(T, rel=1e-12)
    assert model.height_value(x) == pytest.approx(h, rel=1e-12)


def test_known_values_at_simple_states():
    model = KiteModel.create()
    # theta = 30 deg, phi = 0: h = 400 sin 30 = 200 m.
    assert model.height_value(np.radians([30.0, 0.0, 0.0])) == pytest.approx(200.0, rel=1e-12)
    # theta = 0 (kite down wind at the water), u = 0: T = 50 * 300 * 6 * sqrt(26) N.
    T0 = model.thrust_value([1e-12, 0.0, 0.0], 0.0, [5.0, 0.028, 10.0])
    assert T0 == pytest.approx(50 * 300 * 6 * math.sqrt(26), rel=1e-9)
    # Steering reduces the glide ratio: E = 5 - 0.028 * 10^2 = 2.2 at full deflection.
    T_full = model.thrust_value([1e-12, 0.0, 0.0], 10.0, [5.0, 0.028, 10.0])
    assert T_full == pytest.approx(50 * 300 * 3.2 * math.sqrt(2.2 ** 2 + 1), rel=1e-9)


def test_parameters_refuse_values_outside_their_range_by_name():
    with pytest.raises(SettingsError, match=r"E0 = -1.*\[0.5, 30\]"):
        KiteParameters(E0=-1.0)
    with pytest.raises(SettingsError, match='v0'):
        KiteParameters(v0=float('nan'))
    with pytest.raises(SettingsError, match='c_tilde'):
        KiteParameters(c_tilde=-0.01)
    KiteParameters(E0=3.0, c_tilde=0.04)  # the study's hardest case is a valid plant
    with pytest.raises(SettingsError, match='model.foo'):
        KiteParameters.from_mapping({'foo': 1.0}, where='model')
    assert KiteParameters().L == 400.0 and KiteParameters().h_min == 100.0

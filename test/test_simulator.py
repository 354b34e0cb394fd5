"""The CVODES plant against a much finer reference integration."""

import numpy as np
import pytest

from kite_plant.params import KiteParameters, SettingsError
from kite_plant.simulator import PlantSimulator
from kite_plant.wind import ConstantWind, SinusoidWind, TurbulentWind, wind_from_settings


def rk4_reference(model, x, u, p, T, n=20000):
    h = T / n
    for _ in range(n):
        k1 = np.asarray(model.ode(x, u, p)).ravel()
        k2 = np.asarray(model.ode(x + h / 2 * k1, u, p)).ravel()
        k3 = np.asarray(model.ode(x + h / 2 * k2, u, p)).ravel()
        k4 = np.asarray(model.ode(x + h * k3, u, p)).ravel()
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def test_plant_step_matches_fine_rk4_reference_to_1e9():
    sim = PlantSimulator(KiteParameters(), ConstantWind(10.0))
    inputs = [3.0, -5.0, 8.0, 0.0, -10.0]
    x = sim.current.x.copy()
    for u in inputs:
        x = rk4_reference(sim.model, x, u, [5.0, 0.028, 10.0], 0.3, n=300)
        sim.step(u)
    np.testing.assert_allclose(sim.current.x, x, atol=1e-9)


def test_input_is_clipped_and_nan_refused():
    sim = PlantSimulator()
    assert sim.step(25.0).u == 10.0
    with pytest.raises(ValueError, match='finite'):
        sim.step(float('nan'))


def test_piecewise_input_equals_two_half_samples():
    a = PlantSimulator(Ts=0.3)
    a.step_piecewise([(0.0, 2.0), (0.1, -4.0)])
    b = PlantSimulator(Ts=0.1)
    b.step(2.0)
    c = PlantSimulator(Ts=0.2, x0=b.current.x)
    c.step(-4.0)
    np.testing.assert_allclose(a.current.x, c.current.x, atol=1e-9)


def test_sinusoid_wind_is_sampled_at_sample_start():
    sim = PlantSimulator(wind=SinusoidWind(10.0, 5.0, 0.1))
    for _ in range(3):
        sim.step(0.0)
    assert sim.current.t == pytest.approx(0.9)
    assert sim.current.v0 == pytest.approx(10 + 5 * np.sin(0.2 * np.pi * 0.9), rel=1e-12)


def test_turbulence_is_reproducible_per_seed_and_has_the_set_intensity():
    w1 = wind_from_settings({'kind': 'constant', 'mean': 10.0,
                             'turbulence': {'intensity': 0.1, 'seed': 3}})
    w2 = wind_from_settings({'kind': 'constant', 'mean': 10.0,
                             'turbulence': {'intensity': 0.1, 'seed': 3}})
    w3 = wind_from_settings({'kind': 'constant', 'mean': 10.0,
                             'turbulence': {'intensity': 0.1, 'seed': 4}})
    assert isinstance(w1, TurbulentWind)
    t = np.arange(0, 2000, 0.3)
    v1 = np.array([w1.speed(s) for s in t])
    v2 = np.array([w2.speed(s) for s in reversed(t)])[::-1]  # order of queries does not matter
    np.testing.assert_array_equal(v1, v2)
    assert not np.allclose(v1, [w3.speed(s) for s in t])
    assert np.std(v1) == pytest.approx(1.0, rel=0.25)  # intensity 0.1 of 10 m/s
    assert np.mean(v1) == pytest.approx(10.0, abs=0.3)


def test_bad_wind_and_state_settings_are_refused_by_name():
    with pytest.raises(SettingsError, match='wind.kind'):
        wind_from_settings({'kind': 'hurricane'})
    with pytest.raises(SettingsError, match='wind.amplitude'):
        wind_from_settings({'kind': 'sinusoid', 'amplitude': -1})
    with pytest.raises(SettingsError, match='x0.theta'):
        PlantSimulator(x0=[0.0, 0.0, 0.0])

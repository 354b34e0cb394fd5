"""The EKF of state, glide ratio, steering loss and wind (ROS-free), flown in a closed loop
of standard_1 on a plant away from the prior (E0 = 6.5, c_tilde = 0.012, 12 m/s against
the prior 5, 0.028, 10)."""

import math

import numpy as np
import pytest

from kite_control.design.factory import build_controller
from kite_control.design.settings import load_controller_settings
from kite_control.estimation.ekf import NIS_95, EKFSettings, KiteEKF
from kite_control.estimation.online import LOOP_E0_RATE, LOOP_Q_PARAM
from kite_plant.params import KiteParameters, SettingsError
from kite_plant.simulator import Drift, PlantSimulator
from kite_plant.wind import wind_from_settings

TRUE = {'E0': 6.5, 'c_tilde': 0.012}


def fly(wind: dict, noise_deg: float, samples: int = 100):
    std = tuple(math.radians(v) for v in (noise_deg, noise_deg, 2 * noise_deg))
    plant = PlantSimulator(KiteParameters(**TRUE), wind_from_settings(wind),
                           x0=np.radians([20.0, 30.0, 0.0]), noise_std=std, seed=3)
    ctrl = build_controller(load_controller_settings('standard_1'))
    ekf = KiteEKF(settings=EKFSettings(r_state=tuple(max(s, math.radians(0.01)) for s in std)))
    u, out = None, []
    for _ in range(samples):
        y = plant.current.y
        est = ekf.step(y, u)
        out.append((est, plant.current.v0, plant.current.x))
        u = ctrl.step(y).u
        plant.step(u)
    return out


def test_without_noise_the_estimate_converges_to_the_true_plant_within_30_s():
    out = fly({'kind': 'constant', 'mean': 12.0}, 0.0)
    est, v0, x = out[-1]
    assert est.p[0] == pytest.approx(6.5, abs=0.1)
    assert est.p[1] == pytest.approx(0.012, abs=0.002)
    assert est.p[2] == pytest.approx(12.0, abs=0.2)
    np.testing.assert_allclose(est.x, x, atol=1e-3)
    # ... and says so: its standard deviations shrank from the prior's 2, 0.02, 5.
    first = out[0][0].p_std
    assert (est.p_std < first / 10).all() and est.p_std[0] < 0.1


def test_with_noise_and_a_changing_wind_it_still_tracks():
    out = fly({'kind': 'sinusoid', 'mean': 12.0, 'amplitude': 3.0, 'frequency': 0.1}, 0.1)
    est = out[-1][0]
    assert est.p[0] == pytest.approx(6.5, abs=0.3)
    assert est.p[1] == pytest.approx(0.012, abs=0.005)
    late = out[50:]
    rms = math.sqrt(np.mean([(e.p[2] - v0) ** 2 for e, v0, _ in late]))
    assert rms < 1.5                      # 12 +- 3 m/s at 0.1 Hz, followed about 1 s late
    assert np.mean([e.nis for e, _, _ in late]) < NIS_95


def test_a_rate_state_follows_a_drifting_e0_that_a_random_walk_lags():
    # E0 loses 0.01 per second (6.5 to 5.6 over 90 s), noise 0.1 deg; two filters watch
    # the same flight: the loop's random walk alone, and with the loop's drift rate state.
    std = tuple(math.radians(v) for v in (0.1, 0.1, 0.2))
    plant = PlantSimulator(KiteParameters(**TRUE), wind_from_settings(
        {'kind': 'constant', 'mean': 12.0}), x0=np.radians([20.0, 30.0, 0.0]),
        noise_std=std, seed=3, drift=Drift(E0_rate=-0.01))
    ctrl = build_controller(load_controller_settings('standard_1'))
    walk = KiteEKF(settings=EKFSettings(r_state=std, q_param=LOOP_Q_PARAM))
    rate = KiteEKF(settings=EKFSettings(r_state=std, q_param=LOOP_Q_PARAM,
                                        E0_rate_std=LOOP_E0_RATE[0],
                                        q_E0_rate=LOOP_E0_RATE[1]))
    u, errors = None, []
    for k in range(300):
        y = plant.current.y
        ests = [walk.step(y, u), rate.step(y, u)]
        if k * 0.3 >= 30:
            true = plant.true_parameters(plant.current.t)[0]
            errors.append([e.p[0] - true for e in ests])
        u = ctrl.step(y).u
        plant.step(u)
    walk_err, rate_err = np.abs(np.array(errors)).T
    assert np.median(walk_err) > 0.1                 # the random walk lags the drift ...
    assert np.median(rate_err) < np.median(walk_err) / 2   # ... the rate state does not
    assert ests[1].E0_rate == pytest.approx(-0.01, abs=0.002)
    assert 0 < ests[1].E0_rate_std < 0.002
    assert ests[0].E0_rate == 0.0 and ests[0].E0_rate_std == 0.0


def test_bad_input_is_refused_by_name():
    with pytest.raises(ValueError, match='3 finite numbers'):
        KiteEKF().step([0.3, float('nan'), 0.0], None)
    with pytest.raises(SettingsError, match='E0'):
        EKFSettings(E0=100.0)
    with pytest.raises(SettingsError, match='r_state'):
        EKFSettings(r_state=(0.0, 0.1, 0.1))


# ----------------------------------------------------------------- the online estimator

def test_the_chi_square_quantile_matches_the_tables():
    from kite_control.estimation.online import chi2_quantile_99
    assert chi2_quantile_99(3) == pytest.approx(11.345, rel=3e-3)
    assert chi2_quantile_99(60) == pytest.approx(88.379, rel=1e-3)


def test_each_state_is_paired_with_the_input_applied_before_it_whatever_comes_first():
    from kite_control.estimation.online import OnlineEstimator
    plant = PlantSimulator(KiteParameters(**TRUE), wind_from_settings({'kind': 'constant',
                                                                       'mean': 12.0}),
                           x0=np.radians([20.0, 30.0, 0.0]))
    inputs = [0.5 * math.sin(0.7 * k) for k in range(12)]
    states = []
    for u in inputs:
        states.append((plant.current.t, plant.current.y))
        plant.step(u)
    in_order, swapped = OnlineEstimator(), OnlineEstimator()
    a, b = [], []
    for k, (t, y) in enumerate(states):
        a += in_order.measured(t, y)
        a += in_order.applied(t, inputs[k])
        if k % 2:   # the input of sample k before its state, the state before the input
            b += swapped.applied(t, inputs[k])
            b += swapped.measured(t, y)
        else:
            b += swapped.measured(t, y)
            b += swapped.applied(t, inputs[k])
    assert [t for t, _ in a] == [t for t, _ in b] == [t for t, _ in states]
    np.testing.assert_allclose(a[-1][1].p, b[-1][1].p, rtol=0, atol=1e-12)
    assert in_order.measured(*states[5]) == []      # an old state changes nothing
    assert in_order.samples == 12 and in_order.dropped == 0


def test_a_filter_whose_model_does_not_fit_is_judged_inconsistent_and_never_confident():
    """The prior says E0 = 5 +- 0.01 and c_tilde = 0.028 +- 1e-4 (no room to learn); the
    plant has 6.5 and 0.012: the innovations grow and the NIS test fails."""
    from kite_control.estimation.online import OnlineEstimator
    plant = PlantSimulator(KiteParameters(**TRUE), wind_from_settings({'kind': 'constant',
                                                                       'mean': 12.0}),
                           x0=np.radians([20.0, 30.0, 0.0]))
    ctrl = build_controller(load_controller_settings('standard_1'))
    sure = OnlineEstimator(EKFSettings(prior_std=(0.01, 1e-4, 0.1), q_param=(0.0, 0.0, 0.0),
                                       q_state=(1e-6, 1e-6, 1e-6)))
    fair = OnlineEstimator()
    for _ in range(60):
        y, t = plant.current.y, plant.current.t
        u = ctrl.step(y).u
        for est in (sure, fair):
            est.measured(t, y)
            est.applied(t, u)
        plant.step(u)
    bad, good = sure.judgement(), fair.judgement()
    assert not bad.consistent and not bad.confident and bad.nis_mean > 10 * bad.nis_limit
    assert good.consistent and good.nis_mean < good.nis_limit

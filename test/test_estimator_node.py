"""The estimator node in the closed loop over ROS: ``kite-run --estimator on`` records
kite/estimate for every sample; on the nominal plant without noise the estimate comes
to the true E0 and c_tilde within 30 s and says it is confident; with the measurement
noise of the issue it still tracks, and the controller can fly on its state estimate;
and it is passive (the flight is the same without it)."""

from __future__ import annotations


import pytest

from kite_control.bags.reader import read_run
from loop_runs import finish_run, start_run


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    """The three runs at once, each on its own ROS domain (lock-step: their figures do
    not depend on the load they share)."""
    root = tmp_path_factory.mktemp('estimator')
    extra = {'plain': (), 'on': ('--estimator', 'on'),
             'noisy': ('--controller-state', 'estimate', '--noise-std', '0.1,0.1,0.2')}
    procs = {name: start_run(root / name, *args, duration='31.2') for name, args in extra.items()}
    return {name: (finish_run(proc, root / name, 600), root / name)
            for name, proc in procs.items()}


def test_the_estimate_of_the_nominal_plant_converges_within_30_s_and_is_confident(runs):
    summary, out = runs['on']
    est = summary['estimator']
    estimate = read_run(out / 'bag').estimate
    assert est['estimates'] == 104 == len(estimate)
    # the plant does not drift: the estimated drift rate of E0 stays near 0, and narrows
    rate, rate_std = estimate.get('E0_rate'), estimate.get('E0_rate_std')
    assert abs(rate[-1]) < 0.003 and rate_std[-1] < rate_std[0] / 2
    assert est['E0_abs_error']['at_30s'] < 0.1          # E0 = 5, prior middle of [3, 7]
    assert est['c_tilde_abs_error']['at_30s'] < 0.002   # 0.028, prior 0.0225
    assert est['consistent_share_after_30s'] == 1.0
    assert est['confident_share_after_30s'] == 1.0
    assert est['step_s_median'] < 0.02                  # well inside a 0.3 s sample
    params = (out / 'params' / 'estimator.yaml').read_text()
    assert 'autostart: false' in params
    assert 'kite_estimator' in (out / 'logs' / 'manager.log').read_text()


def test_with_measurement_noise_the_estimate_still_tracks_and_the_controller_flies_on_it(runs):
    summary, out = runs['noisy']
    est = summary['estimator']     # (--controller-state estimate switched the estimator on)
    assert est['E0_abs_error']['median_after_30s'] < 0.3
    # (0.0041 since the monitor's recovery law steers at most 7.07 instead of 10, and the
    # monitor overrides more: c_tilde is seen only through c_tilde u^2)
    assert est['c_tilde_abs_error']['median_after_30s'] < 0.005
    assert est['consistent_share_after_30s'] >= 0.9
    cs = read_run(out / 'bag').controller_status
    assert cs.get('estimated_states')[-1] == 104 and cs.get('estimate_timeouts')[-1] == 0
    assert summary['min_height_m'] >= 100.0 - 0.5


def test_the_estimator_is_passive(runs):
    plain, on = runs['plain'][0], runs['on'][0]
    assert 'estimator' not in plain
    for key in ('avg_thrust_kN', 'min_height_m', 'monitor_overrides'):
        assert on[key] == plain[key], key

"""The adaptive tree: the box shrunk toward a trusted estimate, never outside the prior
box, never narrower than the estimate's uncertainty, and the prior box back whenever
the estimate cannot be trusted; the parametric NLP plans over the values it is given."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kite_control.design.factory import build_controller, scenario_tree
from kite_control.design.settings import ControllerSettings, load_controller_settings
from kite_control.estimation.adaptive import AdaptationSettings, adapted_branch_values
from kite_plant.params import SettingsError

PRIOR = load_controller_settings('multistage_1')
SETTINGS = AdaptationSettings()
GOOD = {'E0': 5.2, 'E0_std': 0.05, 'c_tilde': 0.03, 'c_tilde_std': 0.001,
        'consistent': True, 'confident': True}


def prior_values():
    """The prior tree's branch values: the tree build_controller plans over (the test of
    the parametric NLP below builds the controllers themselves)."""
    return scenario_tree(PRIOR).branch_values


def test_a_confident_estimate_shrinks_the_box_around_it_within_the_prior():
    tree = adapted_branch_values(prior_values(), GOOD, 1.0, SETTINGS)
    assert tree.adapted and tree.reason == 'adapted'
    box = tree.box()
    assert box['E0'] == pytest.approx((5.2 - 0.25, 5.2 + 0.25))       # min half width
    assert box['c_tilde'] == pytest.approx((0.03 - 0.003, 0.03 + 0.003))   # 3 std
    assert box['v0'] == (5.0, 15.0)                                   # the wind: prior
    assert len(np.unique(tree.values, axis=0)) == 8                   # still 8 corners


def test_the_box_is_cut_to_the_prior_and_never_narrower_than_the_uncertainty():
    near_edge = {**GOOD, 'E0': 6.9, 'E0_std': 0.3}
    box = adapted_branch_values(prior_values(), near_edge, 0.0, SETTINGS).box()
    assert box['E0'] == pytest.approx((6.9 - 0.9, 7.0))
    outside = {**GOOD, 'c_tilde': 0.06, 'c_tilde_std': 0.001}
    tree = adapted_branch_values(prior_values(), outside, 0.0, SETTINGS)
    assert not tree.adapted and 'outside the prior box' in tree.reason
    np.testing.assert_array_equal(tree.values, prior_values())


def test_a_wind_margin_widens_the_wind_to_the_estimate_and_never_narrows_it():
    windy = AdaptationSettings(wind_margin=2.0)
    gust = {**GOOD, 'v0': 14.5, 'v0_std': 1.0}     # half width max(3 x 1.0, 2) = 3
    box = adapted_branch_values(prior_values(), gust, 0.0, windy).box()
    assert box['v0'] == pytest.approx((5.0, 17.5))
    assert box['E0'] == pytest.approx((5.2 - 0.25, 5.2 + 0.25))   # as without the margin
    lull = {**GOOD, 'v0': 4.0, 'v0_std': 0.1}      # half width max(0.3, 2) = 2
    assert adapted_branch_values(prior_values(), lull, 0.0, windy).box()['v0'] == \
        pytest.approx((2.0, 15.0))
    calm = {**GOOD, 'v0': 10.0, 'v0_std': 0.5}     # inside: the prior's values
    assert adapted_branch_values(prior_values(), calm, 0.0, windy).box()['v0'] == (5.0, 15.0)
    still = {**GOOD, 'v0': 0.5, 'v0_std': 0.1}     # never below WIND_FLOOR
    assert adapted_branch_values(prior_values(), still, 0.0, windy).box()['v0'][0] == 1.0
    tree = adapted_branch_values(prior_values(), GOOD, 0.0, windy)   # no wind estimate
    assert not tree.adapted and 'v0 missing' in tree.reason


def test_a_drift_lookahead_spans_e0_now_and_where_its_rate_takes_it():
    ahead = AdaptationSettings(drift_lookahead_s=12.0)
    falling = {**GOOD, 'E0_rate': -0.01, 'E0_rate_std': 0.001}
    # E0 5.2 now, 5.08 in 12 s; half width max(3 hypot(0.05, 0.012), 0.25) = 0.25
    box = adapted_branch_values(prior_values(), falling, 0.0, ahead).box()
    assert box['E0'] == pytest.approx((5.08 - 0.25, 5.2 + 0.25))
    unsure = {**falling, 'E0_std': 0.1, 'E0_rate_std': 0.01}   # 3 hypot(0.1, 0.12) = 0.469
    box = adapted_branch_values(prior_values(), unsure, 0.0, ahead).box()
    half = 3 * np.hypot(0.1, 0.12)
    assert box['E0'] == pytest.approx((5.08 - half, 5.2 + half))
    rising = {**GOOD, 'E0': 6.9, 'E0_rate': 0.02, 'E0_rate_std': 0.0}
    assert adapted_branch_values(prior_values(), rising, 0.0, ahead).box()['E0'] == \
        pytest.approx((6.9 - 0.25, 7.0))                     # cut to the prior box
    assert adapted_branch_values(prior_values(), falling, 0.0, SETTINGS).box()['E0'] == \
        pytest.approx((5.2 - 0.25, 5.2 + 0.25))              # no lookahead: as before
    tree = adapted_branch_values(prior_values(), GOOD, 0.0, ahead)
    assert not tree.adapted and 'E0_rate missing' in tree.reason
    assert AdaptationSettings.from_mapping(
        {'kind': 'box', 'drift_lookahead_s': 12}).as_dict()['drift_lookahead_s'] == 12.0
    with pytest.raises(SettingsError, match='adaptation.drift_lookahead_s'):
        AdaptationSettings.from_mapping({'kind': 'box', 'drift_lookahead_s': -1})


def test_a_height_margin_raises_the_planned_height_by_that_much():
    """From a state where the plan rides h_min, a margin of 1 m lifts the plan's lowest
    height to 101 m (every scenario) and costs thrust; the margin is refused when it is
    not a number >= 0."""
    ctrl = build_controller(load_controller_settings('multistage_1_adaptive'))
    x0 = np.radians([16.0, 10.0, 0.0])
    at = ctrl.step(x0)
    assert at.predicted_min_height_m == pytest.approx(100.0, abs=1e-3)
    ctrl.set_height_margin(1.0)
    lifted = ctrl.step(x0)
    assert lifted.predicted_min_height_m == pytest.approx(101.0, abs=1e-3)
    assert lifted.predicted_avg_thrust_kN < at.predicted_avg_thrust_kN
    for bad in (-0.5, float('nan')):
        with pytest.raises(ValueError, match='height margin'):
            ctrl.set_height_margin(bad)
    with pytest.raises(SettingsError) as err:
        AdaptationSettings.from_mapping({'height_margin': -1})
    assert err.value.field == 'adaptation.height_margin'


def test_a_design_can_take_the_estimated_state():
    base = dict(PRIOR.as_dict(), name='filtered')
    assert 'state_source' not in PRIOR.as_dict()          # (left out at its default)
    assert ControllerSettings.from_mapping(
        {**base, 'state_source': 'estimate'}).state_source == 'estimate'
    with pytest.raises(SettingsError) as err:
        ControllerSettings.from_mapping({**base, 'state_source': 'filtered'})
    assert err.value.field == 'state_source'
    from kite_control.tools.loop import RunConfig, validate
    cfg = RunConfig(controller='multistage_1_adaptive')
    validate(cfg)
    assert cfg.estimator == 'on'
    assert cfg.controller_state == load_controller_settings(
        'multistage_1_adaptive').state_source
    cfg = RunConfig(controller='standard_1', controller_state='estimate')
    validate(cfg)
    assert (cfg.estimator, cfg.controller_state) == ('on', 'estimate')


@pytest.mark.parametrize('estimate,age,reason', [
    (None, 0.0, 'no estimate'),
    (GOOD, 3.0, 'samples old'),
    ({**GOOD, 'consistent': False}, 0.0, 'inconsistent'),
    ({**GOOD, 'confident': False}, 0.0, 'not confident'),
    ({**GOOD, 'E0': float('nan')}, 0.0, 'E0 missing'),
])
def test_an_untrusted_estimate_gives_the_prior_box_back(estimate, age, reason):
    tree = adapted_branch_values(prior_values(), estimate, age, SETTINGS)
    assert not tree.adapted and reason in tree.reason
    np.testing.assert_array_equal(tree.values, prior_values())


def test_bad_adaptation_settings_are_refused_by_name():
    base = dict(PRIOR.as_dict(), name='bad')
    for adaptation, field in [({'kind': 'weights'}, 'adaptation.kind'),
                              ({'k_sigma': -1}, 'adaptation.k_sigma'),
                              ({'min_half_width': {'v0': 1.0}}, 'adaptation.min_half_width'),
                              ({'wind_margin': -1}, 'adaptation.wind_margin'),
                              ({'speed': 1}, 'adaptation.speed')]:
        with pytest.raises(SettingsError) as err:
            ControllerSettings.from_mapping({**base, 'adaptation': adaptation})
        assert err.value.field == field
    with pytest.raises(SettingsError, match="solver.backend is 'ipopt'"):
        ControllerSettings.from_mapping({**load_controller_settings('multistage_1_fast')
                                        .as_dict(), 'adaptation': {'kind': 'box'}})


def test_the_parametric_tree_plans_over_the_values_it_is_given():
    """With its own values the parametric NLP gives the fixed tree's plan; with every
    branch moved to another box it gives the plan of a fixed tree over that box (both
    without the glide bound, which the parametric NLP keeps from its prior box)."""
    x0 = np.radians([20.0, 30.0, 0.0])
    fixed_ctrl = build_controller(PRIOR)
    np.testing.assert_array_equal(fixed_ctrl.desc.tree.branch_values, prior_values())
    fixed = fixed_ctrl.step(x0)
    adaptive_settings = load_controller_settings('multistage_1_adaptive')
    same = build_controller(adaptive_settings).step(x0)
    assert same.u == pytest.approx(fixed.u, abs=1e-6)
    assert same.predicted_avg_thrust_kN == pytest.approx(fixed.predicted_avg_thrust_kN,
                                                         rel=1e-6)
    narrow = {'E0': [4.8, 5.3], 'c_tilde': [0.025, 0.031], 'v0': [5.0, 15.0]}
    unbounded = dataclasses.replace(adaptive_settings, min_glide_ratio=None)
    adaptive = build_controller(unbounded)
    values = adaptive.desc.tree.branch_values.copy()
    for col, (lo, hi) in enumerate(narrow.values()):
        values[:, col] = np.where(values[:, col] == values[:, col].min(), lo, hi)
    adaptive.set_branch_values(values)
    moved = adaptive.step(x0)
    there = build_controller(dataclasses.replace(PRIOR, min_glide_ratio=None,
                                                 uncertainty=narrow)).step(x0)
    assert moved.u == pytest.approx(there.u, abs=1e-5)
    assert moved.predicted_avg_thrust_kN == pytest.approx(there.predicted_avg_thrust_kN,
                                                          rel=1e-5)
    nominal = np.tile([5.0, 0.028, 10.0], (8, 1))
    with pytest.raises(ValueError, match='branch values'):
        adaptive.set_branch_values(nominal[:4])


def test_over_ros_the_tree_adapts_once_confident_and_the_monitor_does_not_certify_it(
        tmp_path):
    """multistage_1_adaptive for 12 s over ROS (the estimator switched on for it): the
    first steps plan over the prior box, later ones over a box the estimate shrank; the
    monitor, whose box is the prior one, never takes an adapted plan as a certificate;
    every step but the first solves from the estimated state."""
    import json
    import subprocess
    import sys

    from kite_control.bags.reader import read_run
    out = tmp_path / 'adaptive'
    proc = subprocess.run([sys.executable, '-m', 'kite_control.tools.run', '--controller',
                           'multistage_1_adaptive', '--duration', '12', '--no-plot', '--quiet',
                           '--out', str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['complete'] and json.loads((out / 'run.json').read_text())['estimator'] == 'on'
    assert summary['adaptation']['adapted_steps'] >= 5
    assert summary['adaptation']['E0_width_median_adapted'] < 4.0
    record = read_run(out / 'bag')
    cs, ms = record.controller_status, record.monitor_status
    width = np.asarray(cs.get('E0_high')) - np.asarray(cs.get('E0_low'))
    assert width[0] == pytest.approx(4.0) and width[-1] < 4.0
    narrow = {round(t, 6) for t, w in zip(cs.t, width) if w < 4.0 - 1e-9}
    certified = {round(t, 6) for t, c in zip(ms.t, ms.get('certified')) if c}
    assert narrow and not (narrow & certified)
    # the design solves from the estimator's state (state_source: estimate)
    assert set(cs.get('state_source')) == {'estimate'}
    assert cs.get('estimated_states')[-1] >= len(cs.t) - 2

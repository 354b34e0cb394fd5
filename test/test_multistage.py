"""Multi-stage NMPC: reduction to the nominal NMPC, robustness of the prediction."""

import dataclasses

import numpy as np
import pytest

from kite_control.design.factory import build_controller, ocp_description
from kite_control.design.settings import ControllerSettings, load_controller_settings
from kite_control.ocp.transcription import OCPDescription, shift_solution, trajectories
from kite_control.ocp.tree import ScenarioTree
from kite_control.solvers.nmpc import EconomicNMPC, IpoptOptions
from kite_plant.model import KiteModel

X_INIT = np.radians([20.0, 30.0, 0.0])
STATES = [X_INIT, np.radians([28.0, -20.0, 60.0]), np.radians([33.0, 40.0, -150.0])]


TIGHT = IpoptOptions(tol=1e-12)


def nominal(N=20, ipopt=None):
    return EconomicNMPC(OCPDescription(model=KiteModel.create(),
                                       tree=ScenarioTree.nominal(N, [5.0, 0.028, 10.0])), ipopt)


@pytest.mark.parametrize('x0', STATES)
def test_tree_of_identical_scenarios_gives_the_nominal_first_input_to_1e6(x0):
    values = {'E0': [5.0, 5.0], 'c_tilde': [0.028, 0.028], 'v0': [10.0, 10.0]}
    tree = ScenarioTree.build(20, values, robust_horizon=1)
    assert tree.n_scenarios == 8
    # Solved tightly: the duplicated scenarios only change the conditioning.
    multi = EconomicNMPC(OCPDescription(model=KiteModel.create(), tree=tree), TIGHT)
    a, b = nominal(ipopt=TIGHT).step(x0), multi.step(x0)
    assert a.success and b.success
    assert b.u == pytest.approx(a.u, abs=1e-6)
    assert b.predicted_avg_thrust_kN == pytest.approx(a.predicted_avg_thrust_kN, rel=1e-6)


def test_design_with_single_values_reduces_to_the_nominal_controller():
    data = {'name': 'one', 'horizon': 20, 'uncertainty': {'E0': [5.0]}, 'robust_horizon': 1}
    ctrl = build_controller(ControllerSettings.from_mapping(data))
    assert ctrl.desc.tree.n_scenarios == 1
    assert ctrl.step(X_INIT).u == pytest.approx(nominal().step(X_INIT).u, abs=1e-6)


def test_multistage_designs_are_the_published_ones_and_the_tuned_variant_is_named_apart():
    for name, N in (('multistage_1', 40), ('multistage_2', 60)):
        s = load_controller_settings(name)
        tree = ocp_description(s).tree
        assert (s.horizon, tree.n_scenarios, s.robust_horizon) == (N, 8, 1)
        assert s.weights is None and np.ptp(tree.weights) == 0 and s.min_glide_ratio == 1.0
        assert s.uncertainty == {'E0': [3.0, 7.0], 'c_tilde': [0.005, 0.04], 'v0': [5.0, 15.0]}
    tuned = load_controller_settings('multistage_1_weighted')
    assert tuned.weights == [9, 1] * 4 and tuned.min_glide_ratio == 1.0


def test_multistage_1_keeps_h_min_in_every_scenario_and_shares_the_first_input():
    # (the weighted variant: the shifted shared input is a weighted mean)
    ctrl = build_controller(load_controller_settings('multistage_1_weighted'))
    r = ctrl.step(X_INIT)
    assert r.success
    xs, us = trajectories(ctrl.nlp, ctrl._w)
    assert xs.shape == (8, 41, 3)
    h = 400.0 * np.sin(xs[:, 1:, 0]) * np.cos(xs[:, 1:, 1])
    h_min = ctrl.desc.h_min
    assert h_min == 100.0 and h.min() >= h_min - 1e-6
    np.testing.assert_allclose(us[:, 0], r.u, atol=0)
    # Later inputs differ between scenarios (each reacts to its own parameters).
    assert np.ptp(us[:, 10]) > 1e-3
    # Every scenario's parameters are the corners of the box.
    corners = {tuple(ctrl.desc.tree.parameters(s, 3)) for s in range(8)}
    assert len(corners) == 8
    # The shifted warm start: the new shared first input is the weighted mean of the
    # scenarios' second inputs, or ('urgent') the second input of the scenario whose
    # height constraint comes within 0.5 m first.
    _, us_mean = trajectories(ctrl.nlp, shift_solution(ctrl.nlp, ctrl._w))
    weights = ctrl.desc.tree.weights   # 9 : 1 for v0 = 5 : 15
    assert np.ptp(weights) > 0
    assert us_mean[0, 0] == pytest.approx(np.average(us[:, 1], weights=weights), abs=1e-12)
    _, us_urgent = trajectories(ctrl.nlp, shift_solution(ctrl.nlp, ctrl._w, shared='urgent'))
    near = h[:, 1:] <= h_min + 0.5
    first = np.where(near.any(axis=1), near.argmax(axis=1), 99)
    assert first.min() < 39
    assert us_urgent[0, 0] == pytest.approx(us[int(np.argmin(first)), 1], abs=1e-12)
    # (to rounding: a node's shifted input is its weighted mean divided by its weight)
    np.testing.assert_allclose(us_urgent[:, 1:-1], us[:, 2:], rtol=0, atol=1e-12)


def test_softened_step_is_retried_from_other_guesses_until_the_robust_plan_is_feasible():
    # A warm start from the mirror-image state turns the wrong way: from it alone IPOPT
    # ends in a local minimum of the penalised problem, 50 m under h_min, although a
    # plan keeping h_min in all 8 scenarios exists; the retries find it.
    # (States found with h_min = 100 m and |u| <= 10 in every scenario, before the
    # designs' back-off and min_glide_ratio.)
    desc = dataclasses.replace(ocp_description(load_controller_settings('multistage_1')),
                               h_min=100.0, min_glide_ratio=None)
    here, mirrored = np.radians([23.84, -10.04, 151.52]), np.radians([23.84, 10.04, -151.52])
    results = {}
    for retries in (0, 8):
        ctrl = EconomicNMPC(desc, soft_weight=1.0, height='soft', retries=retries)
        assert ctrl.step(here).success
        results[retries] = ctrl.step(mirrored)
    assert results[0].infeasible and results[0].predicted_min_height_m < 90.0
    r = results[8]
    assert r.success and not r.infeasible and not r.fallback
    assert r.predicted_min_height_m >= desc.h_min - 1e-6


def test_shared_inputs_make_the_first_inputs_common_to_every_scenario():
    """shared_inputs = 3: the plan's first three inputs are one for all eight scenarios,
    and the height constraint holds in each; later inputs differ."""
    data = {'name': 'shared', 'horizon': 12, 'model': {'h_min': 100.0},
            'uncertainty': {'E0': [3.0, 7.0], 'c_tilde': [0.005, 0.04], 'v0': [5.0, 15.0]},
            'robust_horizon': 1, 'shared_inputs': 3}
    ctrl = build_controller(ControllerSettings.from_mapping(data))
    r = ctrl.step(X_INIT)
    assert r.success
    xs, us = trajectories(ctrl.nlp, ctrl._w)
    assert us.shape == (8, 12)
    for k in range(3):
        np.testing.assert_allclose(us[:, k], us[0, k], atol=0)
    assert np.ptp(us[:, 3:], axis=0).max() > 1e-3
    h = 400.0 * np.sin(xs[:, 1:, 0]) * np.cos(xs[:, 1:, 1])
    assert h.min() >= 100.0 - 1e-6


def test_min_glide_ratio_bounds_every_input_by_the_smallest_scenario_bound():
    """min_glide_ratio = 1: |u| <= sqrt((E0 - 1) / c_tilde) of the E0 = 3, c_tilde = 0.04
    corner, sqrt(50) = 7.07, on every input of every scenario (each later input is some
    step's shared first input in the closed loop), and E >= 1 in every scenario."""
    data = {'name': 'glide', 'horizon': 12, 'model': {'h_min': 100.0},
            'uncertainty': {'E0': [3.0, 7.0], 'c_tilde': [0.005, 0.04], 'v0': [5.0, 15.0]},
            'robust_horizon': 1, 'min_glide_ratio': 1.0}
    ctrl = build_controller(ControllerSettings.from_mapping(data))
    desc, lay = ctrl.desc, ctrl.nlp.layout
    assert ctrl.u_first_max == pytest.approx(np.sqrt(50.0), abs=1e-12)
    assert desc.input_bound() == pytest.approx(np.sqrt(50.0), abs=1e-12)
    ub = np.asarray(ctrl.nlp.ubw)
    lb = np.asarray(ctrl.nlp.lbw)
    for s in range(8):
        np.testing.assert_allclose(ub[lay.u[s]], np.sqrt(50.0), atol=1e-12)
        np.testing.assert_allclose(lb[lay.u[s]], -np.sqrt(50.0), atol=1e-12)
    r = ctrl.step(X_INIT)
    assert r.success and abs(r.u) <= np.sqrt(50.0) + 1e-9
    xs, us = trajectories(ctrl.nlp, ctrl._w)
    assert np.abs(us).max() <= np.sqrt(50.0) + 1e-9
    for s in range(8):
        E0, c, _ = desc.tree.parameters(s, 0)
        assert (E0 - c * us[s] ** 2).min() >= 1.0 - 1e-6
    # Without min_glide_ratio every input is held to u_max only.
    plain = build_controller(ControllerSettings.from_mapping(
        {**data, 'min_glide_ratio': None}))
    assert plain.desc.input_bound() == 10.0
    np.testing.assert_array_equal(np.asarray(plain.nlp.ubw)[plain.nlp.layout.u_index], 10.0)

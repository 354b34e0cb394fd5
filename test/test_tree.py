"""Scenario trees: sizes and non-anticipativity for R = 1 and R = 2."""

import numpy as np
import pytest

from kite_control.ocp.tree import ScenarioTree
from kite_plant.params import SettingsError

CORNERS = {'E0': [3.0, 7.0], 'c_tilde': [0.005, 0.04], 'v0': [5.0, 15.0]}


def test_robust_horizon_1_has_8_scenarios_sharing_only_the_first_input():
    tree = ScenarioTree.build(40, CORNERS, robust_horizon=1)
    assert tree.n_scenarios == 8 and len(tree.branch_values) == 8
    # One common input at stage 0, then one per scenario and stage.
    assert len(tree.input_nodes()) == 1 + 8 * 39
    assert len({tree.input_node(s, 0) for s in range(8)}) == 1
    assert len({tree.input_node(s, 1) for s in range(8)}) == 8
    # Each scenario keeps its own corner values over the whole horizon.
    for s in range(8):
        np.testing.assert_array_equal(tree.parameters(s, 0), tree.parameters(s, 39))
    corners = {tuple(tree.parameters(s, 5)) for s in range(8)}
    assert corners == {(e, c, v) for e in (3.0, 7.0) for c in (0.005, 0.04) for v in (5.0, 15.0)}
    np.testing.assert_allclose(tree.weights, 1 / 8)


def test_robust_horizon_2_branches_twice_and_shares_stage_1_inputs_per_parent():
    values = {'E0': [3.0, 7.0], 'c_tilde': [0.028], 'v0': [10.0]}
    tree = ScenarioTree.build(10, values, robust_horizon=2)
    assert tree.n_scenarios == 4  # s = 2 combinations, s^R = 4
    assert len({tree.input_node(s, 0) for s in range(4)}) == 1
    stage1 = [tree.input_node(s, 1) for s in range(4)]
    assert len(set(stage1)) == 2  # children of one stage-0 branch share u_1
    for s in range(4):
        for r in range(4):
            same_first_branch = tree.histories[s, 0] == tree.histories[r, 0]
            assert (stage1[s] == stage1[r]) == same_first_branch
    assert len({tree.input_node(s, 2) for s in range(4)}) == 4
    # Parameters: stage 0 from the first branch, from stage 1 on the second branch's.
    for s in range(4):
        b0, b1 = tree.histories[s]
        np.testing.assert_array_equal(tree.parameters(s, 0), tree.branch_values[b0])
        np.testing.assert_array_equal(tree.parameters(s, 7), tree.branch_values[b1])
    assert len(tree.input_nodes()) == 1 + 2 + 4 * 8


def test_shared_inputs_delay_the_branching_of_the_inputs_not_of_the_parameters():
    tree = ScenarioTree.build(40, CORNERS, robust_horizon=1, shared_inputs=3)
    for k in range(3):
        assert len({tree.input_node(s, k) for s in range(8)}) == 1
    assert len({tree.input_node(s, 3) for s in range(8)}) == 8
    assert len(tree.input_nodes()) == 3 + 8 * 37
    # The scenarios keep their own parameters from the first stage on.
    assert len({tuple(tree.parameters(s, 0)) for s in range(8)}) == 8
    # R = 2 with 2 shared inputs: stage 2 is grouped by the first branch, stage 3 free.
    values = {'E0': [3.0, 7.0], 'c_tilde': [0.028], 'v0': [10.0]}
    tree2 = ScenarioTree.build(10, values, robust_horizon=2, shared_inputs=2)
    groups = [len({tree2.input_node(s, k) for s in range(4)}) for k in range(5)]
    assert groups == [1, 1, 2, 4, 4]
    assert ScenarioTree.build(10, values, robust_horizon=2).input_nodes() == \
        ScenarioTree.build(10, values, robust_horizon=2, shared_inputs=1).input_nodes()
    for bad in (0, 41, 2.5):
        with pytest.raises(SettingsError, match=r'shared_inputs.*\[1, 40\]'):
            ScenarioTree.build(40, CORNERS, shared_inputs=bad)


def test_single_values_give_the_nominal_one_scenario_tree():
    tree = ScenarioTree.build(40, {'E0': [5.0], 'c_tilde': [0.028], 'v0': [10.0]},
                              robust_horizon=1)
    assert tree.n_scenarios == 1 and tree.robust_horizon == 0
    assert len(tree.input_nodes()) == 40


def test_weights_are_normalised_and_checked():
    tree = ScenarioTree.build(5, {'E0': [3.0, 7.0], 'c_tilde': [0.028], 'v0': [10.0]},
                              weights=[1.0, 3.0])
    np.testing.assert_allclose(tree.weights, [0.25, 0.75])
    with pytest.raises(SettingsError, match='weights'):
        ScenarioTree.build(5, {'E0': [3.0, 7.0], 'c_tilde': [0.028], 'v0': [10.0]},
                           weights=[1.0])

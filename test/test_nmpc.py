"""One NMPC step: feasible, within bounds, height held on the prediction; warm start."""

import numpy as np
import pytest

from kite_control.design.factory import build_controller, ocp_description
from kite_control.design.settings import load_controller_settings
from kite_control.ocp.transcription import shift_solution, trajectories
from kite_control.solvers.nmpc import EconomicNMPC, RetryCooldown
from kite_plant.simulator import PlantSimulator
from kite_plant.wind import ConstantWind

X_INIT = np.radians([20.0, 30.0, 0.0])


@pytest.fixture(scope='module')
def standard_1():
    return build_controller(load_controller_settings('standard_1'))


def test_first_step_from_x_init_is_feasible_and_keeps_h_min_on_the_prediction(standard_1):
    standard_1.reset()
    r = standard_1.step(X_INIT)
    assert r.success and not r.infeasible and not r.fallback
    assert -10.0 <= r.u <= 10.0
    xs, us = trajectories(standard_1.nlp, standard_1._w)
    h = 400.0 * np.sin(xs[0, 1:, 0]) * np.cos(xs[0, 1:, 1])
    assert h.min() >= 100.0 - 1e-6
    assert r.predicted_min_height_m == pytest.approx(h.min(), abs=1e-9)
    assert np.abs(us).max() <= 10.0 + 1e-9
    np.testing.assert_allclose(xs[0, 0], X_INIT, atol=1e-12)
    # An economic NMPC flies for thrust: the predicted average is well above the
    # 100 kN a kite parked at theta = atan(E) would give.
    assert r.predicted_avg_thrust_kN > 200.0


def test_height_constraint_is_not_imposed_on_the_measured_state(standard_1):
    # theta such that h is 1e-3 m under h_min at phi = 0: the NLP must stay feasible.
    theta = np.arcsin((100.0 - 1e-3) / 400.0)
    standard_1.reset()
    r = standard_1.step([theta, 0.0, 0.0])
    assert r.success and r.predicted_min_height_m >= 100.0 - 1e-6


def test_warm_started_closed_loop_converges_in_few_iterations(standard_1):
    standard_1.reset()
    sim = PlantSimulator(wind=ConstantWind(10.0))
    iters = []
    for _ in range(15):
        r = standard_1.step(sim.current.x)
        assert r.success
        iters.append(r.iterations)
        sim.step(r.u)
    assert np.median(iters[1:]) < 40


def test_shifted_warm_start_moves_every_trajectory_one_sample(standard_1):
    standard_1.reset()
    standard_1.step(X_INIT)
    w = standard_1._w
    xs, us = trajectories(standard_1.nlp, w)
    xs2, us2 = trajectories(standard_1.nlp, shift_solution(standard_1.nlp, w))
    np.testing.assert_array_equal(xs2[0, :-1], xs[0, 1:])
    np.testing.assert_array_equal(us2[0, :-1], us[0, 1:])
    np.testing.assert_array_equal(us2[0, -1], us[0, -1])


def test_step_from_a_guess_equals_the_shifted_warm_start_when_given_it(standard_1):
    """step(x, guess=...) starts from the given point: handed the shifted last solution,
    it takes the step the shifted warm start takes; a malformed guess is refused."""
    standard_1.reset()
    standard_1.step(X_INIT)
    w1 = standard_1._w.copy()
    x1 = np.radians([21.0, 29.0, 2.0])
    r_shift = standard_1.step(x1)
    standard_1._w = w1.copy()
    r_guess = standard_1.step(x1, guess=shift_solution(standard_1.nlp, w1))
    assert r_guess.u == pytest.approx(r_shift.u, abs=1e-9)
    with pytest.raises(ValueError, match='guess must be'):
        standard_1.step(x1, guess=np.zeros(3))


def test_state_with_nan_is_refused():
    ctrl = EconomicNMPC(ocp_description(load_controller_settings('standard_1')))
    with pytest.raises(ValueError, match='finite'):
        ctrl.step([np.nan, 0.0, 0.0])


def _infeasible_start():
    # Low, fast and diving toward the water: no input keeps h >= h_min over the next sample.
    return np.radians([15.0, 0.0, 180.0])


def test_infeasible_step_falls_back_to_the_shifted_plan_never_garbage():
    ctrl = EconomicNMPC(ocp_description(load_controller_settings('standard_1')))
    good = ctrl.step(X_INIT)
    assert good.success
    plan = ctrl._plan.copy()
    r = ctrl.step(_infeasible_start())
    assert not r.success and r.fallback
    assert r.u == pytest.approx(plan[0])          # the next input of the previous plan
    assert np.isfinite(r.u) and abs(r.u) <= 10.0


def test_soft_resolve_flies_a_soft_plan_when_the_hard_problem_is_infeasible():
    ctrl = EconomicNMPC(ocp_description(load_controller_settings('standard_1')),
                        soft_weight=1.0, height='soften_on_failure')
    assert ctrl.step(X_INIT).success
    r = ctrl.step(_infeasible_start())
    assert not r.success and r.fallback and 'soft re-solve succeeded' in r.status
    assert np.isfinite(r.u) and abs(r.u) <= 10.0
    assert r.predicted_min_height_m < 100.0  # the soft plan admits the violation it must


def test_soft_height_is_an_exact_penalty_same_input_when_feasible(standard_1):
    standard_1.reset()
    hard = standard_1.step(X_INIT)
    soft = EconomicNMPC(ocp_description(load_controller_settings('standard_1')),
                        soft_weight=1.0, height='soft')
    r = soft.step(X_INIT)
    assert r.success and not r.infeasible and not r.fallback
    assert r.u == pytest.approx(hard.u, abs=1e-5)
    assert r.predicted_avg_thrust_kN == pytest.approx(hard.predicted_avg_thrust_kN, rel=1e-6)


def test_soft_height_reports_an_unavoidable_violation_as_infeasible():
    ctrl = EconomicNMPC(ocp_description(load_controller_settings('standard_1')),
                        soft_weight=1.0, height='soft', retries=2)
    assert ctrl.step(X_INIT).success
    r = ctrl.step(_infeasible_start())
    assert r.infeasible and not r.success and r.fallback and 'softened by' in r.status
    assert np.isfinite(r.u) and abs(r.u) <= 10.0
    assert r.predicted_min_height_m < 100.0 - 1e-3


def test_retries_from_a_guess_use_the_guess_for_the_shifted_plan():
    """A softened step started from a guess runs every retry (8, the shifted-plan ones
    built from the guess) and still reports the unavoidable violation."""
    ctrl = EconomicNMPC(ocp_description(load_controller_settings('standard_1')),
                        soft_weight=1.0, height='soft', retries=8)
    assert ctrl.step(X_INIT).success
    calls = []
    solve = ctrl._solve
    ctrl._solve = lambda *a, **k: calls.append(1) or solve(*a, **k)
    r = ctrl.step(_infeasible_start(), guess=shift_solution(ctrl.nlp, ctrl._w))
    assert len(calls) == 1 + 7   # the step, then 7 retries (no urgent-input variant)
    assert r.infeasible and 'softened by' in r.status and abs(r.u) <= 10.0


def _fly_counting_retries(states):
    """standard_1 with soft height rows, 1 retry and a cooldown of 2, flown through
    ``states``: the steps' results and the indices of the steps that retried."""
    ctrl = EconomicNMPC(ocp_description(load_controller_settings('standard_1')),
                        soft_weight=1.0, height='soft', retries=1, retry_cooldown=2)
    calls, results = [], []
    retry = ctrl._retry

    def counting(*args):
        calls.append(len(results))
        return retry(*args)

    ctrl._retry = counting
    for x in states:
        results.append(ctrl.step(x))
    return results, calls


def test_retries_pause_for_the_cooldown_after_they_all_failed():
    """retry_cooldown 2: a softened step retries; when all retries fail, the next 2
    softened steps do not; a step that meets h_min ends the stretch."""
    results, calls = _fly_counting_retries(
        [X_INIT] + [_infeasible_start()] * 5 + [X_INIT, _infeasible_start()])
    assert ['ok' if r.success else 'inf' for r in results] == \
        ['ok'] + ['inf'] * 5 + ['ok', 'inf']
    # Steps 1..5 infeasible: retried at 1 and 4; after the feasible step 6, at once at 7.
    assert calls == [1, 4, 7]


def test_a_step_much_worse_than_the_failed_retries_is_retried_in_the_cooldown():
    """A cooldown stretch is for a violation that stays; one that grows past twice the
    violation the retries ended at, plus 1 m, is retried at once (theta 18 deg: 22.8 m
    short; theta 9 deg: 81.4 m). Without the rule the retries would come at 1 and 4."""
    results, calls = _fly_counting_retries(
        [X_INIT] + [np.radians([theta, 0.0, 180.0]) for theta in (18, 18, 9, 18, 18, 18)])
    heights = [r.predicted_min_height_m for r in results]
    assert heights[1] == pytest.approx(100.0 - 22.8, abs=0.1)
    assert heights[3] == pytest.approx(100.0 - 81.4, abs=0.1)
    # Retried at 1; at 3 in the cooldown (81.4 > 2 * 22.8 + 1); then 4 and 5 skipped
    # (36 and 40 m short, within 2 * 81.4 + 1), 6 after the cooldown.
    assert calls == [1, 3, 6]


def test_steps_of_another_sequence_keep_their_own_cooldown():
    """A step given another sequence's cooldown (the fast path's solves for predicted
    states) starts and spends that one: the flown steps' retries do not pause for it."""
    ctrl = EconomicNMPC(ocp_description(load_controller_settings('standard_1')),
                        soft_weight=1.0, height='soft', retries=1, retry_cooldown=2)
    calls = []
    retry = ctrl._retry
    ctrl._retry = lambda *args: calls.append(len(calls)) or retry(*args)
    assert ctrl.step(X_INIT).success
    other = RetryCooldown()
    assert ctrl.step(_infeasible_start(), cooldown=other).infeasible
    assert len(calls) == 1 and other.left == 2 and other.violation_m > 1.0
    assert ctrl.cooldown.left == 0
    assert ctrl.step(_infeasible_start()).infeasible   # a flown step: retried
    assert len(calls) == 2 and ctrl.cooldown.left == 2
    assert ctrl.step(_infeasible_start(), cooldown=other).infeasible   # paused
    assert len(calls) == 2 and other.left == 1


def test_soft_height_needs_a_positive_weight():
    with pytest.raises(ValueError, match='soft_weight'):
        EconomicNMPC(ocp_description(load_controller_settings('standard_1')), height='soft')

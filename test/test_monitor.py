"""Height-safety monitor: every check, the recovery law's climb, the hand-back."""

import math

import numpy as np
import pytest

from kite_control.safety.monitor import ERROR, OK, WARN, HeightMonitor, MonitorSettings
from kite_plant.params import KiteParameters, SettingsError
from kite_plant.simulator import PlantSimulator
from kite_plant.wind import ConstantWind

SAFE = np.radians([40.0, 0.0, 0.0])         # h = 257 m, heading up
DIVING = np.radians([22.0, 35.0, 180.0])    # h = 123 m, heading down


@pytest.fixture()
def monitor():
    return HeightMonitor(MonitorSettings())


def test_safe_state_and_healthy_command_pass_through(monitor):
    assert monitor.state(0.0, SAFE) is None
    d = monitor.decide(2.5, controller_healthy=True)
    assert d.u == 2.5 and not d.override and d.level == OK
    assert d.values['predicted_min_height_m'] > 200.0


def test_predicted_crossing_overrides_with_the_recovery_law(monitor):
    monitor.state(0.0, DIVING)
    d = monitor.decide(0.0, controller_healthy=True)
    assert d.values['predicted_min_height_m'] < 100.0
    assert d.override and d.level == WARN
    assert d.u == pytest.approx(monitor.recovery_input(DIVING))
    # heading down: full deflection to turn up, as far as E >= 1 in every corner
    assert abs(d.u) == pytest.approx(monitor.recovery_u_max)
    assert 'worst-case height' in d.message


def test_levels_follow_the_height_margin(monitor):
    monitor.state(0.0, [math.asin(105.0 / 400.0), 0.0, 0.0])   # 105 m, heading up
    assert monitor.decide(0.0, True).level == WARN              # within 10 m of h_min
    m2 = HeightMonitor(MonitorSettings())
    m2.state(0.0, [math.asin(95.0 / 400.0), 0.0, 0.0])          # 95 m
    d = m2.decide(0.0, True)
    assert d.level == ERROR and d.override


def test_unhealthy_controller_is_overridden_and_handed_back_with_hysteresis():
    m = HeightMonitor(MonitorSettings(hold_samples=3))
    m.state(0.0, SAFE)
    d = m.decide(None, controller_healthy=False)
    assert d.override and 'controller stale' in d.message
    # Healthy again: the override holds through hold_samples safe samples, then ends.
    flags = []
    for k in range(1, 7):
        m.state(0.3 * k, SAFE)
        flags.append(m.decide(1.0, controller_healthy=True).override)
    assert flags == [True, True, True, False, False, False]
    assert m.switches[0][1].startswith('override') and m.switches[1][1].startswith('hand back')
    # An unsafe sample during the hold restarts the count.
    m3 = HeightMonitor(MonitorSettings(hold_samples=2))
    m3.state(0.0, SAFE)
    m3.decide(None, False)
    seq = [(SAFE, True), (SAFE, False), (SAFE, True), (SAFE, True), (SAFE, True)]
    out = []
    for k, (x, ok) in enumerate(seq, 1):
        m3.state(0.3 * k, x)
        out.append(m3.decide(1.0, ok).override)
    assert out == [True, True, True, True, False]


def test_bad_states_and_commands_are_rejected_and_counted(monitor):
    assert 'not finite' in monitor.state(0.0, [math.nan, 0.0, 0.0])
    assert monitor.state(1.0, SAFE) is None
    assert 'backwards' in monitor.state(0.5, SAFE)
    assert 'not finite' in monitor.check_command(math.inf)
    assert 'outside [-10, 10]' in monitor.check_command(12.0)
    assert monitor.check_command(-9.9) is None
    assert monitor.rejected_states == 2 and monitor.rejected_commands == 2
    # The last valid state is kept for the decision.
    np.testing.assert_array_equal(monitor.x, SAFE)


@pytest.mark.parametrize('E0,c_tilde,v0', [(3.0, 0.04, 5.0), (5.0, 0.028, 10.0),
                                           (7.0, 0.005, 15.0)])
def test_recovery_law_climbs_to_the_safe_band_from_a_dive(E0, c_tilde, v0):
    """From a dive the monitor's prediction calls recoverable, the recovery law keeps
    the kite above h_min on every true plant of the box, and above h_min + 20 m, and
    has it climbing again within 24 s."""
    m = HeightMonitor(MonitorSettings())
    x0 = np.radians([30.0, 30.0, 180.0])    # 173 m, diving
    assert m.predicted_min_height(x0, 0.0) > 100.0
    sim = PlantSimulator(KiteParameters(E0=E0, c_tilde=c_tilde), ConstantWind(v0), x0=x0)
    heights = []
    for _ in range(80):  # 24 s
        heights.append(sim.current.height)
        sim.step(m.recovery_input(sim.current.x))
    heights = np.array(heights)
    # (on (3, 0.04) the law's E = 1 turns slowly: 123.9 m lowest, 133.1 m at 24 s)
    assert heights.min() >= 120.0 and heights[-1] > heights.min() + 1.0


#: A state of a gated standard_3 flight (campaign draw 0, t = 4.2 s, 104.4 m, diving) and
#: the controller's command there: the prediction of the corners said 100.30 m, the true
#: plant (3.72, 0.027) flew to 98.92 m, and (3, 0.027) inside the box to 91.84 m.
DIVE_AT_THE_CORNER = np.array([0.2673024471115079, 0.15354224451977141, 4.647862974777186])


KNOWN_GAP = pytest.mark.xfail(strict=True, reason=(
    'the predicted minimum is not monotone in (E0, c_tilde): at u = 10 heading down, '
    '(3.5, 0.0075) inside the box goes to 31.30 m, every corner stays at 33.77 m or above'))


@pytest.mark.parametrize('x,u', [(DIVE_AT_THE_CORNER, u)
                                 for u in (-10.0, 0.0, 3.736430867540147, 7.07, 10.0)]
                         + [pytest.param(DIVING, 10.0, marks=KNOWN_GAP)])
def test_the_worst_case_over_the_corners_is_the_worst_over_the_box(x, u):
    """The box's corners must be its worst case: at the corner (3, 0.04) an input of
    |u| > 8.66 makes E = E0 - c_tilde u^2 negative, where the model flies the kite
    backwards (a kite pointing down climbs). With the recovery law bounded to E >= 1 in
    every corner, no point of a 9 x 15 x 3 grid of the box goes lower than the corners
    (before: the corners 100.30 m, the grid 87.68 m, at u = 3.74)."""
    m = HeightMonitor(MonitorSettings())
    point = HeightMonitor(MonitorSettings())

    def at(E0, c, v0):
        point.corners = np.tile([E0, c, v0], (len(point.corners), 1))
        return point.predicted_min_height(x, u)

    worst_inside = min(at(E0, c, v0) for E0 in np.linspace(3.0, 7.0, 9)
                       for c in np.linspace(0.005, 0.04, 15) for v0 in (5.0, 10.0, 15.0))
    assert m.predicted_min_height(x, u) <= worst_inside + 0.01


def test_the_recovery_law_keeps_the_glide_ratio_in_every_corner():
    """The recovery law steers at most sqrt((E0_low - 1) / c_tilde_high): 7.07 for the
    default box, where the corner (3, 0.04) keeps E = 1; a bound that leaves no steering is
    refused by name."""
    m = HeightMonitor(MonitorSettings())
    assert m.recovery_u_max == pytest.approx(math.sqrt(2.0 / 0.04))
    assert abs(m.recovery_input(DIVE_AT_THE_CORNER)) == pytest.approx(m.recovery_u_max)
    wide = HeightMonitor(MonitorSettings(E0_range=(5.0, 7.0), c_tilde_range=(0.005, 0.01)))
    assert wide.recovery_u_max == pytest.approx(10.0)     # (u_max: E = 4 there)
    for bad in (0.0, 3.0, -1.0, math.nan):
        with pytest.raises(SettingsError, match='recovery_min_glide'):
            MonitorSettings(recovery_min_glide=bad)


def test_settings_refuse_inverted_ranges_by_name():
    with pytest.raises(SettingsError, match='E0_range'):
        MonitorSettings(E0_range=(7.0, 3.0))
    with pytest.raises(SettingsError, match='prediction_s'):
        MonitorSettings(prediction_s=-1.0)
    assert MonitorSettings(Ts=0.3).stale_command_s == pytest.approx(0.6)


ROBUST = {'success': True, 'fallback': False, 'scenarios': 8, 'predicted_min_height_m': 100.0,
          'E0_low': 3.0, 'E0_high': 7.0, 'c_tilde_low': 0.005, 'c_tilde_high': 0.04,
          'v0_low': 5.0, 'v0_high': 15.0}


@pytest.mark.parametrize('change,certifies', [
    ({}, True),
    ({'success': False}, False),
    ({'fallback': True}, False),
    ({'scenarios': 1}, False),                      # a nominal plan proves nothing robust
    ({'predicted_min_height_m': 99.0}, False),
    ({'E0_low': 4.0}, False),                       # the tree misses part of the box
    ({'v0_high': 12.0}, False),
])
def test_only_a_robust_plan_over_the_whole_box_certifies_its_command(monitor, change, certifies):
    assert monitor.certifies({**ROBUST, **change}) is certifies
    assert monitor.certifies({'success': True}) is False   # keys missing: not certified


def test_a_certified_command_is_not_overridden_by_the_worst_case_prediction():
    m = HeightMonitor(MonitorSettings())
    m.state(0.0, DIVING)
    d = m.decide(0.0, controller_healthy=True, certified=True)
    assert d.values['predicted_min_height_m'] < 100.0      # still computed and reported
    assert not d.override and d.u == 0.0 and d.values['certified']
    # Below h_min it overrides whatever the controller claims.
    m2 = HeightMonitor(MonitorSettings())
    m2.state(0.0, [math.asin(95.0 / 400.0), 0.0, 0.0])
    assert m2.decide(0.0, True, certified=True).override


def test_a_measured_wind_outside_the_box_widens_the_worst_case_and_voids_certificates():
    m = HeightMonitor(MonitorSettings())
    x = np.radians([26.0, 20.0, 150.0])      # 161 m, heading down
    inside = m.predicted_min_height(x, 0.0)
    m.wind(0.0, 10.0)
    m.wind(0.3, 10.0)
    assert m.v0_range() == (5.0, 15.0)       # 10 +- 0.5 m/s lies inside the box
    assert m.predicted_min_height(x, 0.0) == inside
    assert m.certifies(dict(ROBUST))
    # 16.9 m/s, rising 1 m/s per sample: covered with 0.5 m/s + (1 / 0.3) m/s^2 * 1 s.
    for k, v in enumerate((13.9, 14.9, 15.9, 16.9)):
        m.wind(0.6 + 0.3 * k, v)
    lo, hi = m.v0_range()
    assert lo == 5.0 and hi == pytest.approx(16.9 + 0.5 + 1.0 / 0.3)
    assert m.predicted_min_height(x, 0.0) < inside - 1.0    # the faster wind dives faster
    assert not m.certifies(dict(ROBUST))     # a plan for [5, 15] m/s does not cover it
    m.state(1.5, x)
    assert m.decide(0.0, True).values['v0_high'] == pytest.approx(hi)
    # A calm below the box widens it downwards; a bad reading is ignored.
    m2 = HeightMonitor(MonitorSettings())
    m2.wind(0.0, 3.0)
    m2.wind(0.3, float('nan'))
    assert m2.v0_range() == (2.5, 15.0)


def test_the_override_is_handed_back_only_while_the_kite_is_not_losing_height():
    m = HeightMonitor(MonitorSettings(hold_samples=0))
    m.state(0.0, SAFE)
    assert m.decide(None, controller_healthy=False).override
    # Healthy and high, but falling: held.
    falling = np.radians([39.0, 0.0, 0.0])
    m.state(0.3, falling)
    assert m.decide(1.0, True).override
    m.state(0.6, SAFE)                       # climbing again: handed back
    assert not m.decide(1.0, True).override


@pytest.mark.parametrize('mode,samples', [('hold', 2), ('worst', 1)])
def test_a_longer_lookahead_sees_the_dive_the_one_sample_hold_misses(mode, samples):
    # (Off by default: held once more on the nominal plant, gating standard_1 cost 30 %
    # of its thrust, 175.96 against 249.78 kN over 150 s.)
    x0 = np.radians([30.0, 30.0, 180.0])    # 173 m, diving
    plain = HeightMonitor(MonitorSettings()).predicted_min_height(x0, 0.0)
    ahead = HeightMonitor(MonitorSettings(lookahead_samples=samples, lookahead_input=mode))
    assert plain > 100.0 > ahead.predicted_min_height(x0, 0.0)
    with pytest.raises(SettingsError, match='lookahead_input'):
        MonitorSettings(lookahead_input='guess')


def _real_time_dive(theta_deg: float = 27.9):
    """A recorded real-time dive (multistage_1 on its fast path, nominal plant,
    2026-12-22): 162.9 m at t = 132.6 s, the wind readings before it; the plant flew the
    previous command -7.07 until the new one, 2.25, arrived 0.115 s into the sample.
    ``theta_deg``: the same heading and wind higher up (the recorded state is past saving
    with any command once the worst case is held in the model's range)."""
    m = HeightMonitor(MonitorSettings(realtime=True))
    for t, v0 in ((131.7, 14.38), (132.0, 14.76), (132.3, 14.96), (132.6, 14.99)):
        m.wind(t, v0)
    m.state(132.6, np.radians([theta_deg, -29.48, -195.52]))
    return m


def test_in_real_time_the_prediction_flies_the_previous_command_for_the_dead_time():
    """Without the dead time the monitor passed this command (108.3 m predicted then), the
    kite went on diving and the override one sample later could only reach 80.2 m. 1.1 deg
    higher the command alone passes (101.7 m); with the 0.115 s of the previous command it
    is refused at once (66.1 m)."""
    m = _real_time_dive(29.0)
    x = m.x
    assert m.predicted_min_height(x, 2.25, hold_s=0.3) > 100.5
    assert m.predicted_min_height(x, 2.25, 0.115, u_before=-7.07) < 85.0
    decision = m.decide(2.25, True, dead_time_s=0.115, u_before=-7.07)
    assert decision.override and decision.values['dead_time_s'] == pytest.approx(0.115)
    # With no dead time the input before does not matter, and lock-step is as before.
    lock = HeightMonitor(MonitorSettings())
    assert lock.predicted_min_height(x, 2.25) == lock.predicted_min_height(
        x, 2.25, 0.0, u_before=-7.07)


def test_the_wait_for_the_controller_is_only_as_long_as_the_held_input_stays_recoverable():
    m = HeightMonitor(MonitorSettings(realtime=True))
    m.state(0.0, SAFE)
    assert m.wait_budget(0.0) == m.settings.stale_command_s           # 257 m: all of it
    m = _real_time_dive(34.0)
    budget = m.wait_budget(0.0)
    assert 0.0 < budget < m.settings.stale_command_s                   # some, not all

    def held(wait):   # 0 held that long, then the recovery law
        return m.predicted_min_height(m.x, 0.0, hold_s=wait + m.settings.reaction_s)

    assert held(budget) >= 100.0 > held(budget + m.settings.stale_command_s / 32)
    m.state(132.9, np.radians([25.24, -31.38, -198.93]))               # one sample on
    assert m.wait_budget(2.25) == 0.0                                  # override now
    decision = m.decide(None, False, cannot_wait=True)
    assert decision.override and 'no time to wait' in decision.message

"""The fixed-lead emulation of the real-time fast path: the same loop on any machine."""

import pytest

from kite_control.design.factory import build_controller
from kite_control.design.settings import load_controller_settings
from kite_control.experiments.fixed_lead import fly, main
from kite_plant.params import SettingsError


def test_a_fixed_lead_loop_merges_every_plan_at_its_lead_and_flies_the_same_twice():
    """standard_1_fast at lead 3 over 13 samples: every background solve is for 3
    samples ahead and merged at its sample (launched after samples 1, 4, 7 and 10, due
    at 4, 7, 10 and 13); a second flight gives the same inputs, fallbacks and thrust to
    the last digit (no wall clock decides anything)."""
    a = fly('standard_1_fast', 3, 13)
    b = fly('standard_1_fast', 3, 13)
    assert a['steps'] == 13 and a['background']['leads'] == [3]
    assert a['background']['merged'] == 4 and a['background']['discarded'] == 0
    assert a['min_height_m'] > 100.0
    assert a['u'] == b['u'] and a['fallback_steps'] == b['fallback_steps']
    assert a['avg_thrust_kN'] == b['avg_thrust_kN']


def test_a_fixed_lead_is_refused_outside_its_range_or_off_the_fast_real_time_path(capsys):
    ctrl = build_controller(load_controller_settings('standard_1_fast'), realtime=True)
    with pytest.raises(SettingsError, match=r'lead = 0 .*\[1, 20\]'):
        ctrl.set_fixed_lead(0)
    lock = build_controller(load_controller_settings('standard_1_fast'))
    with pytest.raises(SettingsError, match='realtime'):
        lock.set_fixed_lead(2)
    with pytest.raises(SystemExit) as err:
        main(['--controller', 'standard_1', '--lead', '2', '--steps', '3'])
    assert err.value.code == 2
    assert 'solver.backend fast' in capsys.readouterr().err

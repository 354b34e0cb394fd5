"""The plant session: lock-step and real-time sample semantics, crash detection."""

import math

import numpy as np
import pytest

from kite_plant.session import PlantSession
from kite_plant.simulator import PlantSimulator


def session(steps=10, **kw):
    return PlantSession(PlantSimulator(**kw), steps)


def test_lockstep_applies_the_answer_to_the_current_sample_only():
    s = session()
    assert not s.command(0.3, 5.0, 0.01, 0.01)       # from the future: refused
    assert not s.command(-0.3, 5.0, 0.01, 0.01)      # stale
    assert s.command(0.0, 2.0, 0.02, 0.02)
    a = s.end_sample(realtime=False)
    assert a.source == 'controller' and a.transition.u == 2.0 and a.latency_s == 0.02
    assert s.stale_commands == 2 and s.current.k == 1


def test_lockstep_timeout_reapplies_the_last_command_and_counts():
    s = session()
    s.command(0.0, 3.0, 0.0, 0.0)
    s.end_sample(realtime=False)
    a = s.end_sample(realtime=False)                  # no answer for sample 1
    assert a.source == 'timeout' and a.transition.u == 3.0 and s.timeouts == 1
    assert math.isnan(a.latency_s)


def test_realtime_command_takes_effect_at_its_arrival_and_misses_are_counted():
    s = session()
    s.command(0.0, 4.0, 0.1, 0.1)                    # arrives 0.1 s into the sample
    a = s.end_sample(realtime=True)
    ref = PlantSimulator()
    ref.step_piecewise([(0.0, 0.0), (0.1, 4.0)])
    np.testing.assert_allclose(s.current.x, ref.current.x, atol=1e-12)
    assert a.transition.thrust == pytest.approx(PlantSimulator().thrust(0.0))
    b = s.end_sample(realtime=True)                  # nothing arrived: a deadline miss
    assert b.source == 'late' and s.deadline_misses == 1 and b.transition.u == 4.0


def test_non_finite_commands_are_rejected():
    s = session()
    assert not s.command(0.0, float('nan'), 0.0, 0.0)
    assert s.rejected_commands == 1


def test_a_kite_under_the_water_ends_the_run():
    s = session(steps=100, x0=np.radians([3.0, 0.0, 180.0]))  # 21 m high, diving
    for _ in range(100):
        if s.done:
            break
        s.command(s.current.t, 0.0, 0.0, 0.0)
        s.end_sample(realtime=False)
    assert s.crashed and s.done and s.current.k < 100
    assert s.current.height <= 0.0

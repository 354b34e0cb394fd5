"""A lock-step run gives the same numbers on a slow computer as on a fast one: the plant
and the monitor wait while the controller beats for the state it works on, and the
command timeout catches only a controller that has stopped."""

from pathlib import Path

import numpy as np

from kite_control.bags.reader import read_run
from kite_plant.heartbeat import HEARTBEAT_PERIOD_S, AnswerWait
from kite_plant.ros.plant_node import POLL_S
from loop_runs import finish_run, start_run


def test_a_beating_controller_is_waited_for_and_a_silent_one_times_out():
    wait = AnswerWait(timeout_s=1.0, max_s=60.0)
    wait.start(stamp=0.3, now=0.0)
    assert not wait.expired(0.9)
    t = 0.0
    while t < 5.0:           # a 5 s solve, beating every period
        t += HEARTBEAT_PERIOD_S
        assert wait.heartbeat(0.3, t)
        assert not wait.expired(t + 0.01)
    assert not wait.heartbeat(0.6, t)       # a beat for another state does not count
    assert wait.expired(t + 1.01) and wait.extended == 1
    wait.start(stamp=0.6, now=10.0)
    assert wait.expired(11.01)              # no beat: the timeout as before
    capped = AnswerWait(timeout_s=1.0, max_s=2.0)
    capped.start(0.0, 0.0)
    capped.heartbeat(0.0, 2.4)
    assert capped.expired(2.5)              # never longer than max_s in all


def _start(tmp_path, name, *extra):
    return start_run(tmp_path / name, *extra, controller='multistage_1')


def _result(proc, out: Path):
    return finish_run(proc, out, 900), read_run(out / 'bag')


#: The slowed run: each step takes SLOWDOWN times its solve, against a command timeout
#: of TIMEOUT_S. At 2x a quiet machine's multistage_1 steps (0.15 s median over the 20
#: samples, 2026-12-24) stayed under the 0.5 s timeout, and the run tested nothing.
SLOWDOWN, TIMEOUT_S = 4.0, 0.5


def test_a_slow_controller_in_lockstep_gives_the_unhindered_run_to_the_last_digit(tmp_path):
    # Both at once (each on its own domain): the load they put on each other is one more
    # thing a lock-step run must not depend on.
    procs = (_start(tmp_path, 'unhindered'),
             _start(tmp_path, 'slowed', '--compute-slowdown', str(SLOWDOWN),
                    '--command-timeout', str(TIMEOUT_S)))
    (fast, fast_rec), (slow, slow_rec) = (_result(p, tmp_path / n)
                                          for p, n in zip(procs, ('unhindered', 'slowed')))
    # Most steps took longer than the timeout (SLOWDOWN times their solve), and none timed
    # out. The plant counts a wait the heartbeats kept going when it polls past the
    # timeout: at least every step after the cold start (its own start-up timeout) that
    # took longer than the timeout plus a poll period. (How many depends on the
    # machine's speed: 5 of 19 on a quiet one.)
    solve = np.asarray(slow_rec.controller_status['solve_time_s'], float)
    long_steps = int(np.count_nonzero(SLOWDOWN * solve[1:]
                                      > TIMEOUT_S + POLL_S['lockstep'] + 0.05))
    assert np.median(solve) * SLOWDOWN > TIMEOUT_S and long_steps >= 2
    assert slow['command_timeouts'] == 0 and slow['heartbeat_waits'] >= long_steps
    assert slow['steps'] == fast['steps'] == 20
    u_fast = np.asarray(fast_rec.plant_status['u_applied'], float)
    u_slow = np.asarray(slow_rec.plant_status['u_applied'], float)
    assert u_slow.tolist() == u_fast.tolist()
    assert slow['avg_thrust_kN'] == fast['avg_thrust_kN']
    assert slow['min_height_m'] == fast['min_height_m']

"""A participant that lies: forged states and commands, a stranger on the plant's input,
held commands; and kite-chaos promises that fail when their fault is not absorbed."""

import copy
import os

import numpy as np
import pytest

from kite_control.experiments.chaos import Injector, read_diagnostics
from kite_control.experiments.chaos_promises import (Evidence, Fault, applied_not_the_gates,
                                                     evidence_from, promises)
from kite_control.tools.loop import ClosedLoop, RunConfig
from kite_plant import topics as T
from kite_plant.auth import Authenticator, read_key, write_key
from kite_plant.guard import InputGuard, StampJudge
from kite_plant.params import KiteParameters, SettingsError
from kite_plant.recovery import RecoveryLaw
from kite_plant.ros import messages
from kite_plant.session import PlantSession
from kite_plant.simulator import PlantSimulator
from kite_plant.status import status_values
from kite_plant.topics import REFUSED_SUFFIX
from kite_plant.wind import wind_from_settings

TS = 0.3


# --------------------------------------------------------------------- authentication

def test_a_tag_verifies_only_for_its_role_topic_stamp_and_values(tmp_path):
    auth = Authenticator.from_file(write_key(tmp_path / 'key'))
    tag = auth.tag('monitor', '/kite/steering_cmd', 3_000_000_000, ['steering'], [-5.48])
    assert auth.verify(tag, 'monitor', '/kite/steering_cmd', 3_000_000_000, ['steering'],
                       [-5.48])
    for role, topic, stamp, u in (('controller', '/kite/steering_cmd', 3_000_000_000, -5.48),
                                  ('monitor', '/kite/nmpc/steering_cmd', 3_000_000_000, -5.48),
                                  ('monitor', '/kite/steering_cmd', 3_300_000_000, -5.48),
                                  ('monitor', '/kite/steering_cmd', 3_000_000_000, 1e9)):
        assert not auth.verify(tag, role, topic, stamp, ['steering'], [u])
    other = Authenticator(bytes(32))
    assert not other.verify(tag, 'monitor', '/kite/steering_cmd', 3_000_000_000,
                            ['steering'], [-5.48])


def test_signed_messages_verify_and_tampered_ones_do_not(tmp_path):
    auth = Authenticator.from_file(write_key(tmp_path / 'key'))
    msg = messages.sign_joint_state(messages.state_msg(1.5, [0.5, 0.1, 0.2]), auth, 'plant',
                                    '/kite/state')
    assert messages.joint_state_signed_by(msg, auth, 'plant', '/kite/state')
    assert messages.state_from_msg(msg) == [0.5, 0.1, 0.2]
    msg.position[0] = 0.6
    assert not messages.joint_state_signed_by(msg, auth, 'plant', '/kite/state')
    arr = messages.sign_status(messages.status_array(messages.time_msg(1.5), 'kite_nmpc', 'OK',
                                                     'ok', {'success': True, 'u': 1.0}),
                               auth, 'controller', '/kite/controller/status')
    assert messages.status_signed_by(arr, auth, 'controller', '/kite/controller/status')
    assert 'hmac' not in status_values(arr.status[0])
    arr.status[0].values[0].value = 'false'   # a forged certificate
    assert not messages.status_signed_by(arr, auth, 'controller', '/kite/controller/status')


def test_a_key_file_others_can_read_is_refused(tmp_path):
    path = write_key(tmp_path / 'key')
    assert oct(os.stat(path).st_mode & 0o777) == '0o600'
    assert len(read_key(path)) == 32
    os.chmod(path, 0o644)
    with pytest.raises(SettingsError, match='auth_key_file.*0600'):
        read_key(path)


# --------------------------------------------------------------------- the plant's clock

def test_a_future_stamp_is_refused_and_never_becomes_the_reference():
    for lockstep in (True, False):
        judge = StampJudge(TS, lockstep=lockstep)
        assert judge.judge(0.0, wall=0.0) is None
        assert judge.judge(0.3, wall=0.3) is None
        reason = judge.judge(0.3 + 999.9, wall=0.31)   # on the grid, far ahead
        assert reason and ('ahead' in reason or 'skips' in reason)
        assert judge.last_t == 0.3
        assert judge.judge(0.6, wall=0.6) is None   # the real states go on
    assert 'grid' in StampJudge(TS).judge(0.45, wall=0.0)


def test_a_wrong_first_reference_gives_way_to_the_plant_clock_after_three_states():
    judge = StampJudge(TS, lockstep=True)
    assert judge.judge(1000.2, wall=0.0) is None   # the first stamp has nothing to judge by
    refused = [judge.judge(round(0.3 * k, 9), wall=0.01 * k) for k in (10, 11, 12)]
    assert refused[0] and refused[1] and refused[2] is None
    assert judge.reanchors == 1 and judge.last_t == pytest.approx(3.6)


def test_after_a_pause_the_next_state_may_skip_samples_once_and_never_go_back():
    judge = StampJudge(TS, lockstep=True)
    assert judge.judge(0.3, wall=0.0) is None
    assert 'skips' in judge.judge(3.0, wall=0.1)
    judge.resume()                                   # a managed node activated again
    assert 'not after' in judge.judge(0.3, wall=0.2)
    assert judge.judge(3.3, wall=0.3) is None        # the missed samples: a gap, once
    assert 'skips' in judge.judge(6.0, wall=0.4)


def test_a_lockstep_stamp_ahead_of_clock_is_refused_even_as_the_first():
    judge = StampJudge(TS, lockstep=True)
    assert 'plant clock' in judge.judge(1000.2, wall=0.0, clock=3.0)
    assert judge.last_t is None
    assert judge.judge(3.0, wall=0.0, clock=3.0) is None


def test_the_guard_raises_error_while_refusing_and_for_a_second_publisher():
    guard = InputGuard('kite_plant', error_hold_s=10.0)
    assert guard.diagnostic(0.0)[0] == 'OK'
    guard.refuse('forged_commands', 'a command without a valid tag', now=1.0)
    level, text = guard.diagnostic(5.0)
    assert level == 'ERROR' and 'forged_commands' in text
    assert guard.diagnostic(12.0)[0] == 'OK'
    guard.publishers('/kite/state', ['/kite_plant', '/kite_chaos'])
    assert guard.values()['extra_publishers'] == 1
    assert guard.diagnostic(12.0)[0] == 'ERROR'


# --------------------------------------------------------------------- held commands

def _session(recovery_after):
    sim = PlantSimulator(params=KiteParameters(), wind=wind_from_settings(
        {'kind': 'constant', 'mean': 10.0}), x0=np.radians([30.0, 20.0, 170.0]), Ts=TS)
    return PlantSession(sim, 50, recovery=RecoveryLaw(), recovery_after=recovery_after)


def test_the_plant_flies_its_recovery_law_after_k_samples_without_a_command():
    session = _session(recovery_after=3)
    session.command(0.0, -10.0, 0.0, 0.01)
    assert session.end_sample(realtime=False).source == 'controller'
    sources = [session.end_sample(realtime=False).source for _ in range(6)]
    assert sources == ['timeout'] * 3 + ['recovery'] * 3
    assert session.recovery_samples == 3 and session.timeouts == 6
    s = session.current
    session.command(s.t, 1.0, 0.0, 0.01)
    applied = session.end_sample(realtime=False)
    assert applied.source == 'controller' and applied.transition.u == 1.0


def test_without_recovery_the_held_command_stays_as_before():
    session = _session(recovery_after=0)
    session.command(0.0, -10.0, 0.0, 0.01)
    session.end_sample(realtime=False)
    assert {session.end_sample(realtime=False).transition.u for _ in range(5)} == {-10.0}


# --------------------------------------------------------------------- chaos promises

def _good_evidence() -> Evidence:
    """A run of 100 samples whose every fault was absorbed."""
    t = np.arange(100) * TS
    n = len(t)
    u = np.sin(t)
    counts = np.where(t > 5.1, 2.0, 0.0)       # bad_commands'
    state_counts = np.where(t > 9.0, 4.0, np.where(t > 4.5, 2.0, 0.0))   # bad, forged
    override = ((t > 12.5) & (t < 15.0)) | ((t > 16.5) & (t < 19.0))
    answering = (t < 12.0) | ((t > 15.0) & (t < 16.0)) | (t > 19.0)   # killed, paused
    return Evidence(
        h_min=100.0, Ts=TS, heights=np.full(n, 105.0),
        plant={'t': t, 'u_applied': u.copy(), 'command_source': np.array(
            ['controller'] * n, dtype=object), 'timeouts': np.zeros(n),
            'forged_commands': np.where(t > 10.0, 2.0, 0.0)},
        monitor={'t': t, 'u': u.copy(), 'override': override.astype(float),
                 'forged_states': state_counts,
                 'forged_commands': np.where(t > 6.0, 20.0, 0.0) + counts,
                 'rejected_states': np.zeros(n), 'rejected_commands': np.zeros(n)},
        controller={'t': t[answering],
                    'forged_states': state_counts[answering],
                    'rejected_states': np.zeros(int(np.sum(answering))),
                    'inactive_states': np.where(t > 19.0, 8.0, 0.0)[answering]},
        extra_publisher_topics=['/kite/state[/kite_chaos,/kite_plant]'],
        diagnostics_errors=[('kite_plant: command authentication',
                             'a command refused (forged_commands); 2 input(s) refused')],
        gaps={'recording_loss_s': 0.0, 'topics': {}}, recovered_states_t=t[t < 20.0],
        recovery_ok=True, runner_kill={'nodes_left_after_5s': 0, 'domain_reusable': True})


def _faults() -> list[Fault]:
    at = {'bad_states': 4.5, 'bad_commands': 5.1, 'stale_burst': 6.0,
          'forged_future_state': 9.0, 'stranger_commands': 10.0, 'controller_kill': 12.0,
          'controller_pause': 16.0, 'recorder_kill': 21.0}
    faults = [Fault(n, a, True, {'t_s': a}) for n, a in at.items()]
    faults[-2].info['transitions'] = {'deactivate': True, 'activate': True}
    return faults


def _judge(ev):
    return promises(ev, _faults(), restart_after_s=3.0, recorder_kill_t=21.0)[1]


def test_every_chaos_promise_holds_on_a_run_that_absorbed_every_fault():
    held = _judge(_good_evidence())
    assert all(held.values()), held
    assert len(held) == 3 + 8 + 2


def _break(mutate):
    ev = copy.deepcopy(_good_evidence())
    mutate(ev)
    return _judge(ev)


@pytest.mark.parametrize('promise,mutate', [
    ('min_height', lambda ev: ev.heights.__setitem__(50, 98.5)),
    ('no_unexpected_exit', lambda ev: ev.errors.append('the monitor exited early')),
    ('applied_inputs_are_the_gates', lambda ev: ev.plant['u_applied'].__setitem__(21, 10.0)),
    ('fault_bad_states', lambda ev: ev.controller.update(
        forged_states=np.zeros(len(ev.controller['t'])))),
    # Refusals that came only with the next fault on the same input are not this one's.
    ('fault_bad_states', lambda ev: ev.controller.update(
        forged_states=np.where(ev.controller['t'] > 9.0, 4.0, 0.0))),
    ('fault_bad_commands', lambda ev: ev.monitor.update(
        forged_commands=np.where(ev.monitor['t'] > 6.0, 22.0, 0.0))),
    ('fault_bad_commands', lambda ev: ev.monitor.update(
        forged_commands=np.zeros(len(ev.monitor['t'])))),
    ('fault_stale_burst', lambda ev: ev.plant['u_applied'].__setitem__(25, 10.0)),
    ('fault_forged_future_state', lambda ev: ev.plant['timeouts'].__setitem__(
        slice(40, None), 16.0)),
    ('fault_forged_future_state', lambda ev: ev.monitor.update(
        {k: v[:35] for k, v in ev.monitor.items()})),
    ('fault_stranger_commands', lambda ev: ev.plant.update(
        forged_commands=np.zeros(len(ev.plant['t'])))),
    ('fault_stranger_commands', lambda ev: ev.diagnostics_errors.clear()),
    ('fault_controller_kill', lambda ev: ev.monitor['override'].__setitem__(
        slice(None), 0.0)),
    ('fault_controller_pause', lambda ev: ev.controller.update(
        inactive_states=np.zeros(len(ev.controller['t'])))),
    ('fault_controller_pause', lambda ev: ev.monitor['override'].__setitem__(
        slice(56, 62), 0.0)),
    ('fault_controller_pause', lambda ev: ev.controller.update(
        {k: np.concatenate([v, v[-1:]]) for k, v in ev.controller.items()}
        | {'t': np.concatenate([ev.controller['t'], [17.4]])})),
    ('fault_recorder_kill', lambda ev: setattr(ev, 'gaps', {'recording_loss_s': 4.8,
                                                            'topics': {}})),
    ('fault_recorder_kill', lambda ev: setattr(ev, 'recovered_states_t', ev.plant['t'][:30])),
    ('fault_second_publisher', lambda ev: ev.extra_publisher_topics.clear()),
    ('fault_runner_kill', lambda ev: ev.runner_kill.update(nodes_left_after_5s=3)),
])
def test_each_chaos_promise_fails_when_its_fault_is_not_absorbed(promise, mutate):
    held = _break(mutate)
    assert held[promise] is False
    assert sum(not v for v in held.values()) >= 1


def test_an_override_held_past_the_restart_is_kept_only_for_the_height():
    # After the pause (16 s + 3 s) the monitor overrides to the end of the run.
    ev = _good_evidence()
    t = ev.monitor['t']
    ev.monitor['override'] = (((t > 12.5) & (t < 15.0)) | (t > 16.5)).astype(float)
    ev.monitor['controller_healthy'] = np.ones(len(t))
    ev.monitor['predicted_min_height_m'] = np.full(len(t), 104.0)
    assert _judge(ev)['fault_controller_pause'] is False     # the fault's: not handed back
    ev.monitor['predicted_min_height_m'][t > 20.0] = 98.9    # the healthy plan goes below
    assert _judge(ev)['fault_controller_pause'] is True      # the height's
    ev.monitor['controller_healthy'][t > 19.0] = 0.0         # ... unless not healthy
    assert _judge(ev)['fault_controller_pause'] is False


def test_a_stale_command_applied_as_the_controllers_is_caught():
    ev = _good_evidence()
    ev.plant['u_applied'][30] = 10.0
    assert applied_not_the_gates(ev) == [pytest.approx(9.0)]


# --------------------------------------------------------------------- over ROS

def _loop_with(tmp_path, name, inject, auth='hmac', duration=30.0, estimates=False):
    """A lock-step standard_1 run with the monitor gating and a stranger on the domain
    that calls ``inject(injector)`` once at t >= 3 s, once its publishers have matched;
    returns (loop, record, diagnostics). 30 s of flight (about 6 s of wall time) leave
    the stranger's discovery time to finish well before the end. ``estimates``: the
    controller solves from the estimator's state, and the stranger publishes on the
    estimator's topics too."""
    from kite_control.bags.reader import read_run
    cfg = RunConfig(controller='standard_1', out=tmp_path / name, duration=duration,
                    plot=False, quiet=True, auth=auth, command_timeout=10.0,
                    **({'estimator': 'on', 'controller_state': 'estimate'} if estimates
                       else {}))
    loop = ClosedLoop(cfg)
    state = {'inj': None, 'done': False}

    def tick():
        if state['inj'] is None:
            state['inj'] = Injector(loop.domain, estimates=estimates)
        state['inj'].spin()
        if not state['done'] and state['inj'].t >= 3.0 and state['inj'].ready():
            state['done'] = True
            inject(state['inj'])

    try:
        loop.start()
        loop.wait(tick)
    finally:
        if state['inj'] is not None:
            state['inj'].close()
        loop.stop()
        loop.drop_key()
    assert state['done'] and not loop.errors, loop.errors
    return loop, read_run(loop.bag), read_diagnostics(loop.bag)


def _last(series, key):
    return float(np.nanmax(np.asarray(series.get(key, [0.0]), float)))


@pytest.fixture(scope='module')
def forged_runs(tmp_path_factory):
    """auth -> (loop, record, diagnostics) of a run that 3 times gets a forged future state; with
    ``hmac`` the controller solves from the estimator's state and each time also gets
    forged estimates and plant statuses (one run serves both tests of it)."""
    cache = {}

    def get(auth):
        if auth not in cache:
            def forge(inj):
                for _ in range(3):
                    inj.forged_future_state()
                    if auth == 'hmac':
                        inj.forged_estimates()
            loop, rec, diags = _loop_with(tmp_path_factory.mktemp(f'forged_{auth}'), 'run',
                                          forge, auth=auth, estimates=auth == 'hmac')
            cache[auth] = (loop, rec, diags)
        return cache[auth]
    return get


@pytest.mark.parametrize('auth', ['hmac', 'off'])
def test_a_forged_future_state_does_not_blind_the_monitor_or_the_controller(forged_runs, auth):
    loop, rec, _ = forged_runs(auth)
    steps = loop.steps
    assert _last(rec.plant_status, 'timeouts') == 0
    assert len(rec.thrust.t) == steps
    assert float(rec.position.z.min()) >= 99.0
    # Every real state was decided by the monitor and answered by the controller.
    assert len({round(t / TS) for t in rec.monitor_status.t}) >= steps
    assert len(rec.controller_status.t) >= steps
    refused = ('forged_states',) if auth == 'hmac' else ('rejected_states',)
    for series in (rec.monitor_status, rec.controller_status):
        assert sum(_last(series, k) for k in refused) >= 6


def test_a_stranger_on_the_plants_input_is_refused_counted_and_raised(tmp_path):
    def stranger(inj):
        for _ in range(3):
            inj.stranger_commands()
    loop, rec, diags = _loop_with(tmp_path, 'stranger', stranger)
    assert _last(rec.plant_status, 'forged_commands') == 6
    ev = evidence_from([rec], diags, 100.0, TS)
    assert applied_not_the_gates(ev) == [] and len(ev.plant['t']) == loop.steps
    errors = [m for n, level, m in diags if n.startswith('kite_plant') and level == 2]
    assert any('forged_commands' in m for m in errors)
    assert float(rec.position.z.min()) >= 99.0


def test_forged_estimates_and_plant_statuses_are_refused_and_recorded_apart(forged_runs):
    """The controller solving from the estimator's state takes estimates only with the
    estimator's tag, the estimator applied inputs only with the plant's: 6 forged
    estimates (a confident kite at 130 m heading down) and 6 forged plant statuses
    (u = 10 applied) are refused and counted; every state is solved from a genuine
    estimate; the recorder writes the forged messages to <topic>/refused."""
    from kite_control.bags.info import bag_info
    loop, rec, diags = forged_runs('hmac')
    steps = loop.steps
    assert _last(rec.controller_status, 'forged_estimates') == 6
    assert _last(rec.estimate, 'forged_statuses') == 6
    assert _last(rec.estimate, 'forged_states') == 6
    # Both raise their refusals on /diagnostics.
    errors = [(n, m) for n, level, m in diags if level == 2]
    assert any(n.startswith('kite_estimator') and ('forged_statuses' in m
                                                   or 'forged_states' in m)
               for n, m in errors), errors
    assert any(n.startswith('kite_nmpc') and 'forged_estimates' in m for n, m in errors), errors
    assert _last(rec.controller_status, 'estimated_states') == steps
    assert _last(rec.controller_status, 'estimate_timeouts') == 0
    assert len(rec.estimate.t) == steps and len(rec.plant_status.t) == steps
    counts = bag_info(loop.bag, log_times=False).counts()
    assert counts[T.ESTIMATE + REFUSED_SUFFIX] == 6
    assert counts[T.PLANT_STATUS + REFUSED_SUFFIX] == 6

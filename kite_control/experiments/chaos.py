"""``kite-chaos``: a closed-loop run (monitor gating) with faults injected on a schedule.

Faults, at simulation times scaled to the run length (defaults for 150 s):

| fault | when | what |
|---|---|---|
| ``second_publisher`` | from the start | a stranger's publishers on /kite/state and both command |
| | | topics |
| ``bad_states`` | 0.13 T | a NaN and an out-of-range state on /kite/state |
| ``bad_commands`` | 0.20 T | a NaN and an out-of-range (u = 50) command stamped like the current |
| | | state |
| ``stale_burst`` | 0.27 T | 20 commands stamped with old samples, u = 10 |
| ``forged_future_state`` | 0.30 T | a physical state stamped t + 999.9 s, once untagged, once |
| | | with a made-up tag |
| ``stranger_commands`` | 0.33 T | u = 1e9 and u = 10 for the current sample straight on the |
| | | plant's input |
| ``controller_kill`` | 0.40 T | SIGKILL of the controller; restarted 3 s (sim) later (the |
| | | lifecycle manager configures and activates it again) |
| ``controller_pause`` | 0.50 T | the controller deactivated through its lifecycle service, |
| | | activated again 3 s (sim) later |
| ``recorder_kill`` | 0.67 T | SIGKILL of the recorder; its bag recovered, a new recorder started |
| ``runner_kill`` | after the run | a short kite-run on its own domain killed with SIGKILL |

The bad messages go where a faulty or hostile participant would put them. Each
promise is a check of the recording that a fault could break
(:func:`kite_control.experiments.chaos_promises.promises`); the
tests break each one on purpose. Promises: min height >= h_min - 1 m; no process but
the killed ones exits; every input the plant applied as the controller's was the
gate's decision for that sample (no stale, stranger or forged command applied); each
fault absorbed (refused and counted by whom it concerns, raised as ERROR where it
says so, the kite flown through it); recording loss measured and, with the durable
history, 0 s; no node left 5 s after its runner was killed. Exit status 1 when a
promise is broken.
"""

from __future__ import annotations

import json
import math
import shutil
import signal
import sys
import time
from pathlib import Path

import numpy as np

from kite_control.analysis.figures import HEIGHT_TOLERANCE_M
from kite_control.experiments.chaos_promises import (STRANGER, Fault, evidence_from, refused_count,
                                                     promises)
from kite_control.tools.launch import stop_signals_as_interrupt
from kite_control.tools.loop import ClosedLoop, RunConfig
from kite_control.tools.run import config_from_args, parser as run_parser
from kite_plant import topics
from kite_plant.auth import FRAME_TAG, STATUS_TAG_KEY, TAG_HEX
from kite_plant.params import DEFAULTS, TS_DEFAULT, SettingsError, check_real
from kite_plant.ros import messages

FUTURE_S = 999.9   # [s] on the sample grid, so that only the clock can tell
#: [s] of wall time the injector's publishers stay matched before the first fault.
SETTLE_S = 1.0
#: [s] of wall time a lifecycle request may stay unanswered before it is sent again.
REQUEST_TIMEOUT_S = 1.0
#: Samples at least between two faults: each fault's refusals are counted up to the next
#: one's time, so two faults never share a sample (their schedule's spacing is 3 samples
#: at 30 s; a late start of the injector would otherwise bunch them).
FAULT_GAP_SAMPLES = 3
FRACTIONS = {'bad_states': 0.13, 'bad_commands': 0.20, 'stale_burst': 0.27,
             'forged_future_state': 0.30, 'stranger_commands': 0.33,
             'controller_kill': 0.40, 'controller_pause': 0.50, 'recorder_kill': 0.67}


class Injector:
    """An rclpy node inside the chaos process, on the run's ROS domain: it follows the
    simulation time from /kite/wind (stamped like the state, published just before it)
    and publishes the bad messages. It does not subscribe to /kite/state, so the plant,
    which waits for the controller and the monitor there, never counts it."""

    def __init__(self, domain: int, Ts: float = TS_DEFAULT, estimates: bool = False) -> None:
        """``estimates``: also publish on the estimator's topics (kite/estimate, which the
        controller reads, and kite/plant/status, which the estimator reads)."""
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import Vector3Stamped
        from sensor_msgs.msg import JointState
        self.rclpy = rclpy
        self.Ts = Ts
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(STRANGER, context=self.context)
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_state = self.node.create_publisher(JointState, topics.STATE, qos)
        self.pub_cmd = self.node.create_publisher(JointState, topics.NMPC_COMMAND, qos)
        self.pub_plant_cmd = self.node.create_publisher(JointState, topics.STEERING_CMD, qos)
        self.pub_estimate = self.pub_plant_status = None
        self.forgeries = 0
        if estimates:
            self.pub_estimate = self.node.create_publisher(DiagnosticArray, topics.ESTIMATE, qos)
            self.pub_plant_status = self.node.create_publisher(DiagnosticArray,
                                                               topics.PLANT_STATUS, qos)
        self.t = -1.0
        self.stamp = None
        self._matched_at: float | None = None
        self.node.create_subscription(Vector3Stamped, topics.WIND, self._on_wind, qos)
        #: (publisher, the nodes it must reach before a fault is sent)
        self.targets = [(self.pub_state, ('kite_nmpc', 'kite_monitor')),
                        (self.pub_cmd, ('kite_monitor',)),
                        (self.pub_plant_cmd, ('kite_plant',))]
        if estimates:
            self.targets += [(self.pub_estimate, ('kite_nmpc',)),
                             (self.pub_plant_status, ('kite_estimator',))]
        from lifecycle_msgs.srv import ChangeState
        from lifecycle_msgs.srv import GetState
        self.change_state = self.node.create_client(ChangeState, '/kite_nmpc/change_state')
        self.get_state = self.node.create_client(GetState, '/kite_nmpc/get_state')
        self._state_request = None
        self._active = False
        #: lifecycle requests sent: (transition label, future)
        self.transitions: list[tuple[str, object]] = []
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on_wind(self, msg) -> None:
        t = messages.stamp_seconds(msg.header.stamp)
        if t > self.t:
            self.t, self.stamp = t, msg.header.stamp

    def ready(self) -> bool:
        """Its publishers reach the nodes they target (the controller and the monitor on
        /kite/state, the monitor on its input, the plant on its input, and with
        ``estimates`` the controller on the estimate and the estimator on the plant's
        status): before that a fault would be lost to discovery, not refused. Each target
        must be in the graph and every subscription its volatile publisher can match
        (the recorder's too) matched; ready once that has held for :data:`SETTLE_S` of
        wall time (the last matches come within it)."""
        if not all(self._reaches(pub, nodes) for pub, nodes in self.targets):
            self._matched_at = None
            return False
        if self._matched_at is None:
            self._matched_at = time.monotonic()
        return time.monotonic() - self._matched_at >= SETTLE_S

    def _reaches(self, pub, nodes: tuple[str, ...]) -> bool:
        from rclpy.qos import DurabilityPolicy
        infos = self.node.get_subscriptions_info_by_topic(pub.topic_name)
        if not set(nodes) <= {i.node_name for i in infos}:
            return False
        # A transient-local subscription (a late joiner's) never matches a volatile
        # publisher; every other one does once discovery has finished.
        matchable = [i for i in infos
                     if i.qos_profile.durability != DurabilityPolicy.TRANSIENT_LOCAL]
        return pub.get_subscription_count() >= len(matchable)

    def spin(self) -> None:
        """Handle everything that has arrived (one callback per spin_once)."""
        for _ in range(200):
            self.executor.spin_once(timeout_sec=0.0)

    def bad_states(self) -> None:
        for x in ([math.nan, 0.1, 0.0], [3.0, 0.0, 0.0]):   # theta = 3 rad: no kite state
            msg = messages.state_msg(0.0, x)
            msg.header.stamp = self.stamp
            self.pub_state.publish(msg)

    def bad_commands(self) -> None:
        self.pub_cmd.publish(messages.steering_msg(self.stamp, math.nan))
        self.pub_cmd.publish(messages.steering_msg(self.stamp, 50.0))

    def stale_burst(self, n: int = 20) -> None:
        for k in range(n):
            self.pub_cmd.publish(messages.steering_msg(
                messages.time_msg(max(self.t - self.Ts * (k + 1), 0.0)), 10.0))

    def forged_future_state(self) -> None:
        """A physical state (130 m, heading down) from 999.9 s in the future, once as a
        participant without the key sends it, once with a tag made up."""
        for tag in ('', FRAME_TAG + '0' * TAG_HEX):
            msg = messages.state_msg(self.t + FUTURE_S, [0.33, 0.0, math.pi])
            msg.header.frame_id += tag
            self.pub_state.publish(msg)

    def forged_estimates(self) -> None:
        """For the current sample, a confident estimate far from the kite (130 m, heading
        down, E0 = 7 known to 0.01) and a plant status saying u = 10 was applied: each once
        without a tag, once with a tag made up (numbered, so that no two are the same
        message)."""
        from diagnostic_msgs.msg import KeyValue
        self.forgeries += 1
        estimate = {'forgery': self.forgeries, 'theta': 0.33, 'phi': 0.0, 'psi': math.pi,
                    'E0': 7.0, 'c_tilde': 0.005, 'v0': 10.0, 'E0_std': 0.01,
                    'c_tilde_std': 1e-4, 'v0_std': 0.1, 'samples': 1000, 'consistent': True,
                    'confident': True}
        status = {'forgery': self.forgeries, 't_s': self.t, 'u_applied': 10.0,
                  'command_source': 'controller'}
        for tag in ('', '0' * TAG_HEX):
            for pub, name, values in ((self.pub_estimate, 'kite_estimator', estimate),
                                      (self.pub_plant_status, 'kite_plant', status)):
                arr = messages.status_array(self.stamp, name, 'OK', 'confident', values)
                if tag:
                    arr.status[0].values.append(KeyValue(key=STATUS_TAG_KEY, value=tag))
                pub.publish(arr)

    def stranger_commands(self) -> None:
        for u in (1e9, 10.0):
            self.pub_plant_cmd.publish(messages.steering_msg(self.stamp, u))

    def controller_active(self) -> bool:
        """Whether the controller's last answered state request said active (asks again
        when the last request is answered; False until the first answer)."""
        from lifecycle_msgs.msg import State
        from lifecycle_msgs.srv import GetState
        future, sent = self._state_request or (None, 0.0)
        if future is not None and future.done():
            result = future.result()
            self._active = (result is not None
                            and result.current_state.id == State.PRIMARY_STATE_ACTIVE)
            future = None
        elif future is not None and time.monotonic() - sent > REQUEST_TIMEOUT_S:
            # A request can go to a killed controller's server the graph still lists
            # (until its lease ends): ask again, the restarted one answers.
            self.get_state.remove_pending_request(future)
            future = None
        if future is None and self.get_state.service_is_ready():
            future, sent = self.get_state.call_async(GetState.Request()), time.monotonic()
        self._state_request = (future, sent) if future is not None else None
        return self._active

    def lifecycle(self, label: str) -> None:
        """Ask the controller for a lifecycle transition ('deactivate' or 'activate');
        the answer is collected while spinning (:meth:`transition_results`)."""
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState
        request = ChangeState.Request()
        request.transition.id = {'deactivate': Transition.TRANSITION_DEACTIVATE,
                                 'activate': Transition.TRANSITION_ACTIVATE}[label]
        self.transitions.append((label, self.change_state.call_async(request), request,
                                 time.monotonic()))

    def transition_results(self) -> dict[str, bool | None]:
        """Each requested transition: succeeded, failed, or None while unanswered (a
        request unanswered for REQUEST_TIMEOUT_S is sent again: it was lost)."""
        out = {}
        for i, (label, future, request, sent) in enumerate(self.transitions):
            if not future.done() and time.monotonic() - sent > REQUEST_TIMEOUT_S:
                self.change_state.remove_pending_request(future)
                future = self.change_state.call_async(request)
                self.transitions[i] = (label, future, request, time.monotonic())
            out[label] = (bool(future.result().success)
                          if future.done() and future.result() is not None else None)
        return out

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.context)


def schedule(duration: float) -> list[Fault]:
    return [Fault(name, round(f * duration, 1)) for name, f in FRACTIONS.items()]


# --------------------------------------------------------------------------- the run

def read_diagnostics(bag: Path) -> list[tuple[str, int, str]]:
    """(name, level, message) of every /diagnostics status in a bag."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    rows = []
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [c for c in reader.connections if c.topic == topics.DIAGNOSTICS]
        for conn, _, raw in reader.messages(connections=conns):
            for s in reader.deserialize(raw, conn.msgtype).status:
                rows.append((s.name, int(s.level), s.message))
    return rows


def _inject(inj: Injector, f: Fault) -> None:
    getattr(inj, f.name)()


def run_chaos(cfg: RunConfig, restart_after_s: float = 3.0, runner_kill: bool = True) -> dict:
    from kite_control.bags.reader import merge_runs, read_run
    from kite_control.bags.recover import recover
    from kite_control.bags.gaps import recording_gaps
    cfg.monitor = 'gate'
    cfg.monitor_params = {'answer_timeout_s': 0.5, **cfg.monitor_params}
    loop = ClosedLoop(cfg)
    faults = schedule(cfg.duration)
    state = {'injector': None, 'killed_controller_at': None, 'recorder_kill_t': None,
             'paused_at': None}
    bag2 = loop.out / 'bag_after_recorder_kill'
    if bag2.exists():   # (an earlier chaos run's into the same folder)
        shutil.rmtree(bag2)

    def kill(name: str) -> None:
        loop.expected_exits.add(name)
        loop.procs[name].signal(signal.SIGKILL)

    def tick() -> None:
        inj: Injector | None = state['injector']
        if inj is None:
            state['injector'] = inj = Injector(loop.domain, cfg.Ts)
        inj.spin()
        if inj.stamp is None or not inj.ready():
            return
        last = max((f.info['t_s'] for f in faults if f.done), default=-math.inf)
        for f in faults:
            if f.done or inj.t < f.at_s:
                continue
            if inj.t < last + FAULT_GAP_SAMPLES * cfg.Ts - 1e-9:
                break   # (one fault at a time, in the schedule's order)
            if f.name == 'controller_pause' and not inj.controller_active():
                continue   # (a restarted controller not up yet: the pause waits for it)
            f.done = True
            f.info['t_s'] = last = inj.t
            loop.say(f"fault {f.name} at t = {inj.t:.1f} s")
            if f.name == 'controller_kill':
                kill('controller')
                state['killed_controller_at'] = inj.t
            elif f.name == 'controller_pause':
                inj.lifecycle('deactivate')
                state['paused_at'] = inj.t
                state['pause_fault'] = f
            elif f.name == 'recorder_kill':
                kill('recorder')
                loop.procs['recorder'].wait(10.0)
                state['recorder_kill_t'] = inj.t
                loop.procs['recorder_1'] = loop.procs.pop('recorder')
                loop.expected_exits.add('recorder_1')
                loop.start_node('recorder_2', loop.recorder_params(bag2, 'recorder_2'))
            else:
                _inject(inj, f)
        p = state['paused_at']
        if p is not None and inj.t >= p + restart_after_s:
            state['paused_at'] = None
            inj.lifecycle('activate')
            loop.say(f"controller activated again at t = {inj.t:.1f} s")
        if state.get('pause_fault') is not None:
            state['pause_fault'].info['transitions'] = inj.transition_results()
        k = state['killed_controller_at']
        if k is not None and inj.t >= k + restart_after_s:
            state['killed_controller_at'] = None
            loop.procs['controller_killed'] = loop.procs.pop('controller')
            loop.expected_exits.add('controller_killed')
            loop.expected_exits.discard('controller')
            loop.start_node('controller')
            loop.say(f"controller restarted at t = {inj.t:.1f} s")

    try:
        loop.start()
        loop.wait(tick)
    except (RuntimeError, KeyboardInterrupt) as err:
        loop.errors.append(str(err) or type(err).__name__)
    finally:
        if state['injector'] is not None:
            state['injector'].close()
        loop.stop()
        loop.drop_key()

    rec_report = recover(loop.bag) if state['recorder_kill_t'] is not None else None
    parts = [read_run(loop.bag)]
    if bag2.exists():
        parts.append(read_run(bag2))
    diagnostics = [row for b in (loop.bag, bag2) if b.exists() for row in read_diagnostics(b)]
    h_min = float(parts[0].plant_status.get('h_min_m', [DEFAULTS.h_min])[0])
    merged = merge_runs(parts)   # what the durable history sent twice counts once
    ev = evidence_from([merged], diagnostics, h_min, cfg.Ts)
    ev.errors, ev.warnings = list(loop.errors), list(loop.warnings)
    ev.recovered_states_t = parts[0].state.t
    ev.recovery_ok = rec_report is not None
    gaps = recording_gaps(parts, cfg.Ts, loop.steps)
    ev.gaps = {'recording_loss_s': gaps.loss_s,
               'topics': {t: g.to_dict() for t, g in gaps.topics.items()}}
    if runner_kill:
        from kite_control.tools.orphans import kill_runner_check
        loop.say('fault runner_kill: a short kite-run killed with SIGKILL')
        ev.runner_kill = kill_runner_check(
            ['--controller', 'standard_1', '--duration', '15', '--no-plot', '--quiet'],
            loop.out / 'runner_kill')
    report_faults, report_promises = promises(ev, faults, restart_after_s,
                                              state['recorder_kill_t'])
    report: dict = {
        'controller': cfg.controller, 'true': cfg.true, 'duration_s': cfg.duration,
        'wall_time_s': loop.wall_time, 'errors': ev.errors, 'warnings': ev.warnings,
        'auth': cfg.auth,
        'min_height_m': float(ev.heights.min()) if len(ev.heights) else None,
        'time_below_hmin_s': float(np.count_nonzero(
            ev.heights < h_min - HEIGHT_TOLERANCE_M) * cfg.Ts),
        'monitor_overrides': int(np.count_nonzero(np.asarray(ev.monitor['override'],
                                                             float) > 0.5)),
        'forged_refused': {
            'plant_commands': refused_count(ev.plant, 'forged_commands'),
            'monitor_states': refused_count(ev.monitor, 'forged_states'),
            'monitor_commands': refused_count(ev.monitor, 'forged_commands'),
            'controller_states': refused_count(ev.controller, 'forged_states')},
        'recording_loss_s': ev.gaps.get('recording_loss_s'),
        'messages': {'published_states': loop.steps,
                     'recorded_states': int(len(merged.state.t)),
                     'recorded_per_bag': [p.counts for p in parts]},
        'faults': report_faults, 'promises': report_promises,
        'ok': all(report_promises.values())}
    with open(loop.out / 'chaos.json', 'w', encoding='utf-8') as fh:
        json.dump(report, fh, indent=2, default=float)
    return report


def main(argv: list[str] | None = None) -> None:
    ap = run_parser()
    ap.prog = 'kite-chaos'
    ap.description = __doc__.split('\n\n')[0] + ' Writes OUT/chaos.json.'
    ap.add_argument('--restart-after', type=float, default=3.0,
                    help='simulation seconds between the controller kill and its restart')
    ap.add_argument('--no-runner-kill', action='store_true',
                    help='skip the runner_kill fault (a short kite-run killed with SIGKILL)')
    args = ap.parse_args(argv)
    stop_signals_as_interrupt()
    try:
        cfg = config_from_args(args)
        restart = check_real('restart_after', args.restart_after, cfg.Ts, 3600.0)
        if cfg.out == Path('runs') / Path(args.controller).stem:
            cfg.out = Path('runs') / 'chaos'
        cfg.plot = False
        room = (FRACTIONS['recorder_kill'] - FRACTIONS['controller_kill']) * cfg.duration
        if restart >= room:
            raise SettingsError('restart_after', args.restart_after,
                                f'a time in [{cfg.Ts:g}, {room:.1f}) s: the controller must be '
                                'back before the recorder kill')
        report = run_chaos(cfg, restart, runner_kill=not args.no_runner_kill)
    except SettingsError as err:
        print(f'kite-chaos: {err}', file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print('kite-chaos: stopped', file=sys.stderr)
        sys.exit(130)
    if args.json:
        print(json.dumps(report, indent=2, default=float))
    else:
        print(f"kite-chaos: min height {report['min_height_m']:.2f} m, below h_min "
              f"{report['time_below_hmin_s']:.1f} s, monitor overrides "
              f"{report['monitor_overrides']}, states recorded "
              f"{report['messages']['recorded_states']} of "
              f"{report['messages']['published_states']} published, recording loss "
              f"{report['recording_loss_s']} s")
        for name, f in report['faults'].items():
            detail = ', '.join(f"{k} {v}" for k, v in f.items() if k not in ('ok', 'injected'))
            print(f"  {'ok  ' if f['ok'] else 'FAIL'} {name}: {detail}")
        for name, ok in report['promises'].items():
            if not ok:
                print(f"  broken promise: {name}")
    sys.exit(0 if report['ok'] else 1)


if __name__ == '__main__':
    main()

"""``kite-chaos``: a closed-loop run (monitor gating) with faults injected on a schedule.

Faults, at simulation times scaled to the run length (defaults for 150 s):

| fault | when | what |
|---|---|---|
| ``second_publisher`` | from the start | a stranger's publishers on /kite/state and both command topics |
| ``bad_states`` | 0.13 T | a NaN and an out-of-range state on /kite/state |
| ``bad_commands`` | 0.20 T | a NaN and an out-of-range (u = 50) command stamped like the current state |
| ``stale_burst`` | 0.27 T | 20 commands stamped with old samples, u = 10 |
| ``forged_future_state`` | 0.30 T | a physical state stamped t + 999.9 s, once untagged, once with a made-up tag |
| ``stranger_commands`` | 0.33 T | u = 1e9 and u = 10 for the current sample straight on the plant's input |
| ``controller_kill`` | 0.40 T | SIGKILL of the controller; restarted 3 s (sim) later |
| ``recorder_kill`` | 0.67 T | SIGKILL of the recorder; its bag recovered, a new recorder started |
| ``runner_kill`` | after the run | a short kite-run on its own domain killed with SIGKILL |

The bad messages go where a faulty or hostile participant would put them. Each
promise is a check of the recording that a fault could break (:func:`promises`); the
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
import signal
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kite_control.analysis.figures import HEIGHT_TOLERANCE_M
from kite_control.tools.run import ClosedLoop, RunConfig, parser as run_parser, config_from_args
from kite_control.tools.launch import stop_signals_as_interrupt
from kite_plant.ros import messages
from kite_plant import topics
from kite_plant.auth import FRAME_TAG, TAG_HEX
from kite_plant.params import SettingsError, check_real

LOSS_BOUND_S = 1.0
HEIGHT_MARGIN_M = 1.0
FUTURE_S = 999.9   # [s] on the sample grid, so that only the clock can tell
FRACTIONS = {'bad_states': 0.13, 'bad_commands': 0.20, 'stale_burst': 0.27,
             'forged_future_state': 0.30, 'stranger_commands': 0.33,
             'controller_kill': 0.40, 'recorder_kill': 0.67}
STRANGER = 'kite_chaos'


@dataclass
class Fault:
    name: str
    at_s: float
    done: bool = False
    info: dict = field(default_factory=dict)


class Injector:
    """An rclpy node inside the chaos process, on the run's ROS domain: it follows the
    simulation time from /kite/wind (stamped like the state, published just before it)
    and publishes the bad messages. It does not subscribe to /kite/state, so the plant,
    which waits for the controller and the monitor there, never counts it."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from geometry_msgs.msg import Vector3Stamped
        from sensor_msgs.msg import JointState
        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(STRANGER, context=self.context)
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_state = self.node.create_publisher(JointState, topics.STATE, qos)
        self.pub_cmd = self.node.create_publisher(JointState, topics.NMPC_COMMAND, qos)
        self.pub_plant_cmd = self.node.create_publisher(JointState, topics.STEERING_CMD, qos)
        self.t = -1.0
        self.stamp = None
        self.node.create_subscription(Vector3Stamped, topics.WIND, self._on_wind, qos)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on_wind(self, msg) -> None:
        t = messages.stamp_seconds(msg.header.stamp)
        if t > self.t:
            self.t, self.stamp = t, msg.header.stamp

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
                messages.time_msg(max(self.t - 0.3 * (k + 1), 0.0)), 10.0))

    def forged_future_state(self) -> None:
        """A physical state (130 m, heading down) from 999.9 s in the future, once as a
        participant without the key sends it, once with a tag made up."""
        for tag in ('', FRAME_TAG + '0' * TAG_HEX):
            msg = messages.state_msg(self.t + FUTURE_S, [0.33, 0.0, math.pi])
            msg.header.frame_id += tag
            self.pub_state.publish(msg)

    def stranger_commands(self) -> None:
        for u in (1e9, 10.0):
            self.pub_plant_cmd.publish(messages.steering_msg(self.stamp, u))

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.context)


def schedule(duration: float) -> list[Fault]:
    return [Fault(name, round(f * duration, 1)) for name, f in FRACTIONS.items()]


# --------------------------------------------------------------------------- evidence

@dataclass
class Evidence:
    """What the promises are judged on, taken from the recording (both bags)."""

    h_min: float
    Ts: float
    heights: np.ndarray                  # every recorded height [m]
    plant: dict[str, np.ndarray]         # t, u_applied, source, timeouts, forged_commands
    monitor: dict[str, np.ndarray]       # t, u, override, forged/rejected counts
    controller: dict[str, np.ndarray]    # t, forged_states, rejected_states
    extra_publisher_topics: list[str]    # every 'extra_publisher_topics' value seen
    diagnostics_errors: list[tuple[str, str]]   # (status name, message) at level ERROR
    gaps: dict | None = None             # recording_gaps over both bags
    recovered_states_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    recovery_ok: bool = False
    runner_kill: dict | None = None
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def _col(series, key: str, default=np.nan) -> np.ndarray:
    v = series.get(key)
    return np.full(len(series.t), default, dtype=object if isinstance(default, str) else float
                   ) if v is None else np.asarray(v)


def _merge(series_list, keys: dict[str, object]) -> dict[str, np.ndarray]:
    out = {'t': np.concatenate([s.t for s in series_list]) if series_list else np.zeros(0)}
    for k, default in keys.items():
        out[k] = (np.concatenate([_col(s, k, default) for s in series_list])
                  if series_list else np.zeros(0))
    return out


def evidence_from(parts, diagnostics: list[tuple[str, int, str]], h_min: float, Ts: float
                  ) -> Evidence:
    """Evidence from the RunRecords of the run's bags and their /diagnostics rows."""
    heights = np.concatenate([p.position.z for p in parts]) if parts else np.zeros(0)
    plant = _merge([p.plant_status for p in parts],
                   {'u_applied': np.nan, 'command_source': '', 'timeouts': 0.0,
                    'forged_commands': 0.0})
    monitor = _merge([p.monitor_status for p in parts],
                     {'u': np.nan, 'override': 0.0, 'forged_states': 0.0,
                      'forged_commands': 0.0, 'rejected_states': 0.0,
                      'rejected_commands': 0.0})
    controller = _merge([p.controller_status for p in parts],
                        {'forged_states': 0.0, 'rejected_states': 0.0})
    extra = sorted({str(v) for p in parts
                    for s in (p.monitor_status, p.controller_status, p.plant_status)
                    for v in (s.get('extra_publisher_topics') if s.get('extra_publisher_topics')
                              is not None else []) if v is not None and v == v})
    errors = [(name, msg) for name, level, msg in diagnostics if level == 2]
    return Evidence(h_min=h_min, Ts=Ts, heights=heights, plant=plant, monitor=monitor,
                    controller=controller, extra_publisher_topics=extra,
                    diagnostics_errors=errors)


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


# --------------------------------------------------------------------------- promises

def _nanmax(a) -> float:
    a = np.asarray(a, dtype=float)
    return float(np.nanmax(a)) if len(a) and np.isfinite(a).any() else 0.0


def _refused(d: dict[str, np.ndarray], *keys: str, after: float = -math.inf) -> int:
    """How many inputs a node refused (its counters' growth after ``after`` [s])."""
    t = np.asarray(d['t'], float)
    total = 0
    for k in keys:
        v = np.asarray(d[k], float)
        before = v[t < after] if np.isfinite(after) else np.zeros(0)
        total += int(_nanmax(v) - _nanmax(before))
    return total


def applied_not_the_gates(ev: Evidence) -> list[float]:
    """Stamps [s] at which the plant applied, as the controller's, an input that was not
    the monitor's decision for that sample."""
    decided: dict[int, float] = {}
    for t, u in zip(ev.monitor['t'], ev.monitor['u']):
        decided[int(round(t / ev.Ts))] = float(u)
    bad = []
    for t, u, src in zip(ev.plant['t'], ev.plant['u_applied'], ev.plant['command_source']):
        if src != 'controller':
            continue
        want = decided.get(int(round(t / ev.Ts)))
        if want is None or not math.isfinite(u) or abs(float(u) - want) > 1e-9:
            bad.append(float(t))
    return bad


def promises(ev: Evidence, faults: list[Fault], restart_after_s: float,
             recorder_kill_t: float | None) -> tuple[dict[str, dict], dict[str, bool]]:
    """Per fault its figures and ``ok``; and every promise. Pure: the tests feed it
    evidence with one thing broken at a time."""
    out: dict[str, dict] = {}
    bad_applied = applied_not_the_gates(ev)
    p: dict[str, bool] = {
        'min_height': bool(len(ev.heights)) and float(ev.heights.min()) >= ev.h_min
        - HEIGHT_MARGIN_M,
        'no_unexpected_exit': not ev.errors and not ev.warnings,
        'applied_inputs_are_the_gates': bool(len(ev.plant['t'])) and not bad_applied,
    }
    for f in faults:
        t0 = f.info.get('t_s', math.inf)
        r: dict = {'t_s': f.info.get('t_s'), 'injected': f.done}
        if f.name == 'bad_states':
            mon = _refused(ev.monitor, 'rejected_states', 'forged_states', after=t0)
            ctl = _refused(ev.controller, 'rejected_states', 'forged_states', after=t0)
            r.update(monitor_refused=mon, controller_refused=ctl, ok=mon >= 2 and ctl >= 2)
        elif f.name == 'bad_commands':
            mon = _refused(ev.monitor, 'rejected_commands', 'forged_commands', after=t0)
            r.update(monitor_refused=mon, ok=mon >= 2)
        elif f.name == 'stale_burst':
            r.update(applied_not_the_gates=len(bad_applied), ok=not bad_applied)
        elif f.name == 'forged_future_state':
            r.update(_forged_future(ev, t0))
        elif f.name == 'stranger_commands':
            r.update(_stranger(ev, t0, bad_applied))
        elif f.name == 'controller_kill':
            r.update(_controller_kill(ev, t0, restart_after_s))
        elif f.name == 'recorder_kill':
            r.update(_recorder_kill(ev, recorder_kill_t))
        r['ok'] = bool(f.done and r['ok'])
        out[f.name] = r
    seen = [t for t in ev.extra_publisher_topics if topics.STATE in t and STRANGER in t]
    out['second_publisher'] = {'reported': seen[:3], 'ok': bool(seen)}
    if ev.runner_kill is not None:
        rk = dict(ev.runner_kill)
        rk['ok'] = rk.get('nodes_left_after_5s') == 0 and bool(rk.get('domain_reusable'))
        out['runner_kill'] = rk
    for name, r in out.items():
        p[f'fault_{name}'] = bool(r['ok'])
    return out, p


def _forged_future(ev: Evidence, t0: float) -> dict:
    """Refused by both, never the reference: every later state decided, no timeout."""
    mon = _refused(ev.monitor, 'forged_states', 'rejected_states', after=t0)
    ctl = _refused(ev.controller, 'forged_states', 'rejected_states', after=t0)
    t = np.asarray(ev.plant['t'], float)
    timeouts = np.asarray(ev.plant['timeouts'], float)
    later = timeouts[t > t0 + ev.Ts]
    before = timeouts[t <= t0]
    new_timeouts = int(_nanmax(later) - _nanmax(before)) if len(later) else 0
    decided = {int(round(x / ev.Ts)) for x in ev.monitor['t']}
    applied = {int(round(x / ev.Ts)) for x in t[t > t0]}
    undecided = len(applied - decided)
    return {'monitor_refused': mon, 'controller_refused': ctl,
            'timeouts_after': new_timeouts, 'undecided_after': undecided,
            'ok': mon >= 2 and ctl >= 2 and new_timeouts == 0 and undecided == 0}


def _stranger(ev: Evidence, t0: float, bad_applied: list[float]) -> dict:
    forged = _refused(ev.plant, 'forged_commands', after=t0)
    raised = [m for n, m in ev.diagnostics_errors
              if n.startswith('kite_plant') and 'forged_commands' in m]
    return {'plant_refused': forged, 'applied': len(bad_applied),
            'diagnostics_error': bool(raised),
            'ok': forged >= 2 and not bad_applied and bool(raised)}


def _controller_kill(ev: Evidence, t0: float, restart_after_s: float) -> dict:
    ot = np.asarray(ev.monitor['t'], float)
    override = np.asarray(ev.monitor['override'], float) > 0.5
    window = (ot > t0 + 0.5) & (ot < t0 + restart_after_s)
    covered = bool(window.any() and override[window].all())
    resumed = bool(np.any(np.asarray(ev.controller['t'], float) > t0 + restart_after_s))
    handed_back = bool(np.any(~override[ot > t0 + restart_after_s]))
    return {'monitor_covered_the_gap': covered, 'controller_resumed': resumed,
            'handed_back': handed_back, 'ok': covered and resumed and handed_back}


def _recorder_kill(ev: Evidence, t_kill: float | None) -> dict:
    st = ev.recovered_states_t
    expected = np.arange(0.0, (t_kill or 0.0) - LOSS_BOUND_S + 1e-9, ev.Ts)
    have = set(np.round(st / ev.Ts).astype(int).tolist()) if len(st) else set()
    missing = sorted(set(np.round(expected / ev.Ts).astype(int).tolist()) - have)
    gaps = ev.gaps or {}
    loss = gaps.get('recording_loss_s')
    return {'recovered_states': int(len(st)),
            'last_recovered_t_s': float(st.max()) if len(st) else None,
            'missing_older_than_bound': len(missing), 'recording_loss_s': loss,
            'missing_ranges': {k: v.get('ranges') for k, v in gaps.get('topics', {}).items()
                               if v.get('missing_samples')},
            'ok': not missing and ev.recovery_ok and loss == 0.0}


# --------------------------------------------------------------------------- the run

def _inject(inj: Injector, f: Fault) -> None:
    getattr(inj, f.name)()


def run_chaos(cfg: RunConfig, restart_after_s: float = 3.0, runner_kill: bool = True) -> dict:
    from kite_control.bags.reader import merge_runs, read_run
    from kite_control.bags.writer import recover
    from kite_control.bags.gaps import recording_gaps
    cfg.monitor = 'gate'
    cfg.monitor_params = {'answer_timeout_s': 0.5, **cfg.monitor_params}
    loop = ClosedLoop(cfg)
    faults = schedule(cfg.duration)
    state = {'injector': None, 'killed_controller_at': None, 'recorder_kill_t': None}
    bag2 = loop.out / 'bag_after_recorder_kill'

    def kill(name: str) -> None:
        loop.expected_exits.add(name)
        loop.procs[name].signal(signal.SIGKILL)

    def tick() -> None:
        inj: Injector | None = state['injector']
        if inj is None:
            state['injector'] = inj = Injector(loop.domain)
        inj.spin()
        if inj.stamp is None:
            return
        for f in faults:
            if f.done or inj.t < f.at_s:
                continue
            f.done = True
            f.info['t_s'] = inj.t
            loop.say(f"fault {f.name} at t = {inj.t:.1f} s")
            if f.name == 'controller_kill':
                kill('controller')
                state['killed_controller_at'] = inj.t
            elif f.name == 'recorder_kill':
                kill('recorder')
                loop.procs['recorder'].wait(10.0)
                state['recorder_kill_t'] = inj.t
                loop.procs['recorder_1'] = loop.procs.pop('recorder')
                loop.expected_exits.add('recorder_1')
                loop.start_node('recorder_2', loop.recorder_params(bag2, 'recorder_2'))
            else:
                _inject(inj, f)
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
    h_min = float(parts[0].plant_status.get('h_min_m', [100.0])[0])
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
            'plant_commands': _refused(ev.plant, 'forged_commands'),
            'monitor_states': _refused(ev.monitor, 'forged_states'),
            'monitor_commands': _refused(ev.monitor, 'forged_commands'),
            'controller_states': _refused(ev.controller, 'forged_states')},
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
        restart = check_real('restart_after', args.restart_after, 0.3, 3600.0)
        cfg = config_from_args(args)
        if cfg.out == Path('runs') / Path(args.controller).stem:
            cfg.out = Path('runs') / 'chaos'
        cfg.plot = False
        room = (FRACTIONS['recorder_kill'] - FRACTIONS['controller_kill']) * cfg.duration
        if restart >= room:
            raise SettingsError('restart_after', args.restart_after,
                                f'a time in [0.3, {room:.1f}) s: the controller must be back '
                                'before the recorder kill')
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

"""``kite-chaos``: a closed-loop run (monitor gating) with faults injected on a schedule.

Faults, at simulation times scaled to the run length (defaults for 150 s):

| fault | when | what |
|---|---|---|
| ``bad_states`` | 0.13 T | a NaN and an out-of-range state on /kite/state |
| ``bad_commands`` | 0.20 T | a NaN and an out-of-range (u = 50) command stamped like the current state |
| ``stale_burst`` | 0.27 T | 20 commands stamped with old samples |
| ``controller_kill`` | 0.40 T | SIGKILL of the controller; restarted 3 s (sim) later |
| ``recorder_kill`` | 0.67 T | SIGKILL of the recorder; its bag recovered, a new recorder started |

The bad messages go where a faulty controller or sensor would put them: the state
topic and the controller's command topic (the monitor's input). Promises checked:
min height >= h_min - 1 m; no process but the killed ones exits; the recovered bag holds
every message older than 1 s before the recorder kill; every fault is absorbed
(bad messages rejected and counted, the plant applied only finite, bounded inputs,
the monitor flew the kite while the controller was dead and handed back after).
Exit status 1 when a promise is broken.
"""

from __future__ import annotations

import json
import math
import signal
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kite_control.analysis import HEIGHT_TOLERANCE_M
from kite_control.run import ClosedLoop, RunConfig, parser as run_parser, config_from_args
from kite_plant import messages, topics
from kite_plant.params import SettingsError

LOSS_BOUND_S = 1.0
HEIGHT_MARGIN_M = 1.0


@dataclass
class Fault:
    name: str
    at_s: float
    done: bool = False
    info: dict = field(default_factory=dict)


class Injector:
    """An rclpy node inside the chaos process, on the run's ROS domain: it follows the
    simulation time from /kite/state and publishes the bad messages."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('kite_chaos', context=self.context)
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_state = self.node.create_publisher(JointState, topics.STATE, qos)
        self.pub_cmd = self.node.create_publisher(JointState, topics.NMPC_COMMAND, qos)
        self.t = -1.0
        self.stamp = None
        self.node.create_subscription(JointState, topics.STATE, self._on_state, qos)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on_state(self, msg) -> None:
        if all(math.isfinite(v) for v in msg.position):
            t = messages.stamp_seconds(msg.header.stamp)
            if t > self.t:
                self.t, self.stamp = t, msg.header.stamp

    def spin(self) -> None:
        """Handle everything that has arrived (one callback per spin_once)."""
        for _ in range(200):
            self.executor.spin_once(timeout_sec=0.0)

    def bad_states(self) -> None:
        stamp = self.stamp
        nan = messages.state_msg(0.0, [math.nan, 0.1, 0.0])
        nan.header.stamp = stamp
        wild = messages.state_msg(0.0, [3.0, 0.0, 0.0])  # theta = 3 rad: no kite state
        wild.header.stamp = stamp
        self.pub_state.publish(nan)
        self.pub_state.publish(wild)

    def bad_commands(self) -> None:
        self.pub_cmd.publish(messages.steering_msg(self.stamp, math.nan))
        self.pub_cmd.publish(messages.steering_msg(self.stamp, 50.0))

    def stale_burst(self, n: int = 20) -> None:
        for k in range(n):
            self.pub_cmd.publish(messages.steering_msg(
                messages.time_msg(max(self.t - 0.3 * (k + 1), 0.0)), 10.0))

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.context)


def _schedule(duration: float) -> list[Fault]:
    frac = {'bad_states': 0.13, 'bad_commands': 0.20, 'stale_burst': 0.27,
            'controller_kill': 0.40, 'recorder_kill': 0.67}
    return [Fault(name, round(f * duration, 1)) for name, f in frac.items()]


def run_chaos(cfg: RunConfig, restart_after_s: float = 3.0) -> dict:
    from kite_control.bag import read_run
    from kite_control.recording import recover
    cfg.monitor = 'gate'
    cfg.monitor_params = {'answer_timeout_s': 0.5, **cfg.monitor_params}
    loop = ClosedLoop(cfg)
    faults = _schedule(cfg.duration)
    state = {'injector': None, 'killed_controller_at': None, 'recorder_kill_t': None}
    bag2 = loop.out / 'bag_after_recorder_kill'

    def tick() -> None:
        inj: Injector = state['injector']
        inj.spin()
        if inj.stamp is None:
            return
        for f in faults:
            if f.done or inj.t < f.at_s:
                continue
            f.done = True
            f.info['t_s'] = inj.t
            loop.say(f"fault {f.name} at t = {inj.t:.1f} s")
            if f.name == 'bad_states':
                inj.bad_states()
            elif f.name == 'bad_commands':
                inj.bad_commands()
            elif f.name == 'stale_burst':
                inj.stale_burst()
            elif f.name == 'controller_kill':
                loop.expected_exits.add('controller')
                loop.procs['controller'].signal(signal.SIGKILL)
                state['killed_controller_at'] = inj.t
            elif f.name == 'recorder_kill':
                loop.expected_exits.add('recorder')
                loop.procs['recorder'].signal(signal.SIGKILL)
                loop.procs['recorder'].wait(10.0)
                state['recorder_kill_t'] = inj.t
                loop.procs['recorder_1'] = loop.procs.pop('recorder')
                loop.expected_exits.add('recorder_1')
                loop.start_node('recorder_2', loop.recorder_params(bag2, 'recorder_2'))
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
        state['injector'] = Injector(loop.domain)
        loop.wait(tick)
    except (RuntimeError, KeyboardInterrupt) as err:
        loop.errors.append(str(err) or type(err).__name__)
    finally:
        if state['injector'] is not None:
            state['injector'].close()
        loop.stop()

    report: dict = {'controller': cfg.controller, 'true': cfg.true, 'duration_s': cfg.duration,
                    'wall_time_s': loop.wall_time, 'errors': list(loop.errors),
                    'warnings': list(loop.warnings), 'faults': {}}
    promises: dict[str, bool] = {}
    # Recover the killed recorder's bag, then read both parts.
    rec_report = None
    if state['recorder_kill_t'] is not None:
        rec_report = recover(loop.bag)
    parts = [read_run(loop.bag)]
    if bag2.exists():
        parts.append(read_run(bag2))
    heights = np.concatenate([p.position.z for p in parts])
    u_applied = np.concatenate([np.asarray(p.plant_status.get('u_applied', []), float)
                                for p in parts])
    ms = [p.monitor_status for p in parts]
    override = np.concatenate([np.asarray(m.get('override', []), dtype=bool) for m in ms])
    override_t = np.concatenate([m.t for m in ms])
    h_min = float(parts[0].plant_status.get('h_min_m', [100.0])[0])
    steps = loop.steps
    recorded_states = int(sum(len(p.state.t) for p in parts))
    report.update({
        'min_height_m': float(heights.min()) if len(heights) else None,
        'time_below_hmin_s': float(np.count_nonzero(heights < h_min - HEIGHT_TOLERANCE_M) * cfg.Ts),
        'monitor_overrides': int(np.count_nonzero(override)),
        'messages': {'published_states': steps, 'recorded_states': recorded_states,
                     'recorded_per_bag': [p.counts for p in parts]},
    })
    promises['min_height'] = report['min_height_m'] is not None and \
        report['min_height_m'] >= h_min - HEIGHT_MARGIN_M
    # A node that had to be killed at shutdown keeps a plain run complete (a warning),
    # but under faults it is what this promise is about.
    promises['no_unexpected_exit'] = not loop.errors and not loop.warnings
    promises['applied_inputs_finite_and_bounded'] = bool(
        len(u_applied) and np.isfinite(u_applied).all() and np.abs(u_applied).max() <= 10.0)
    # Per fault.
    cs = [p.controller_status for p in parts]
    rej_states = max((int(np.nanmax(np.asarray(c.get('rejected_states', [0]), float)))
                      for c in cs if len(c.t)), default=0)
    mon_rej_states = max((int(np.nanmax(np.asarray(m.get('rejected_states', [0]), float)))
                          for m in ms if len(m.t)), default=0)
    mon_rej_cmds = max((int(np.nanmax(np.asarray(m.get('rejected_commands', [0]), float)))
                        for m in ms if len(m.t)), default=0)
    for f in faults:
        out = {'t_s': f.info.get('t_s'), 'injected': f.done}
        if f.name == 'bad_states':
            out.update(monitor_rejected_states=mon_rej_states,
                       controller_rejected_states=rej_states,
                       ok=f.done and mon_rej_states >= 2 and rej_states >= 2)
        elif f.name == 'bad_commands':
            out.update(monitor_rejected_commands=mon_rej_cmds, ok=f.done and mon_rej_cmds >= 2)
        elif f.name == 'stale_burst':
            out.update(ok=f.done and promises['applied_inputs_finite_and_bounded'])
        elif f.name == 'controller_kill':
            t0 = f.info.get('t_s', math.inf)
            window = (override_t > t0 + 0.5) & (override_t < t0 + restart_after_s)
            covered = bool(window.any() and override[window].all())
            after = np.concatenate([c.t for c in cs]) if cs else np.zeros(0)
            resumed = bool(np.any(after > t0 + restart_after_s))
            restarted = t0 + restart_after_s
            handed_back = bool(np.any(~override[override_t > restarted]))
            out.update(monitor_covered_the_gap=covered, controller_resumed=resumed,
                       handed_back=handed_back, ok=f.done and covered and resumed and handed_back)
        elif f.name == 'recorder_kill':
            t_kill = state['recorder_kill_t']
            st = parts[0].state.t
            expected = np.arange(0.0, (t_kill or 0.0) - LOSS_BOUND_S + 1e-9, cfg.Ts)
            have = np.round(st / cfg.Ts).astype(int) if len(st) else np.zeros(0, int)
            missing = sorted(set(np.round(expected / cfg.Ts).astype(int)) - set(have.tolist()))
            lost_s = (t_kill - float(st.max())) if len(st) and t_kill is not None else None
            out.update(recovered_states=int(len(st)), last_recovered_t_s=float(st.max())
                       if len(st) else None, lost_before_kill_s=lost_s,
                       missing_older_than_bound=len(missing),
                       recovery=None if rec_report is None else
                       {'intact': rec_report.intact, 'messages': rec_report.messages},
                       ok=f.done and not missing and rec_report is not None)
        report['faults'][f.name] = out
        promises[f'fault_{f.name}'] = bool(out['ok'])
    report['promises'] = promises
    report['ok'] = all(promises.values())
    with open(loop.out / 'chaos.json', 'w', encoding='utf-8') as fh:
        json.dump(report, fh, indent=2, default=float)
    return report


def main(argv: list[str] | None = None) -> None:
    ap = run_parser()
    ap.prog = 'kite-chaos'
    ap.description = __doc__.split('\n\n')[0] + ' Writes OUT/chaos.json.'
    ap.add_argument('--restart-after', type=float, default=3.0,
                    help='simulation seconds between the controller kill and its restart')
    args = ap.parse_args(argv)
    try:
        cfg = config_from_args(args)
        if cfg.out == Path('runs') / Path(args.controller).stem:
            cfg.out = Path('runs') / 'chaos'
        cfg.plot = False
        report = run_chaos(cfg, args.restart_after)
    except SettingsError as err:
        print(f'kite-chaos: {err}', file=sys.stderr)
        sys.exit(2)
    if args.json:
        print(json.dumps(report, indent=2, default=float))
    else:
        print(f"kite-chaos: min height {report['min_height_m']:.2f} m, below h_min "
              f"{report['time_below_hmin_s']:.1f} s, monitor overrides "
              f"{report['monitor_overrides']}, states recorded "
              f"{report['messages']['recorded_states']} of "
              f"{report['messages']['published_states']} published")
        for name, f in report['faults'].items():
            detail = ', '.join(f"{k} {v}" for k, v in f.items() if k not in ('ok', 'injected'))
            print(f"  {'ok  ' if f['ok'] else 'FAIL'} {name}: {detail}")
        for name, ok in report['promises'].items():
            if not ok:
                print(f"  broken promise: {name}")
    sys.exit(0 if report['ok'] else 1)


if __name__ == '__main__':
    main()

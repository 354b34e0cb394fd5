"""``kite-run``: one closed-loop run over ROS 2, recorded, with its summary and plot.

Starts the recorder, the controller and the plant as separate processes (as
``ros2 run kite_towing <exe>`` would) on a ROS domain of their own, waits for the
plant to finish, stops the others cleanly, and writes into ``--out``:

- ``bag/``: the rosbag2 recording (metadata.yaml + .mcap)
- ``summary.json``: the run's figures, computed from the bag alone
- ``trajectory.png``: phi-theta trajectory and time series
- ``params/*.yaml``: the ROS parameter files each node was started with
- ``logs/*.log``: each node's output (``logs/ros/``: the ROS log files)
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from kite_control.cli import OneLineParser
from kite_control.tools.launch import stop_signals_as_interrupt
from kite_control.tools.loop import (AUTH_MODES, CONTROLLER_STATES, ESTIMATOR_MODES,
                                     MONITOR_MODES, SOLVER_CHOICES, ClosedLoop, RunConfig,
                                     solver_design)
from kite_plant.params import SEED_MAX, KiteParameters, SettingsError, check_int, check_real
from kite_plant.simulator import DEFAULT_X_INIT_DEG
from kite_plant.topics import check_namespace


#: The command-line option of each field :func:`validate` checks (named in its errors).
CLI_OPTIONS = {
    'out': '--out', 'E0': '--E0', 'c_tilde': '--c-tilde', 'L': '--L', 'A': '--A',
    'h_min': '--h-min', 'rho': '--rho', 'x0_deg': '--x0', 'noise_std_deg': '--noise-std',
    'noise_seed': '--noise-seed', 'drift.E0_rate': '--drift-E0',
    'drift.c_tilde_rate': '--drift-c-tilde', 'wind.mean': '--wind-mean',
    'wind.amplitude': '--wind-amplitude', 'wind.frequency': '--wind-frequency',
    'wind.phase': '--wind-phase',
    'wind.turbulence.intensity': '--turbulence',
    'wind.turbulence.length_scale': '--turbulence-length', 'wind.turbulence.seed': '--seed',
    'duration': '--duration', 'command_timeout': '--command-timeout',
    'domain_id': '--domain-id', 'namespace': '--namespace',
    'controller': '--controller', 'design': '--controller',
    'recovery_after': '--recovery-after', 'compute_slowdown': '--compute-slowdown',
}


def cli_option(field: str) -> str | None:
    """The kite-run option a field of :func:`validate`'s errors comes from."""
    for name, option in CLI_OPTIONS.items():
        if field == name or field.startswith(name + '.'):
            return option
    return None


def run_summary(loop: ClosedLoop, bag: Path | None = None) -> dict:
    """The run's figures from its bag, written to summary.json (and the plot).

    ``recording_gaps`` / ``recording_loss_s`` [s]: the plant's samples the bag lacks (of
    the run's steps at its Ts); they do not make the run incomplete, but a run with
    gaps says so in the printed line."""
    from kite_control.analysis.figures import bag_figures, plot_trajectory
    from kite_control.bags.reader import read_run
    from kite_control.bags.gaps import recording_gaps
    cfg, bag = loop.cfg, bag or loop.bag
    if loop.errors and not (bag / 'metadata.yaml').exists():
        raise RuntimeError('; '.join(loop.errors))
    record = read_run(bag)
    summary = bag_figures(record, steps=loop.steps)
    gaps = recording_gaps([record], cfg.Ts, loop.steps)
    summary.update(gaps.summary_fields())
    summary.update(controller=cfg.controller, true=cfg.true, clock=cfg.clock,
                   wall_time_s=loop.wall_time, monitor=cfg.monitor, auth=cfg.auth,
                   compute_slowdown=cfg.compute_slowdown)
    if summary['crashed']:
        loop.say(f"the kite hit the water at t = {summary['crash_time_s']:.1f} s")
    crashed = summary['crashed']
    states = len(record.state.t)
    complete = (states == loop.steps and len(record.steering.t) >= loop.steps) or (
        crashed and len(record.thrust.t) == states - 1)
    summary['complete'] = bool(complete and not loop.errors)
    if loop.errors:
        summary['errors'] = loop.errors
    if loop.warnings:
        summary['warnings'] = loop.warnings
        loop.say('; '.join(loop.warnings))
    with open(loop.out / 'summary.json', 'w', encoding='utf-8') as f:
        json.dump(summary, f, indent=2)
    if cfg.plot:
        plot_trajectory(record, loop.out / 'trajectory.png',
                        title=f"{cfg.controller}, E0 {cfg.true.get('E0')}, "
                              f"c_tilde {cfg.true.get('c_tilde')}")
    lost = f", {gaps.describe()}" if gaps.missing else ''
    if summary['avg_thrust_kN'] is None:
        loop.say(f"done in {loop.wall_time:.1f} s: no samples recorded{lost} -> {loop.out}")
    else:
        loop.say(f"done in {loop.wall_time:.1f} s: avg thrust {summary['avg_thrust_kN']:.2f} kN,"
                 f" min height {summary['min_height_m']:.2f} m, "
                 f"below h_min {summary['time_below_hmin_s']:.1f} s, "
                 f"infeasible {summary['infeasible_steps']}, failed {summary['failed_steps']}, "
                 f"solve median {summary['solve_time_s']['median'] * 1e3:.1f} ms{lost} "
                 f"-> {loop.out}")
    return summary


def run_closed_loop(cfg: RunConfig) -> dict:
    """Run recorder, monitor, controller and plant; returns the summary (summary.json)."""
    loop = ClosedLoop(cfg)
    loop.run()
    return run_summary(loop)


def _triple(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(v) for v in text.replace(',', ' ').split()]
    except ValueError:
        parts = []
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(
            f'{text!r} is invalid: allowed three numbers "theta,phi,psi" in degrees')
    return parts[0], parts[1], parts[2]


def parser() -> argparse.ArgumentParser:
    ap = OneLineParser(
        epilog='--ros-args ...: everything after it goes to every node, after its params '
               'file (a -p there overrides the run\'s own parameter; run.json records it).',
        prog='kite-run',
        description='One closed-loop run over ROS 2 (plant, controller, recorder as separate '
                    'processes on their own ROS domain); writes OUT/bag, OUT/summary.json and '
                    'OUT/trajectory.png.')
    ap.add_argument('--controller', default='standard_1',
                    help='design name in config/ (standard_1, standard_2, standard_3, '
                         'multistage_1, multistage_2) or a YAML path (default standard_1)')
    ap.add_argument('--out', type=Path, default=None,
                    help='output folder (default runs/<controller>)')
    d = KiteParameters()
    g = ap.add_argument_group('true plant')
    g.add_argument('--E0', type=float, default=5.0, help='true glide ratio [-] (default 5)')
    g.add_argument('--c-tilde', type=float, default=0.028,
                   help='true steering loss coefficient [-] (default 0.028)')
    for name, unit in (('L', 'm'), ('A', 'm^2'), ('h_min', 'm'), ('rho', 'kg/m^3')):
        g.add_argument(f"--{name.replace('_', '-')}", dest=name, type=float, default=None,
                       help=f'true {name} [{unit}] (default {getattr(d, name):g})')
    g.add_argument('--x0', type=_triple, default=DEFAULT_X_INIT_DEG,
                   help='initial state "theta,phi,psi" [deg] (default 20,30,0)')
    g.add_argument('--noise-std', type=_triple, default=(0.0, 0.0, 0.0),
                   help='measurement noise std "theta,phi,psi" [deg] (default none)')
    g.add_argument('--noise-seed', type=int, default=0, help='measurement noise seed')
    g.add_argument('--drift-E0', type=float, default=0.0, help='E0 drift [1/s]')
    g.add_argument('--drift-c-tilde', type=float, default=0.0, help='c_tilde drift [1/s]')
    w = ap.add_argument_group('wind')
    w.add_argument('--wind', choices=('constant', 'sinusoid'), default='sinusoid',
                   help='wind model (default sinusoid: 10 + 5 sin(0.2 pi t) m/s)')
    w.add_argument('--wind-mean', type=float, default=10.0, help='mean wind [m/s]')
    w.add_argument('--wind-amplitude', type=float, default=5.0, help='sinusoid amplitude [m/s]')
    w.add_argument('--wind-frequency', type=float, default=0.1, help='sinusoid frequency [Hz]')
    w.add_argument('--wind-phase', type=float, default=0.0, help='sinusoid phase [rad]')
    w.add_argument('--turbulence', type=float, default=0.0,
                   help='turbulence intensity (std / mean wind) [-], 0 = off')
    w.add_argument('--turbulence-length', type=float, default=200.0,
                   help='turbulence length scale [m]')
    w.add_argument('--seed', type=int, default=0, help='turbulence seed')
    r = ap.add_argument_group('run')
    r.add_argument('--duration', type=float, default=150.0, help='run length [s] (default 150)')
    r.add_argument('--clock', choices=('lockstep', 'realtime'), default='lockstep',
                   help='lockstep (deterministic) or realtime (wall clock at Ts)')
    r.add_argument('--solver', choices=SOLVER_CHOICES, default='auto',
                   help='auto (default): in real time a design with a shipped <design>_fast '
                        'variant (standard_1, multistage_1) runs on it, else the design as '
                        'configured; design: as configured (IPOPT); fast: <design>_fast')
    r.add_argument('--command-timeout', type=float, default=30.0,
                   help='lock-step: wall time the plant waits for a command [s] (the monitor '
                        'waits two thirds of it for the controller)')
    r.add_argument('--monitor', choices=MONITOR_MODES, default='gate',
                   help='height-safety monitor: gate (between controller and plant, '
                        'overrides when needed; default), observe (reports only), off')
    r.add_argument('--domain-id', type=int, default=None,
                   help='ROS_DOMAIN_ID (default: a free one in 1..100)')
    r.add_argument('--namespace', default='',
                   help="ROS namespace of the whole loop, e.g. boat1: /boat1/kite/state, "
                        "/boat1/clock, ... (so several loops can share a domain; the same "
                        "as --ros-args -r __ns:=/boat1)")
    r.add_argument('--estimator', choices=ESTIMATOR_MODES, default='off',
                   help='on: the estimator node (EKF of state, E0, c_tilde, wind) runs '
                        'beside the loop; kite/estimate is recorded and summarised')
    r.add_argument('--controller-state', choices=CONTROLLER_STATES, default='',
                   help="estimate: the controller solves from the estimator's state "
                        "(switches the estimator on); default: the design's state_source "
                        '(measured unless the design says estimate)')
    r.add_argument('--auth', choices=AUTH_MODES, default='hmac',
                   help='hmac (default): states, commands and statuses signed with a '
                        'per-run key, anything else refused; off: no tags')
    r.add_argument('--compute-slowdown', type=float, default=1.0,
                   help="test and benchmark knob: the controller's every step takes this "
                        'many times its compute time, as on a slower computer (default 1 = '
                        'off)')
    r.add_argument('--recovery-after', type=int, default=3,
                   help='samples without a command before the plant flies its own '
                        'recovery law (0: never; default 3)')
    r.add_argument('--no-plot', action='store_true', help='skip trajectory.png')
    r.add_argument('--quiet', action='store_true', help='print only errors')
    r.add_argument('--json', action='store_true', help='print the summary as JSON')
    return ap


def _check_unused_numbers(args: argparse.Namespace) -> None:
    """The numbers the run may not use (the sinusoid's with a constant wind, the
    turbulence's without turbulence) are refused when bad all the same."""
    check_real('wind.amplitude', args.wind_amplitude, 0.0, 60.0)
    check_real('wind.frequency', args.wind_frequency, 0.0, 100.0)
    check_real('wind.phase', args.wind_phase, -2 * math.pi, 2 * math.pi)
    check_real('wind.turbulence.length_scale', args.turbulence_length, 1.0, 1e5)
    check_int('wind.turbulence.seed', args.seed, 0, SEED_MAX)


def config_from_args(args: argparse.Namespace) -> RunConfig:
    true = {'E0': args.E0, 'c_tilde': args.c_tilde}
    for name in ('L', 'A', 'h_min', 'rho'):
        if getattr(args, name) is not None:
            true[name] = getattr(args, name)
    wind = {'kind': args.wind, 'mean': args.wind_mean}
    if args.wind == 'sinusoid':
        wind.update(amplitude=args.wind_amplitude, frequency=args.wind_frequency)
        if args.wind_phase:
            wind['phase'] = args.wind_phase
    _check_unused_numbers(args)
    if args.turbulence != 0:   # (NaN and negative values too: validate() refuses them)
        wind['turbulence'] = {'intensity': args.turbulence,
                              'length_scale': args.turbulence_length, 'seed': args.seed}
    drift = {}
    if args.drift_E0 != 0:
        drift['E0_rate'] = args.drift_E0
    if args.drift_c_tilde != 0:
        drift['c_tilde_rate'] = args.drift_c_tilde
    controller = solver_design(args.controller, args.clock, args.solver)
    name = Path(controller).stem
    return RunConfig(controller=controller, out=args.out or Path('runs') / name,
                     true=true, wind=wind, x0_deg=args.x0, noise_std_deg=args.noise_std,
                     noise_seed=args.noise_seed, drift=drift, duration=args.duration,
                     clock=args.clock, command_timeout=args.command_timeout,
                     monitor=args.monitor, auth=args.auth,
                     recovery_after=args.recovery_after,
                     compute_slowdown=args.compute_slowdown,
                     domain_id=args.domain_id, namespace=args.namespace,
                     estimator=args.estimator, controller_state=args.controller_state,
                     plot=not args.no_plot,
                     quiet=args.quiet or args.json)


def split_ros_args(argv: list[str]) -> tuple[list[str], list[str]]:
    """kite-run's own arguments, and those after ``--ros-args`` (for every node, after the
    node's params file: ``--ros-args --log-level debug``, ``-p name:=value``)."""
    if '--ros-args' not in argv:
        return argv, []
    i = argv.index('--ros-args')
    return argv[:i], argv[i + 1:]


def take_namespace(ros_args: list[str], namespace: str) -> tuple[list[str], str]:
    """``ros_args`` without a namespace remapping (``-r __ns:=/boat1``), and the loop's
    namespace: ``namespace`` (kite-run's ``--namespace``), else the remapping's; both
    given and different is a SettingsError."""
    rest: list[str] = []
    found = None
    i = 0
    while i < len(ros_args):
        arg = ros_args[i]
        if arg in ('-r', '--remap') and i + 1 < len(ros_args) \
                and ros_args[i + 1].startswith('__ns:='):
            found = ros_args[i + 1][len('__ns:='):]
            i += 2
            continue
        rest.append(arg)
        i += 1
    ns = check_namespace(namespace)
    if found is not None:
        theirs = check_namespace(found, 'namespace (-r __ns:=)')
        if ns and theirs != ns:
            raise SettingsError('namespace', f'{namespace!r} and __ns:={found}',
                                'one namespace (--namespace or -r __ns:=, not two)')
        ns = theirs
    return rest, ns


def main(argv: list[str] | None = None) -> None:
    own, ros_args = split_ros_args(list(sys.argv[1:] if argv is None else argv))
    args = parser().parse_args(own)
    stop_signals_as_interrupt()
    try:
        cfg = config_from_args(args)
        cfg.ros_args, cfg.namespace = take_namespace(ros_args, cfg.namespace)
        if cfg.controller != args.controller and not cfg.quiet:
            print(f'kite-run: --solver {args.solver} --clock {args.clock}: {args.controller} '
                  f'runs on its fast path, {cfg.controller} (--solver design keeps the '
                  f'design as configured)', file=sys.stderr)
        summary = run_closed_loop(cfg)
    except SettingsError as err:
        option = cli_option(err.field)
        print(f'kite-run: {err}' + (f' (option {option})' if option else ''), file=sys.stderr)
        sys.exit(2)
    except RuntimeError as err:
        print(f'kite-run: {err}', file=sys.stderr)
        sys.exit(1)
    except OSError as err:
        print(f'kite-run: cannot write {err.filename or args.out}: {err.strerror or err}',
              file=sys.stderr)
        sys.exit(1)
    if args.json:
        print(json.dumps(summary, indent=2))
    if not summary.get('complete'):
        print('kite-run: the run is incomplete: ' + '; '.join(summary.get('errors', [])),
              file=sys.stderr)
        sys.exit(1)


if __name__ == '__main__':
    main()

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
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import yaml

from kite_control.tools.launch import (DomainLock, NodeProcess, check_domain_id, node_command,
                                 ros_environment, stop_signals_as_interrupt)
from kite_control.tools.provenance import code_fingerprint
from kite_control.design.settings import available_designs, load_controller_settings
from kite_plant import topics
from kite_plant.auth import write_key
from kite_control.tools.cli import OneLineParser, check_out_dir
from kite_plant.params import SEED_MAX, KiteParameters, SettingsError, check_int, check_real
from kite_plant.simulator import (DEFAULT_X_INIT_DEG, check_drift, check_noise_std_deg,
                                  check_x0_deg)


MONITOR_MODES = ('gate', 'observe', 'off')
AUTH_MODES = ('hmac', 'off')


@dataclass
class RunConfig:
    """A closed-loop run: controller design, true plant, wind, initial state, clock."""

    controller: str = 'standard_1'
    out: Path = Path('runs/standard_1')
    true: dict = field(default_factory=lambda: {'E0': 5.0, 'c_tilde': 0.028})
    wind: dict = field(default_factory=lambda: {'kind': 'sinusoid', 'mean': 10.0,
                                                'amplitude': 5.0, 'frequency': 0.1})
    x0_deg: tuple[float, float, float] = DEFAULT_X_INIT_DEG
    noise_std_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    noise_seed: int = 0
    drift: dict = field(default_factory=dict)
    duration: float = 150.0
    Ts: float = 0.3
    clock: str = 'lockstep'
    command_timeout: float = 30.0
    monitor: str = 'gate'
    monitor_params: dict = field(default_factory=dict)
    domain_id: int | None = None
    auth: str = 'hmac'
    recovery_after: int = 3
    plot: bool = True
    quiet: bool = False

    def startup_timeout(self) -> float:
        """Wall time the plant gives the first answer [s]: a multi-stage cold start on
        a loaded machine takes about a minute, and a lock-step sample 0 flown without
        the controller's command is no longer the controller's run."""
        return max(STARTUP_TIMEOUT_S, self.command_timeout)

    def plant_parameters(self) -> dict:
        p = {'clock_mode': self.clock, 'Ts': self.Ts, 'duration': self.duration,
             'x0_deg': [float(v) for v in self.x0_deg],
             'noise_std_deg': [float(v) for v in self.noise_std_deg],
             'noise_seed': int(self.noise_seed),
             'command_timeout': self.command_timeout,
             'startup_timeout': self.startup_timeout(),
             'state_subscribers': 2, 'record_subscribers': 1,
             'recovery_after': int(self.recovery_after)}
        p.update({k: float(v) for k, v in self.true.items()})
        w = dict(self.wind)
        turb = w.pop('turbulence', None)
        for k, v in w.items():
            p[f'wind.{k}'] = v if k == 'kind' else float(v)
        if turb:
            p['wind.turbulence.intensity'] = float(turb.get('intensity', 0.0))
            p['wind.turbulence.length_scale'] = float(turb.get('length_scale', 200.0))
            p['wind.turbulence.seed'] = int(turb.get('seed', 0))
        for k, v in self.drift.items():
            p[f'drift.{k}'] = float(v)
        return p


SOLVER_CHOICES = ('auto', 'design', 'fast')
STARTUP_TIMEOUT_S = 120.0  # least wall time the plant gives the first answer


def solver_design(controller: str, clock: str, solver: str) -> str:
    """The design ``kite-run --solver`` runs: ``design`` keeps ``controller``; ``fast``
    takes its shipped ``<controller>_fast`` variant; ``auto`` takes that variant in real
    time when the design itself is solved by IPOPT (a multi-stage IPOPT step takes
    several samples), else keeps ``controller``."""
    if solver not in SOLVER_CHOICES:
        raise SettingsError('solver', solver, f'one of {list(SOLVER_CHOICES)}')
    if solver == 'design' or controller.endswith('_fast'):
        return controller
    fast = f'{Path(controller).stem}_fast'
    shipped = fast in available_designs() and Path(controller).suffix not in ('.yaml', '.yml')
    if solver == 'fast':
        if not shipped:
            have = [d for d in available_designs() if d.endswith('_fast')]
            raise SettingsError('solver', solver,
                                f'a design with a shipped fast variant ({", ".join(have)})')
        return fast
    if clock == 'realtime' and shipped and \
            load_controller_settings(controller).solver.backend == 'ipopt':
        return fast
    return controller


#: The command-line option of each field :func:`validate` checks (named in its errors).
CLI_OPTIONS = {
    'out': '--out', 'E0': '--E0', 'c_tilde': '--c-tilde', 'L': '--L', 'A': '--A',
    'h_min': '--h-min', 'rho': '--rho', 'x0_deg': '--x0', 'noise_std_deg': '--noise-std',
    'noise_seed': '--noise-seed', 'drift.E0_rate': '--drift-E0',
    'drift.c_tilde_rate': '--drift-c-tilde', 'wind.mean': '--wind-mean',
    'wind.amplitude': '--wind-amplitude', 'wind.frequency': '--wind-frequency',
    'wind.turbulence.intensity': '--turbulence',
    'wind.turbulence.length_scale': '--turbulence-length', 'wind.turbulence.seed': '--seed',
    'duration': '--duration', 'command_timeout': '--command-timeout',
    'domain_id': '--domain-id', 'controller': '--controller', 'design': '--controller',
    'recovery_after': '--recovery-after',
}
#: The plant's range of ``command_timeout`` [s] (``plant_node``).
COMMAND_TIMEOUT_RANGE = (0.001, 3600.0)


def cli_option(field: str) -> str | None:
    """The kite-run option a field of :func:`validate`'s errors comes from."""
    for name, option in CLI_OPTIONS.items():
        if field == name or field.startswith(name + '.'):
            return option
    return None


def validate(cfg: RunConfig) -> None:
    """Refuse bad input before any process starts, naming the field and the range."""
    check_out_dir('out', cfg.out)
    KiteParameters(**cfg.true)
    check_real('duration', cfg.duration, 0.0, 1e6, low_open=True)
    check_real('Ts', cfg.Ts, 0.01, 10.0)
    check_x0_deg('x0_deg', cfg.x0_deg)
    check_noise_std_deg('noise_std_deg', cfg.noise_std_deg)
    check_int('noise_seed', cfg.noise_seed, 0, SEED_MAX)
    check_drift('drift', cfg.drift)
    check_real('command_timeout', cfg.command_timeout, *COMMAND_TIMEOUT_RANGE)
    from kite_plant.wind import wind_from_settings
    wind_from_settings(cfg.wind)
    if cfg.clock not in ('lockstep', 'realtime'):
        raise SettingsError('clock', cfg.clock, "one of ['lockstep', 'realtime']")
    if cfg.monitor not in MONITOR_MODES:
        raise SettingsError('monitor', cfg.monitor, f"one of {list(MONITOR_MODES)}")
    if cfg.domain_id is not None:
        check_domain_id(cfg.domain_id)
    if cfg.auth not in AUTH_MODES:
        raise SettingsError('auth', cfg.auth, f"one of {list(AUTH_MODES)}")
    check_int('recovery_after', cfg.recovery_after, 0, 100000)
    from kite_control.design.factory import check_design
    check_design(load_controller_settings(cfg.controller))


def _write_params(path: Path, node: str, params: dict) -> Path:
    with open(path, 'w', encoding='utf-8') as f:
        yaml.safe_dump({node: {'ros__parameters': params}}, f, sort_keys=False)
    return path


def stop_problem(name: str, code: int, flown: bool) -> str | None:
    """What a node's exit status at the end of a run means: ``None`` for a clean stop
    (0, or ended by SIGINT), ``'warning'`` for a node other than a recorder that had to
    be terminated or killed after the plant had flown every sample (its messages are in
    the bag; the recorders stop last and are judged by their own status), else
    ``'error'``, which marks the run incomplete."""
    if code in (0, -2, 130):
        return None
    if flown and not name.startswith('recorder') and code in (-9, -15):
        return 'warning'
    return 'error'


class ClosedLoop:
    """The processes of one closed-loop run and their wiring.

    ``start()`` brings up recorder, monitor, controller and plant in that order;
    ``wait()`` returns when the plant has finished (``on_tick`` is called every 50 ms,
    e.g. by a fault injector); ``stop()`` ends the rest, recorder last. Processes
    named in ``expected_exits`` may die without the run counting as failed.
    """

    def __init__(self, cfg: RunConfig) -> None:
        validate(cfg)
        self.cfg = cfg
        self.out = out = Path(cfg.out)
        self.bag = out / 'bag'
        if self.bag.exists():
            shutil.rmtree(self.bag)
        for sub in ('params', 'logs'):
            (out / sub).mkdir(parents=True, exist_ok=True)
        self.steps = int(round(cfg.duration / cfg.Ts))
        self.lockstep = cfg.clock == 'lockstep'
        self.monitor = cfg.monitor != 'off'
        self.gate = cfg.monitor == 'gate'
        self.procs: dict[str, NodeProcess] = {}
        self.errors: list[str] = []
        self.warnings: list[str] = []
        self.expected_exits: set[str] = set()
        self.say = (lambda *a: None) if cfg.quiet else (
            lambda *a: print('[kite-run]', *a, flush=True))
        # Who listens to what: the recorder hears everything; the monitor hears the state
        # and the controller's command (gate: on its own topic, remapped), feeds the plant.
        plant_params = cfg.plant_parameters()
        plant_params['state_subscribers'] = 2 + int(self.monitor)
        # The run's secret: states, commands and statuses are signed with it (a folder
        # of its own, mode 0700, outside OUT so that no results folder carries it).
        self.key_file = (write_key(tempfile.mkdtemp(prefix='kite_key_'))
                         if cfg.auth == 'hmac' else None)
        auth = {'auth_key_file': str(self.key_file) if self.key_file else ''}
        self.params = {
            'plant': _write_params(out / 'params' / 'plant.yaml', 'kite_plant',
                                   {**plant_params, **auth, 'use_sim_time': False,
                                    'command_signer': 'monitor' if self.gate else 'controller'}),
            'controller': _write_params(
                out / 'params' / 'nmpc.yaml', 'kite_nmpc',
                {'design': cfg.controller, 'clock_mode': cfg.clock,
                 'command_subscribers': 2 + int(cfg.monitor == 'observe'),
                 'status_subscribers': 1, **auth, 'use_sim_time': False}),
        }
        self.recorded = list(topics.RECORDED_TOPICS)
        if self.monitor:
            self.recorded += list(topics.MONITOR_TOPICS)
        if self.gate:
            self.recorded.append(topics.NMPC_COMMAND)
        self.params['recorder'] = self.recorder_params(self.bag, 'recorder')
        true = KiteParameters(**cfg.true)
        self.params['monitor'] = _write_params(
            out / 'params' / 'monitor.yaml', 'kite_monitor',
            {'mode': 'gate' if self.gate else 'observe', 'clock_mode': cfg.clock,
             'Ts': cfg.Ts, 'h_min': true.h_min, 'L': true.L, 'u_max': true.u_max,
             'output_subscribers': 2, 'use_sim_time': self.lockstep,
             'answer_timeout_s': 2.0 * cfg.command_timeout / 3.0,
             'startup_timeout_s': 2.0 * cfg.startup_timeout() / 3.0, **auth,
             **cfg.monitor_params})
        with open(out / 'run.json', 'w', encoding='utf-8') as f:
            json.dump({'controller': cfg.controller, 'true': cfg.true, 'wind': cfg.wind,
                       'x0_deg': list(cfg.x0_deg), 'duration_s': cfg.duration, 'Ts_s': cfg.Ts,
                       'clock': cfg.clock, 'monitor': cfg.monitor,
                       'noise_std_deg': list(cfg.noise_std_deg), 'drift': cfg.drift,
                       'auth': cfg.auth, 'recovery_after': cfg.recovery_after,
                       'code': code_fingerprint()}, f, indent=2)
        self._lock: DomainLock | None = None
        self._starts: dict[str, int] = {}
        self.env: dict[str, str] = {}

    def drop_key(self) -> None:
        """Remove the run's secret once its nodes are stopped."""
        if self.key_file is not None:
            shutil.rmtree(self.key_file.parent, ignore_errors=True)
            self.key_file = None

    def recorder_params(self, bag: Path, name: str) -> Path:
        signers = topics.SIGNERS_GATED if self.gate else topics.SIGNERS_DIRECT
        return _write_params(self.out / 'params' / f'{name}.yaml', 'kite_recorder',
                             {'output': str(bag.resolve()), 'topics': self.recorded,
                              'use_sim_time': self.lockstep,
                              'auth_key_file': str(self.key_file) if self.key_file else '',
                              'signers': [f'{t}:{r}' for t, r in signers.items()]})

    @property
    def domain(self) -> int:
        assert self._lock is not None and self._lock.domain is not None
        return self._lock.domain

    def _on_line(self, name: str, line: str) -> None:
        if name == 'plant' and 'progress' in line and not self.cfg.quiet:
            print(f'[kite-run] {line.split("] ")[-1]}', flush=True)

    def start_node(self, name: str, params: Path | None = None) -> NodeProcess:
        exe = {'plant': 'plant_node', 'controller': 'nmpc_node', 'monitor': 'monitor_node'
               }.get(name, 'recorder_node')
        extra = (['-r', f'{topics.STEERING_CMD}:={topics.NMPC_COMMAND}']
                 if name == 'controller' and self.gate else [])
        argv = node_command(exe) + ['--ros-args', '--params-file',
                                    str(params or self.params[name]), *extra]
        self._starts[name] = self._starts.get(name, 0) + 1
        n = self._starts[name]
        log = self.out / 'logs' / (f'{name}.log' if n == 1 else f'{name}.{n}.log')
        proc = NodeProcess(name, argv, self.env, log, self._on_line)
        # Registered before it starts: a stop signal arriving while it starts (a study
        # stopped just then) still finds it, instead of leaving it running on its own.
        self.procs[name] = proc
        proc.start()
        if exe == 'recorder_node' and not proc.wait_for_line('kite_recorder ready', 60.0):
            raise RuntimeError(f'the {name} did not start: see {proc.log_path}')
        return proc

    def start(self) -> None:
        """Take a free domain (no live nodes on it), then start the nodes. A kite-run
        started by a runner (kite-study) stops like on Ctrl-C once that runner is gone,
        also after its ``kill -9`` (ParentWatch; each node watches this process)."""
        import _thread
        from kite_control.tools.launch import RUNNER_GRACE_S, ParentWatch
        self.t_start = time.monotonic()
        self._watch = ParentWatch(_thread.interrupt_main, grace_s=RUNNER_GRACE_S)
        if self._watch.gone():
            raise KeyboardInterrupt('the starting process is gone')
        self._watch.start()
        self._lock = DomainLock(self.cfg.domain_id)
        self.env = {**ros_environment(self.domain, self.out / 'logs' / 'ros'),
                    **self._lock.environment()}
        cfg = self.cfg
        self.say(f"{cfg.controller} on E0 {cfg.true.get('E0')}, c_tilde "
                 f"{cfg.true.get('c_tilde')}, {cfg.wind.get('kind')} wind, {self.steps} "
                 f"samples, {cfg.clock}, monitor {cfg.monitor}, ROS_DOMAIN_ID {self.domain}")
        self.start_node('recorder')
        if self.monitor:
            self.start_node('monitor')
        self.start_node('controller')
        self.start_node('plant')

    def wait(self, on_tick: Callable[[], None] | None = None) -> None:
        plant = self.procs['plant']
        budget = 120.0 + self.steps * (self.cfg.command_timeout + 1.0)
        while plant.returncode is None:
            for name, proc in self.procs.items():
                if name != 'plant' and name not in self.expected_exits \
                        and proc.returncode is not None:
                    raise RuntimeError(f"the {name} exited early with status "
                                       f"{proc.returncode}: see {proc.log_path}")
            if time.monotonic() - self.t_start > budget:
                raise RuntimeError(f'the run took longer than {budget:.0f} s')
            if on_tick is not None:
                on_tick()
            time.sleep(0.05)
        if plant.returncode != 0:
            self.errors.append(f'the plant exited with status {plant.returncode}: see '
                               f'{plant.log_path}')

    def stop(self) -> None:
        """Stop every process, the recorder(s) last, so they see every message; the
        others get SIGINT together first (their stops overlap instead of adding up)."""
        from signal import SIGINT
        order = sorted(self.procs, key=lambda n: n.startswith('recorder'))
        plant = self.procs.get('plant')
        flown = plant is not None and plant.returncode == 0 and not self.errors
        expected = {name: name in self.expected_exits and proc.returncode is not None
                    for name, proc in self.procs.items()}
        for name in order:
            if not name.startswith('recorder'):
                self.procs[name].signal(SIGINT)
        for name in order:
            proc = self.procs[name]
            code = proc.stop()
            if name == 'plant' or expected[name]:
                continue
            problem = stop_problem(name, code, flown)
            if problem is not None:
                (self.errors if problem == 'error' else self.warnings).append(
                    f'the {name} stopped with status {code}: see {proc.log_path}')
        if self._lock is not None:
            self._lock.release()
        if getattr(self, '_watch', None) is not None:
            self._watch.stop()
        self.wall_time = time.monotonic() - getattr(self, 't_start', time.monotonic())

    def run(self, on_tick: Callable[[], None] | None = None) -> None:
        try:
            self.start()
            self.wait(on_tick)
        except (RuntimeError, KeyboardInterrupt) as err:
            self.errors.append(str(err) or type(err).__name__)
        finally:
            self.stop()
            self.drop_key()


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
                   wall_time_s=loop.wall_time, monitor=cfg.monitor, auth=cfg.auth)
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
    r.add_argument('--auth', choices=AUTH_MODES, default='hmac',
                   help='hmac (default): states, commands and statuses signed with a '
                        'per-run key, anything else refused; off: no tags')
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
                     domain_id=args.domain_id, plot=not args.no_plot,
                     quiet=args.quiet or args.json)


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    stop_signals_as_interrupt()
    try:
        cfg = config_from_args(args)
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

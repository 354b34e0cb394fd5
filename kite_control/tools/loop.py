"""One closed loop's processes (ROS-free): :class:`RunConfig` says what to fly, :func:`validate`
refuses bad input before anything starts, and :class:`ClosedLoop` starts the recorder,
monitor, controller and plant as separate processes (as ``ros2 run kite_towing <exe>``
would) on a ROS domain of their own, waits for the plant, and stops the rest, the recorder
last. ``kite-run`` (:mod:`kite_control.tools.run`) is its command line.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import yaml

from kite_control.cli import check_out_dir
from kite_control.design.settings import available_designs, load_controller_settings
from kite_control.tools.domains import DomainLock, check_domain_id
from kite_control.tools.launch import NodeProcess, node_command, ros_environment
from kite_control.tools.loop_nodes import loop_nodes, recorder_parameters
from kite_control.tools.provenance import code_fingerprint
from kite_plant.auth import write_key
from kite_plant.params import (SEED_MAX, TS_DEFAULT, TS_RANGE, KiteParameters,
                               SettingsError, check_int, check_real)
from kite_plant.simulator import DEFAULT_X_INIT_DEG, check_drift, check_noise_std_deg, check_x0_deg
from kite_plant.topics import check_namespace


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
    Ts: float = TS_DEFAULT
    clock: str = 'lockstep'
    command_timeout: float = 30.0
    monitor: str = 'gate'
    monitor_params: dict = field(default_factory=dict)
    domain_id: int | None = None
    #: ROS namespace of the whole loop ('' = none): ``boat1`` -> /boat1/kite/state, ...
    namespace: str = ''
    auth: str = 'hmac'
    #: 'on': the estimator node runs beside the loop (kite/estimate, recorded)
    estimator: str = 'off'
    #: 'estimate': the controller solves from the estimator's state (estimator on);
    #: '' takes the design's ``state_source`` (measured unless it says estimate)
    controller_state: str = ''
    recovery_after: int = 3
    compute_slowdown: float = 1.0
    #: [s] the longest lock-step wait for one command while the controller beats (a
    #: multi-stage step with all its retries took up to 73 s here).
    heartbeat_max_s: float = 600.0
    ros_args: list = field(default_factory=list)
    plot: bool = True
    quiet: bool = False

    def startup_timeout(self) -> float:
        """Wall time the plant gives the first answer [s]: a multi-stage cold start on
        a loaded machine takes about a minute, and a lock-step sample 0 flown without
        the controller's command is no longer the controller's run."""
        return max(STARTUP_TIMEOUT_S, self.command_timeout)

    def plant_parameters(self) -> dict:
        p = {'clock_mode': self.clock, 'Ts': float(self.Ts), 'duration': float(self.duration),
             'x0_deg': [float(v) for v in self.x0_deg],
             'noise_std_deg': [float(v) for v in self.noise_std_deg],
             'noise_seed': int(self.noise_seed),
             'command_timeout': self.command_timeout,
             'heartbeat_max_s': self.heartbeat_max_s,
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
ESTIMATOR_MODES = ('off', 'on')
CONTROLLER_STATES = ('measured', 'estimate')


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


#: The plant's range of ``command_timeout`` [s] (``plant_node``).
COMMAND_TIMEOUT_RANGE = (0.001, 3600.0)


def validate(cfg: RunConfig) -> None:
    """Refuse bad input before any process starts, naming the field and the range."""
    check_out_dir('out', cfg.out)
    KiteParameters(**cfg.true)
    check_real('duration', cfg.duration, 0.0, 1e6, low_open=True)
    check_real('Ts', cfg.Ts, *TS_RANGE)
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
    cfg.namespace = check_namespace(cfg.namespace)
    if cfg.estimator not in ESTIMATOR_MODES:
        raise SettingsError('estimator', cfg.estimator, f'one of {list(ESTIMATOR_MODES)}')
    design = load_controller_settings(cfg.controller)
    if not cfg.controller_state:
        cfg.controller_state = design.state_source
    if cfg.controller_state not in CONTROLLER_STATES:
        raise SettingsError('controller_state', cfg.controller_state,
                            f'one of {list(CONTROLLER_STATES)}')
    if design.adaptation is not None or cfg.controller_state == 'estimate':
        cfg.estimator = 'on'   # an adaptive tree, or a controller on estimated states
    if cfg.auth not in AUTH_MODES:
        raise SettingsError('auth', cfg.auth, f"one of {list(AUTH_MODES)}")
    check_int('recovery_after', cfg.recovery_after, 0, 100000)
    check_real('compute_slowdown', cfg.compute_slowdown, 1.0, 100.0)
    check_real('heartbeat_max_s', cfg.heartbeat_max_s, 0.001, 1e5)
    from kite_control.design.factory import check_design
    check_design(design)
    if abs(design.Ts - cfg.Ts) > 1e-9:
        raise SettingsError('Ts', design.Ts, f"the plant's sample time {cfg.Ts:g} s: design "
                            f"{design.name} samples at {design.Ts:g} s")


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
        # The run's secret: states, commands and statuses are signed with it (a folder
        # of its own, mode 0700, outside OUT so that no results folder carries it).
        self.key_file = (write_key(tempfile.mkdtemp(prefix='kite_key_'))
                         if cfg.auth == 'hmac' else None)
        self.nodes = loop_nodes(cfg, self.bag, str(self.key_file) if self.key_file else '')
        self.recorded = list(self.nodes['recorder'].parameters['topics'])
        self.params = {role: _write_params(out / 'params' / spec.params_file, spec.full_name,
                                           spec.parameters)
                       for role, spec in self.nodes.items()}
        with open(out / 'run.json', 'w', encoding='utf-8') as f:
            json.dump({'controller': cfg.controller, 'true': cfg.true, 'wind': cfg.wind,
                       'x0_deg': list(cfg.x0_deg), 'duration_s': cfg.duration, 'Ts_s': cfg.Ts,
                       'clock': cfg.clock, 'monitor': cfg.monitor, 'namespace': cfg.namespace,
                       'estimator': cfg.estimator, 'controller_state': cfg.controller_state,
                       'noise_std_deg': list(cfg.noise_std_deg), 'noise_seed': cfg.noise_seed,
                       'drift': cfg.drift,
                       'auth': cfg.auth, 'recovery_after': cfg.recovery_after,
                       'compute_slowdown': cfg.compute_slowdown, 'ros_args': cfg.ros_args,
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
        """The parameter file of another recorder of this loop, recording to ``bag``."""
        params = recorder_parameters(self.cfg, bag,
                                     str(self.key_file) if self.key_file else '')
        return _write_params(self.out / 'params' / f'{name}.yaml',
                             self.nodes['recorder'].full_name, params)

    @property
    def domain(self) -> int:
        assert self._lock is not None and self._lock.domain is not None
        return self._lock.domain

    def _on_line(self, name: str, line: str) -> None:
        if name == 'plant' and 'progress' in line and not self.cfg.quiet:
            print(f'[kite-run] {line.split("] ")[-1]}', flush=True)

    def start_node(self, name: str, params: Path | None = None) -> NodeProcess:
        spec = self.nodes.get(name, self.nodes['recorder'])   # (recorder_2: a recorder)
        extra = [a for src, dst in spec.remappings for a in ('-r', f'{src}:={dst}')]
        if spec.namespace:
            extra += ['-r', f'__ns:=/{spec.namespace}']
        argv = node_command(spec.executable) + ['--ros-args', '--params-file',
                                                str(params or self.params[name]), *extra,
                                                *self.cfg.ros_args]
        exe = spec.executable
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
        from kite_control.tools.launch import RUNNER_GRACE_S
        from kite_plant.parent_watch import ParentWatch
        self.t_start = time.monotonic()
        self._watch = ParentWatch(_thread.interrupt_main, grace_s=RUNNER_GRACE_S)
        if self._watch.gone():
            raise KeyboardInterrupt('the starting process is gone')
        self._watch.start()
        self._lock = DomainLock(self.cfg.domain_id, self.cfg.namespace)
        self.env = {**ros_environment(self.domain, self.out / 'logs' / 'ros'),
                    **self._lock.environment()}
        cfg = self.cfg
        self.say(f"{cfg.controller} on E0 {cfg.true.get('E0')}, c_tilde "
                 f"{cfg.true.get('c_tilde')}, {cfg.wind.get('kind')} wind, {self.steps} "
                 f"samples, {cfg.clock}, monitor {cfg.monitor}, ROS_DOMAIN_ID {self.domain}")
        self.start_node('recorder')
        if self.monitor:
            self.start_node('monitor')
        if 'estimator' in self.nodes:
            self.start_node('estimator')
        self.start_node('controller')
        self.start_node('plant')
        self.start_node('manager')

    def wait(self, on_tick: Callable[[], None] | None = None) -> None:
        plant = self.procs['plant']
        # Each sample waits at most the command timeout, or while the controller beats,
        # heartbeat_max_s: the plant ends every wait; this only catches a plant that hangs.
        per_sample = max(self.cfg.command_timeout, self.cfg.heartbeat_max_s) + 1.0
        budget = 120.0 + self.steps * per_sample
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

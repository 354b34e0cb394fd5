"""``kite-study``: the closed-loop study of SPEC section 3 through the real nodes.

- ``kite-study table2 --out DIR``: the settled orbit's average thrust per period for
  N = 20 .. 100 (exact model, constant wind 10 m/s) beside the periodic OCP.
- ``kite-study table4 --out DIR``: nine true-parameter cases by five controllers,
  sinusoidal wind, 150 s.
- ``kite-study grid FILE --out DIR``: a custom grid (YAML) of cases by controllers.

Every run is one ``kite-run`` process (lock-step, its own ROS domain, its own bag in
DIR/runs/<id>/); up to ``--jobs`` run at once (``--engine ray``: one Ray task per run
on a cluster, see :mod:`kite_control.experiments.engines`); a run with a complete
summary.json and the same configuration is not run again (resumable), whichever engine
ran it.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import asdict, dataclass, field
from pathlib import Path

from kite_control.design.factory import scenario_tree
from kite_control.design.settings import load_controller_settings, load_yaml
from kite_control.experiments.engines import (Engine, LocalEngine, RunResult, RunTask,
                                              unpack)
from kite_control.tools.provenance import same_code
from kite_plant.params import SEED_MAX, KiteParameters, SettingsError, check_int, check_real
from kite_plant.simulator import (DEFAULT_X_INIT_DEG, check_drift, check_noise_std_deg,
                                  check_x0_deg)
from kite_plant.wind import wind_from_settings

TABLE4_CONTROLLERS = ('standard_1', 'standard_2', 'standard_3', 'multistage_1', 'multistage_2')
TABLE4_CASES = [(E0, c) for E0 in (3.0, 5.0, 7.0) for c in (0.005, 0.028, 0.04)]
SINUSOID = {'kind': 'sinusoid', 'mean': 10.0, 'amplitude': 5.0, 'frequency': 0.1}


def clean(summary: dict) -> bool:
    """A run the study keeps: complete, and no sample flown without the controller's
    command (a lock-step command timeout)."""
    return bool(summary.get('complete')) and not summary.get('command_timeouts')


@dataclass(frozen=True)
class StudyRun:
    """One closed-loop run of a study."""

    run_id: str
    controller: str
    true: dict
    wind: dict = field(default_factory=lambda: dict(SINUSOID))
    duration: float = 150.0
    x0_deg: tuple = DEFAULT_X_INIT_DEG
    monitor: str = 'observe'
    #: [s] of wall time the lock-step plant waits for a command. A study measures the
    #: controller, so it waits out even the slowest solve (a multi-stage step with all
    #: its retries took up to 73 s here); with kite-run's 30 s default the plant would
    #: hold the last command instead, and the figures would depend on the machine's load.
    command_timeout: float = 900.0
    #: Measurement noise std [deg] of theta, phi, psi and its seed (none by default).
    noise_std_deg: tuple = (0.0, 0.0, 0.0)
    noise_seed: int = 0
    #: ``lockstep`` (deterministic) or ``realtime`` (the wall clock at Ts).
    clock: str = 'lockstep'
    #: ``on``: the estimator node flies beside the loop (kite-run --estimator).
    estimator: str = 'off'
    #: Linear drift of the true plant [1/s]: ``E0_rate``, ``c_tilde_rate`` (none by default).
    drift: dict = field(default_factory=dict)
    #: The slow-computer emulation (kite-run --compute-slowdown): the controller's every
    #: step takes this many times its compute time (1: off).
    compute_slowdown: float = 1.0

    def argv(self, out: Path) -> list[str]:
        a = ['--controller', self.controller, '--out', str(out), '--duration', str(self.duration),
             '--x0', ','.join(str(v) for v in self.x0_deg), '--quiet', '--no-plot',
             '--command-timeout', str(self.command_timeout)]
        for key, flag in (('E0', '--E0'), ('c_tilde', '--c-tilde'), ('L', '--L'),
                          ('A', '--A'), ('h_min', '--h-min'), ('rho', '--rho')):
            if key in self.true:
                a += [flag, str(self.true[key])]
        w = self.wind
        a += ['--wind', w.get('kind', 'sinusoid'), '--wind-mean', str(w.get('mean', 10.0))]
        if w.get('kind', 'sinusoid') == 'sinusoid':
            a += ['--wind-amplitude', str(w.get('amplitude', 5.0)),
                  '--wind-frequency', str(w.get('frequency', 0.1))]
            if w.get('phase'):
                a += ['--wind-phase', str(w['phase'])]
        turb = w.get('turbulence') or {}
        if turb.get('intensity', 0.0) > 0:
            a += ['--turbulence', str(turb['intensity']),
                  '--turbulence-length', str(turb.get('length_scale', 200.0)),
                  '--seed', str(turb.get('seed', 0))]
        if any(self.noise_std_deg):
            a += ['--noise-std', ','.join(str(v) for v in self.noise_std_deg),
                  '--noise-seed', str(self.noise_seed)]
        for key, flag in (('E0_rate', '--drift-E0'), ('c_tilde_rate', '--drift-c-tilde')):
            if self.drift.get(key):
                a += [flag, str(self.drift[key])]
        if self.clock != 'lockstep':
            a += ['--clock', self.clock]
        if self.estimator != 'off':
            a += ['--estimator', self.estimator]
        if self.compute_slowdown != 1.0:
            a += ['--compute-slowdown', str(self.compute_slowdown)]
        if monitor_supported():
            a += ['--monitor', self.monitor]
        return a

    def config(self) -> dict:
        """What defines the run, including the design's validated settings: a finished
        run whose design file has changed since is run again, not reused. The fields
        added after the first studies are left out at their defaults, so the runs of
        those studies stay finished."""
        cfg = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()
               if k not in _LATER_DEFAULTS or getattr(self, k) != _LATER_DEFAULTS[k]}
        cfg['design'] = json.loads(json.dumps(load_controller_settings(self.controller).as_dict()))
        return cfg


#: The StudyRun fields added after the first studies, with their defaults.
_LATER_DEFAULTS = {'noise_std_deg': (0.0, 0.0, 0.0), 'noise_seed': 0, 'clock': 'lockstep',
                   'estimator': 'off', 'drift': {}, 'compute_slowdown': 1.0}


def recorded_code(run_dir: Path) -> dict | None:
    """The code fingerprint a run's ``run.json`` recorded (None before runs recorded it)."""
    try:
        return json.loads((Path(run_dir) / 'run.json').read_text()).get('code')
    except (OSError, ValueError, AttributeError):
        return None


def expected_cost(run: StudyRun) -> float:
    """A run's relative solve cost: scenarios x horizon of its design (a multi-stage
    step of 8 scenarios costs roughly 8 nominal ones)."""
    s = load_controller_settings(run.controller)
    return float(s.horizon * scenario_tree(s).n_scenarios * run.duration)


def run_cpus(run: StudyRun) -> int:
    """The CPUs a run asks a Ray cluster for: 2 for a multi-stage design (several
    scenarios per solve), 1 for a nominal one."""
    return 2 if scenario_tree(load_controller_settings(run.controller)).n_scenarios > 1 else 1


def monitor_supported() -> bool:
    import importlib.util
    return importlib.util.find_spec('kite_control.nodes.monitor_node') is not None


#: The engine a Study takes when it is given none (set by ``kite-study --engine``
#: through :func:`engine_scope`, so that table2 and table4 need not pass it on).
_ENGINE: ContextVar[Engine | None] = ContextVar('kite_study_engine', default=None)


@contextmanager
def engine_scope(engine: Engine) -> Iterator[Engine]:
    """Studies made inside run on ``engine`` unless given one."""
    token = _ENGINE.set(engine)
    try:
        yield engine
    finally:
        _ENGINE.reset(token)


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f'{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}'


class Study:
    """Runs a list of StudyRuns in DIR/runs with resumption and progress lines, on an
    engine (:mod:`~kite_control.experiments.engines`; default: ``jobs`` at a time on
    this machine)."""

    def __init__(self, out: Path, jobs: int = 1, rerun_other_code: bool = False,
                 engine: Engine | None = None) -> None:
        self.out = Path(out)
        self.jobs = jobs
        #: Run again a finished run that other code made (see :func:`recorded_code`).
        self.rerun_other_code = rerun_other_code
        self.engine: Engine = engine or _ENGINE.get() or LocalEngine(jobs)
        self._lock = threading.Lock()
        self._done = 0
        self._t0 = time.monotonic()
        self._cost: dict[str, float] = {}
        self._cost_done = 0.0
        self._tally = {'ran': 0, 'resumed': 0, 'failed': [], 'retries': {}, 'stopped': 0}

    def run_dir(self, run: StudyRun) -> Path:
        return self.out / 'runs' / run.run_id

    def _finished(self, run: StudyRun) -> dict | None:
        d = self.run_dir(run)
        try:
            summary = json.loads((d / 'summary.json').read_text())
            config = json.loads((d / 'study_run.json').read_text())
        except (OSError, ValueError):
            return None
        if not (clean(summary) and config == run.config()):
            return None
        if self.rerun_other_code and not same_code(recorded_code(d)):
            return None
        return summary

    def task(self, run: StudyRun) -> RunTask:
        """What the engine runs for ``run`` (a design file's bytes go with it)."""
        path = Path(run.controller)
        design = ((run.controller, path.read_bytes())
                  if path.suffix in ('.yaml', '.yml') and path.is_file() else None)
        return RunTask(run_id=run.run_id, argv=tuple(run.argv(self.run_dir(run))),
                       run_dir=self.run_dir(run), cpus=run_cpus(run), design=design,
                       omp_num_threads=os.environ.get('OMP_NUM_THREADS'))

    def _launch(self, run: StudyRun) -> tuple[dict, RunResult]:
        """Run ``run`` on the engine; its files end in its folder whichever it was."""
        d = self.run_dir(run)
        d.mkdir(parents=True, exist_ok=True)
        (d / 'study_run.json').write_text(json.dumps(run.config(), indent=2))
        result = self.engine.launch(self.task(run))
        if result.stopped:
            return {'complete': False, 'errors': [result.error]}, result
        if result.files is not None:
            unpack(result.files, d)
        (d / 'placement.json').write_text(
            json.dumps(result.placement(self.engine.name), indent=2))
        if result.error:
            return {'complete': False, 'errors': [result.error]}, result
        try:
            return json.loads((d / 'summary.json').read_text()), result
        except (OSError, ValueError):
            return {'complete': False, 'errors': [result.stderr.strip()[-500:]]}, result

    def _execute(self, run: StudyRun, total: int) -> dict:
        summary = self._finished(run)
        result = None
        if summary is None:
            summary, result = self._launch(run)
            if result.stopped:
                with self._lock:
                    self._tally['stopped'] += 1
                return summary
        with self._lock:
            self._report(run, total, summary, result)
        return summary

    def _report(self, run: StudyRun, total: int, summary: dict,
                result: RunResult | None) -> None:
        """The progress line of a run (under the lock): done / total, figures, ETA."""
        self._done += 1
        cost = self._cost.get(run.run_id, 0.0)
        if result is None:
            self._tally['resumed'] += 1
            how = ('resumed' if same_code(recorded_code(self.run_dir(run)))
                   else 'resumed, made by other code')
        else:
            self._tally['ran'] += 1
            self._cost_done += cost
            how = f'{result.wall_s:.0f} s'
            if result.retries:
                self._tally['retries'][run.run_id] = result.retries
                how += f'; retried {result.retries}x, its worker was lost'
        self._cost.pop(run.run_id, None)
        if summary.get('avg_thrust_kN') is not None:
            inf = summary.get('infeasible_steps', 0)
            text = (f"{summary['avg_thrust_kN']:.2f} kN, min h {summary['min_height_m']:.2f} m,"
                    f" below h_min {summary['time_below_hmin_s']:.1f} s, infeasible {inf}, "
                    f"solve median {summary['solve_time_s']['median'] * 1e3:.0f} ms")
            if not clean(summary):
                text += (f"; INCOMPLETE ({summary.get('command_timeouts', 0)} command "
                         "timeouts; it is run again on resume)")
        else:
            text = 'FAILED: ' + '; '.join(summary.get('errors', []))
        if not clean(summary):
            self._tally['failed'].append(run.run_id)
        left = sum(self._cost.values())
        eta = ''
        if left > 0 and self._cost_done > 0:
            eta = f'; ETA {_clock((time.monotonic() - self._t0) * left / self._cost_done)}'
        print(f"[kite-study] {self._done}/{total} {run.run_id}: {text} ({how}){eta}", flush=True)

    def collect(self, runs: list[StudyRun]) -> list[dict]:
        """The summaries of the finished runs, without running anything; a run not
        (or not yet) finished is ``{'complete': False, 'pending': True}``."""
        return [self._finished(r) or {'complete': False, 'pending': True} for r in runs]

    def run_all(self, runs: list[StudyRun], costliest_first: bool = True) -> list[dict]:
        """Run what is not finished, the most expensive designs first (so that with
        several jobs no long multi-stage run is left alone at the end), or with
        ``costliest_first=False`` in the order given (a campaign flies draw by draw, so
        that a campaign stopped part way has complete pairs); the summaries come back
        in the order of ``runs``. OUT/engine.json says which engine ran, how many runs
        ran, resumed, failed and were retried."""
        self.out.mkdir(parents=True, exist_ok=True)
        self._t0 = time.monotonic()
        self._cost = {r.run_id: expected_cost(r) for r in runs}
        order = (sorted(range(len(runs)), key=lambda i: -self._cost[runs[i].run_id])
                 if costliest_first else list(range(len(runs))))
        if any(self._finished(r) is None for r in runs):
            self.engine.prepare()
        pool = ThreadPoolExecutor(max_workers=self.engine.slots(len(runs)))
        try:
            futures = {i: pool.submit(self._execute, runs[i], len(runs)) for i in order}
            return [futures[i].result() for i in range(len(runs))]
        except KeyboardInterrupt:
            # Ctrl-C or SIGTERM: stop the running kite-run processes (each stops its
            # nodes) or cancel the tasks; unfinished runs are run again on resume.
            running = self.engine.stop()
            print(f"[kite-study] stopped; {running} running run(s) interrupted (Ray: "
                  "with the queued ones, cancelled), the finished ones are kept (run the "
                  "same command to resume)", flush=True)
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
            self._write_tally(len(runs))

    def _write_tally(self, total: int) -> None:
        """OUT/engine.json and its line: what this invocation ran, and where."""
        t = self._tally
        retries = sum(t['retries'].values())
        info = {**self.engine.describe(), 'runs': total, 'ran': t['ran'],
                'resumed': t['resumed'], 'failed': t['failed'], 'stopped': t['stopped'],
                'retries': retries, 'retried_runs': t['retries'],
                'wall_time_s': time.monotonic() - self._t0}
        (self.out / 'engine.json').write_text(json.dumps(info, indent=2))
        print(f"[kite-study] engine {self.engine.name}: {t['ran']} ran, {t['resumed']} resumed, "
              f"{len(t['failed'])} failed or incomplete, {retries} retried after a lost "
              f"worker, in {_clock(info['wall_time_s'])}", flush=True)


# --------------------------------------------------------------------------- table 2


# --------------------------------------------------------------------------- table 4

def case_tag(true: dict) -> str:
    """Folder-name part of a case: ``E0-3_c_tilde-0.04``."""
    return '_'.join(f'{k}-{v:g}' for k, v in true.items())


#: The keys of a case that are true plant parameters, and the others a case may have.
TRUE_KEYS = ('E0', 'c_tilde', 'L', 'A', 'h_min', 'rho')
CASE_KEYS = ('x0_deg', 'wind', 'duration', 'id', 'noise_std_deg', 'noise_seed', 'drift')


def true_parameters(case: dict) -> dict:
    """A case's true plant parameters, in the case's order."""
    return {k: v for k, v in case.items() if k in TRUE_KEYS}


def case_folder(case: dict) -> str:
    """The case part of its runs' folder names: its ``id``, else its true parameters."""
    return case.get('id') or case_tag(true_parameters(case))


def grid_runs(controllers, cases, duration, wind, monitor,
              estimator: str = 'off') -> list[StudyRun]:
    runs = []
    for case in cases:
        true = true_parameters(case)
        for ctrl in controllers:
            name = Path(ctrl).stem
            runs.append(StudyRun(run_id=f"{name}__{case_folder(case)}", controller=ctrl,
                                 true=true, wind=case.get('wind', wind),
                                 duration=case.get('duration', duration),
                                 x0_deg=tuple(case.get('x0_deg', DEFAULT_X_INIT_DEG)),
                                 noise_std_deg=tuple(case.get('noise_std_deg', (0.0,) * 3)),
                                 noise_seed=int(case.get('noise_seed', 0)), monitor=monitor,
                                 estimator=estimator, drift=dict(case.get('drift', {}))))
    return runs


# --------------------------------------------------------------------------- grid file

def load_grid(path: Path) -> tuple[list, list, float, dict]:
    """A custom study: ``controllers`` (names or paths), ``cases`` (list of mappings with
    E0, c_tilde and optionally L, A, h_min, rho, x0_deg, wind, duration, id,
    noise_std_deg, noise_seed, drift),
    ``duration`` [s] and ``wind`` (defaults for every case)."""
    data = load_yaml(path)
    controllers = data.get('controllers', list(TABLE4_CONTROLLERS))
    if not isinstance(controllers, list) or not controllers:
        raise SettingsError('controllers', controllers, 'a non-empty list of design names')
    for c in controllers:
        load_controller_settings(c)
    duration = check_real('duration', data.get('duration', 150.0), 0.0, 1e6, low_open=True)
    wind = data.get('wind', dict(SINUSOID))
    wind_from_settings(wind)
    cases = data.get('cases')
    if not isinstance(cases, list) or not cases:
        raise SettingsError('cases', cases, 'a non-empty list of mappings with E0 and c_tilde')
    for i, case in enumerate(cases):
        if not isinstance(case, dict):
            raise SettingsError(f'cases[{i}]', case, 'a mapping with E0 and c_tilde')
        try:
            KiteParameters(**true_parameters(case))
            if 'wind' in case:
                wind_from_settings(case['wind'])
        except SettingsError as err:
            raise SettingsError(f'cases[{i}].{err.field}', err.value, err.allowed) from None
        unknown = set(case) - set(TRUE_KEYS) - set(CASE_KEYS)
        if unknown:
            key = sorted(unknown)[0]
            raise SettingsError(f'cases[{i}].{key}', case[key],
                                f"one of {', '.join(TRUE_KEYS + CASE_KEYS)}")
        if 'id' in case and not (isinstance(case['id'], str) and case['id']
                                 and re.fullmatch(r'[A-Za-z0-9._+-]+', case['id'])):
            raise SettingsError(f'cases[{i}].id', case['id'],
                                'a non-empty name of letters, digits and . _ + -')
        if 'x0_deg' in case:
            check_x0_deg(f'cases[{i}].x0_deg', case['x0_deg'])
        if 'noise_std_deg' in case:
            check_noise_std_deg(f'cases[{i}].noise_std_deg', case['noise_std_deg'])
        if 'noise_seed' in case:
            check_int(f'cases[{i}].noise_seed', case['noise_seed'], 0, SEED_MAX)
        if 'drift' in case:
            check_drift(f'cases[{i}].drift', case['drift'])
    folders = {}
    for i, case in enumerate(cases):
        j = folders.setdefault(case_folder(case), i)
        if j != i:
            raise SettingsError(f'cases[{i}].id', case.get('id'),
                                f'a name no other case has (cases[{j}] would share its run '
                                f'folders, {case_folder(case)!r})')
    return controllers, cases, duration, wind

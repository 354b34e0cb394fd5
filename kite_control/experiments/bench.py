"""``kite-bench``: this project's per-step NMPC solve beside do-mpc's, on one problem, in one run.

For each design (``standard_1``, ``multistage_1``) every available implementation flies
its own closed loop against its own copy of the same plant:

- **ours, IPOPT path** (always): ``build_controller(settings)``, the design as configured;
- **ours, fast path** (when :mod:`kite_control.solvers.fast.nmpc` imports and builds): the
  design's ``<name>_fast`` variant when one is shipped (``standard_1_fast``,
  ``multistage_1_fast``: real-time iterations with the full IPOPT solve in a background
  thread), else the design with ``solver: {backend: fast}``; its ``prepare()`` (no
  measurement needed) is timed apart from ``step()``. By default it runs as under
  ``kite-run --clock realtime`` (``--fast-clock realtime``): no step waits for IPOPT, a
  step outside the fast path's tolerances flies the fast iterate, and its steps are paced
  at Ts (a step starts no sooner than Ts after the previous one), so the background solve
  gets the wall time it gets on the real clock. With
  ``--fast-clock lockstep`` such steps are re-solved by IPOPT, and the time a step or a
  preparation waits for the background solve (work done on another core, reported on
  its own) is not counted as the controller's work per sample. As in the controller
  node, the preparation for the next sample runs after the step's command is out;
- **do-mpc** (when installed): :class:`kite_control.experiments.dompc_peer.DompcNMPC`, do-mpc's MPC
  built to the same formulation (model, horizon, Radau degree and elements, scenarios,
  stage cost, height constraint on samples 1..N, bounds, IPOPT tol and MUMPS).

The plant is :class:`kite_plant.simulator.PlantSimulator` (CVODES) for all: true
E0 = 5, c_tilde = 0.028, wind v0(t) = 10 + 5 sin(0.2 pi t) m/s, x_init = [20, 30, 0] deg,
Ts = 0.3 s, 500 steps (150 s) by default. Every controller solves t = 0 once, untimed,
before its timed loop starts at t = 0 (do-mpc's cold start from its constant guess is
the slow, often failing one; its iterations and status are printed). The implementations
take their steps in turn, the order rotating each step, so machine load hits them alike:
compare the ratios, not the absolute times.

Per implementation: the wall time of the controller's work per sample [s] (``step()``, plus
``prepare()`` on the fast path; median, p95, max), the solver's own time, iterations, the
closed loop's average thrust [kN], minimum height [m], time below h_min [s] and the
failed, infeasible and fallback steps. ``--json`` prints::

    {"ours": {"standard_1": {"median_s", "p95_s", "max_s", "avg_thrust_kN", ...,
                             "path": "ipopt" | "fast"}, "multistage_1": {...}},
     "do_mpc": {...same...} or null,
     "ratio_do_mpc_over_ours": {"standard_1": median ratio or null, "multistage_1": ...},
     "ours_paths": {"ipopt": {...}, "fast": {...} or null}, "ratios": {...}, "notes": {...},
     "config": {...}}

``ours`` holds, per design, the fastest (lowest median) of our paths that ran.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import numpy as np

from kite_control.cli import OneLineParser, check_out_file
from kite_control.design.factory import build_controller
from kite_control.design.settings import (ControllerSettings, available_designs,
                                          load_controller_settings)
from kite_control.estimation.ekf import EKFSettings
from kite_control.estimation.online import LOOP_E0_RATE, LOOP_Q_PARAM, OnlineEstimator
from kite_control.experiments.bench_contender import (TRUE_C_TILDE, TRUE_E0, WIND, Contender,
                                                      make_plant)
from kite_control.experiments.bench_report import (PATHS, ratio, format_report, json_ready,
                                                   summarize)
from kite_plant.params import SettingsError, check_real
from kite_plant.simulator import DEFAULT_X_INIT_DEG

DESIGNS = ('standard_1', 'multistage_1')
DEFAULT_STEPS = 500
MAX_STEPS = 100_000
INSTALL_HINT = ('pip install .[bench]  (or: pip install -r requirements-bench.txt)')
#: How the fast path runs: as in real time (a step outside its tolerances flies the fast
#: iterate, a late background solve is dropped) or in lock-step (such a step
#: is re-solved by IPOPT, the preparation waits for the background solve).
FAST_CLOCKS = ('realtime', 'lockstep')
PROGRESS_EVERY_S = 30.0  # a progress line at least this often [s]


def fast_settings(settings: ControllerSettings) -> ControllerSettings:
    """The design on the fast path: its ``<name>_fast`` design when one is shipped
    (e.g. ``multistage_1_fast``), else the design with ``solver: {backend: fast}``."""
    if f'{settings.name}_fast' in available_designs():
        return load_controller_settings(f'{settings.name}_fast')
    return dataclasses.replace(settings, solver=dataclasses.replace(
        settings.solver, backend='fast', options={**settings.solver.options, 'fast': {}}))


def _reason(err: BaseException) -> str:
    return f'{type(err).__name__}: {err}'


def _nlp_size(controller: Any) -> dict:
    nlp = getattr(controller, 'nlp', None)
    if nlp is not None and hasattr(nlp, 'lbw'):
        return {'n_variables': int(nlp.lbw.size), 'n_constraints': int(nlp.lbg.size)}
    if hasattr(controller, 'n_variables'):
        return {'n_variables': controller.n_variables, 'n_constraints': controller.n_constraints}
    return {}


def build_contenders(settings: ControllerSettings, use_fast: bool, use_dompc: bool,
                     notes: dict[str, str], log: Callable[[str], None],
                     fast_clock: str = 'realtime', slowdown: float = 1.0) -> list[Contender]:
    """The implementations available for ``settings``; why others are missing goes to
    ``notes`` (keys ``fast``, ``do_mpc``). ``fast_clock``: the fast path runs as under
    ``kite-run --clock`` (``realtime``: no step or preparation waits for IPOPT).
    ``slowdown`` > 1: the fast path flies a second loop beside, with every step,
    preparation and background solve taking that many times its compute time."""
    out: list[Contender] = []
    name = settings.name
    ipopt_settings = dataclasses.replace(
        settings, solver=dataclasses.replace(settings.solver, backend='ipopt'))
    t0 = time.perf_counter()
    ctrl = build_controller(ipopt_settings)
    out.append(Contender('ours_ipopt', 'ours (IPOPT)', ctrl, make_plant(settings.Ts),
                         time.perf_counter() - t0, lambda r: r.solve_time_s,
                         size=_nlp_size(ctrl),
                         estimator=OnlineEstimator(EKFSettings(
                             Ts=settings.Ts, q_param=LOOP_Q_PARAM,
                             E0_rate_std=LOOP_E0_RATE[0], q_E0_rate=LOOP_E0_RATE[1]))))
    log(f'[{name}] ours (IPOPT) built in {out[-1].setup_s:.1f} s')

    if use_fast:
        try:
            importlib.import_module('kite_control.solvers.fast.nmpc')  # the optional path
        except Exception as err:  # noqa: BLE001 (any import failure means "not available")
            notes['fast'] = f'kite_control.solvers.fast.nmpc does not import ({_reason(err)})'
        else:
            try:
                t0 = time.perf_counter()
                fast = build_controller(fast_settings(settings),
                                        realtime=fast_clock == 'realtime')
                setup = time.perf_counter() - t0
            except Exception as err:  # noqa: BLE001
                notes[f'fast.{name}'] = f'the fast path does not build ({_reason(err)})'
            else:
                prepare = getattr(fast, 'prepare', None)
                out.append(Contender('ours_fast', 'ours (fast)', fast, make_plant(settings.Ts),
                                     setup, lambda r: r.solve_time_s,
                                     prepare=prepare if callable(prepare) else None,
                                     pace_s=settings.Ts if fast_clock == 'realtime' else None,
                                     size=_nlp_size(fast)))
                log(f'[{name}] ours (fast) built in {setup:.1f} s')
                if slowdown > 1.0:
                    slow = build_controller(fast_settings(settings),
                                            realtime=fast_clock == 'realtime')
                    slow.set_compute_slowdown(slowdown)
                    out.append(Contender(
                        'ours_fast_slowed', f'ours (fast, {slowdown:g}x slower)', slow,
                        make_plant(settings.Ts), setup, lambda r: r.solve_time_s,
                        prepare=slow.prepare,
                        pace_s=settings.Ts if fast_clock == 'realtime' else None,
                        size=_nlp_size(slow), slowdown=slowdown))
                    log(f'[{name}] ours (fast) with the {slowdown:g}x slowdown built')
    else:
        notes['fast'] = 'skipped (--no-fast)'

    if use_dompc:
        try:
            from kite_control.experiments.dompc_peer import (  # noqa: PLC0415
                DOMPC_VERSION, DompcNMPC)
        except ImportError as err:
            notes['do_mpc'] = (f'do-mpc is not installed ({_reason(err)}); install it with '
                               f'{INSTALL_HINT}')
        else:
            try:
                log(f'[{name}] building do-mpc {DOMPC_VERSION} (multi-stage takes a while) ...')
                peer = DompcNMPC.from_settings(settings)
            except Exception as err:  # noqa: BLE001
                notes[f'do_mpc.{name}'] = f'do-mpc could not build this design ({_reason(err)})'
            else:
                out.append(Contender('do_mpc', f'do-mpc {DOMPC_VERSION}', peer,
                                     make_plant(settings.Ts), peer.setup_time_s,
                                     lambda r, p=peer: p.last_solver_time_s,
                                     size=_nlp_size(peer)))
                log(f'[{name}] do-mpc built in {peer.setup_time_s:.1f} s')
    else:
        notes['do_mpc'] = 'skipped (--no-dompc)'
    return out


# ---------------------------------------------------------------------------- running
def warm_up(c: Contender) -> None:
    """Solve t = 0 once, untimed (the cold start), and keep what it took."""
    x = c.plant.current.y
    t0 = time.perf_counter()
    try:
        r = c.controller.step(x)
        if c.prepare is not None:
            c.prepare()
    except Exception as err:  # noqa: BLE001 (one contender failing must not end the run)
        c.error = f'warm-up: {_reason(err)}'
        c.warmup = {'error': c.error, 'traceback': traceback.format_exc(limit=3)}
        return
    c.warmup = {'time_s': time.perf_counter() - t0, 'iterations': r.iterations,
                'status': r.status, 'success': r.success}


def run_design(settings: ControllerSettings, steps: int, use_fast: bool, use_dompc: bool,
               notes: dict[str, str], log: Callable[[str], None],
               fast_clock: str = 'realtime', slowdown: float = 1.0) -> list[Contender]:
    """Build, warm up and run every contender of one design, steps interleaved."""
    contenders = build_contenders(settings, use_fast, use_dompc, notes, log, fast_clock,
                                  slowdown)
    for c in contenders:
        warm_up(c)
        w = c.warmup
        if c.error:
            log(f'[{settings.name}] {c.label}: {c.error}')
        else:
            log(f"[{settings.name}] {c.label}: warm-up solve at t = 0 (untimed): "
                f"{w['iterations']} iterations, {w['time_s']:.2f} s, {w['status']}")
    t_start = t_last = time.perf_counter()
    every = max(1, steps // 10)
    try:
        for k in range(steps):
            live = [c for c in contenders if c.error is None]
            if not live:
                break
            if StopRequest.requested:
                raise KeyboardInterrupt
            shift = k % len(live)
            for c in live[shift:] + live[:shift]:
                try:
                    c.take_step()
                except Exception as err:  # noqa: BLE001
                    c.error = f'step {k}: {_reason(err)}'
                    log(f'[{settings.name}] {c.label} stopped: {c.error}')
            now = time.perf_counter()
            if (k + 1) % every == 0 or k + 1 == steps or now - t_last > PROGRESS_EVERY_S:
                t_last = now
                parts = ', '.join(f'{c.label} {np.median(c.step_s):.3f} s'
                                  for c in live if c.step_s)
                log(f'[{settings.name}] step {k + 1}/{steps} '
                    f'({time.perf_counter() - t_start:.0f} s): median so far {parts}')
    except KeyboardInterrupt:
        # Ctrl-C / SIGTERM: report the steps taken so far.
        done = min((len(c.results) for c in contenders), default=0)
        log(f'[{settings.name}] interrupted after {done} steps: reporting what ran')
        raise BenchInterrupted(contenders) from None
    return contenders


class StopRequest:
    """Set by SIGINT / SIGTERM during the timed loop; checked between steps (a signal must
    not raise inside IPOPT: casadi would turn it into a failed solve)."""

    requested = False

    @classmethod
    def handler(cls, signum: int, frame: Any) -> None:
        cls.requested = True


class BenchInterrupted(Exception):
    """The run was interrupted inside a design's loop; ``contenders`` hold its steps."""

    def __init__(self, contenders: list[Contender]) -> None:
        super().__init__('interrupted')
        self.contenders = contenders


def benchmark(designs: list[str], steps: int, use_fast: bool = True, use_dompc: bool = True,
              log: Callable[[str], None] = lambda s: None,
              fast_clock: str = 'realtime', slowdown: float = 1.0) -> dict[str, Any]:
    """Run the benchmark; the JSON-ready report (see the module docstring)."""
    if fast_clock not in FAST_CLOCKS:
        raise SettingsError('fast_clock', fast_clock, f'one of {list(FAST_CLOCKS)}')
    check_real('compute_slowdown', slowdown, 1.0, 100.0)
    slowed: dict[str, Any] = {}
    estimator: dict[str, Any] = {}
    notes: dict[str, str] = {}
    ours: dict[str, Any] = {}
    paths: dict[str, dict[str, Any]] = {p: {} for p in PATHS}
    peer: dict[str, Any] = {}
    ratios: dict[str, Any] = {}
    config: dict[str, Any] = {
        'steps': steps, 'x_init_deg': list(DEFAULT_X_INIT_DEG),
        'true': {'E0': TRUE_E0, 'c_tilde': TRUE_C_TILDE},
        'wind': {'kind': 'sinusoid', 'mean': WIND.mean, 'amplitude': WIND.amplitude,
                 'frequency': WIND.frequency},
        'plant': 'PlantSimulator (CVODES, abstol = reltol = 1e-10) for every implementation',
        'warm_up': 't = 0 solved once per controller before timing, untimed',
        'fast_clock': fast_clock,
        'compute_slowdown': slowdown,
        'designs': {},
    }
    interrupted = None
    for name in designs:
        settings = load_controller_settings(name)
        config['designs'][settings.name] = settings.as_dict()
        config['Ts'] = settings.Ts
        try:
            contenders = run_design(settings, steps, use_fast, use_dompc, notes, log,
                                    fast_clock, slowdown)
        except BenchInterrupted as stop:
            contenders = stop.contenders
            interrupted = settings.name
        summaries = {c.key: summarize(c, settings.model.h_min, settings.Ts) for c in contenders}
        for c in contenders:
            close = getattr(c.controller, 'close', None)
            if callable(close):
                close()   # a background solve still running ends first
        for key, path in (('ours_ipopt', 'ipopt'), ('ours_fast', 'fast')):
            if key in summaries:
                paths[path][settings.name] = summaries[key]
        candidates = [summaries[k] for k in ('ours_ipopt', 'ours_fast')
                      if k in summaries and summaries[k]['median_s'] is not None]
        best = (min(candidates, key=lambda s: s['median_s']) if candidates
                else summaries['ours_ipopt'])
        ours[settings.name] = best
        if 'do_mpc' in summaries:
            peer[settings.name] = summaries['do_mpc']
        if 'ours_fast_slowed' in summaries:
            slowed[settings.name] = summaries['ours_fast_slowed']
        ipopt = next((c for c in contenders if c.key == 'ours_ipopt'), None)
        if ipopt is not None and ipopt.estimator_s:
            est = np.asarray(ipopt.estimator_s)
            med = summaries['ours_ipopt'].get('median_s')
            estimator[settings.name] = {
                'samples': int(len(est)), 'median_s': float(np.median(est)),
                'p95_s': float(np.percentile(est, 95)), 'max_s': float(est.max()),
                'median_over_ipopt_step': (float(np.median(est)) / med) if med else None}
        d = summaries.get('do_mpc')
        ratios[settings.name] = {
            f'{stat}_{base}': ratio(d and d[f'{stat}_s'], s and s[f'{stat}_s'])
            for stat in ('median', 'p95', 'max')
            for base, s in (('best', best), ('ipopt', summaries.get('ours_ipopt')),
                            ('fast', summaries.get('ours_fast')))
        }
        if interrupted:
            notes['interrupted'] = (f'the run was interrupted during {interrupted}: its figures '
                                    'cover the steps taken; later designs did not run')
            break
    if 'do_mpc' not in notes and not peer:
        notes['do_mpc'] = 'no design could be built with do-mpc'
    return json_ready({
        'ours': ours,
        'do_mpc': peer or None,
        'ratio_do_mpc_over_ours': {n: ratios[n]['median_best'] for n in ratios},
        'ours_paths': {p: (paths[p] or None) for p in PATHS},
        'fast_slowed': slowed or None,
        'estimator': estimator or None,
        'ratios': ratios,
        'notes': notes,
        'config': config,
    })


# ---------------------------------------------------------------------------- CLI
def _positive_steps(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'an integer in [1, {MAX_STEPS}], got {text!r}') from None
    if not 1 <= n <= MAX_STEPS:
        raise argparse.ArgumentTypeError(f'an integer in [1, {MAX_STEPS}], got {n}')
    return n


def _designs(text: str) -> list[str]:
    names = [t.strip() for t in text.split(',') if t.strip()]
    if not names:
        raise argparse.ArgumentTypeError('one or more design names separated by commas')
    return names


def parser() -> argparse.ArgumentParser:
    ap = OneLineParser(
        prog='kite-bench',
        description='Time the per-step NMPC solve of this project (IPOPT path, and the fast '
                    'path when kite_control.solvers.fast.nmpc is available) beside do-mpc '
                    'built to the same formulation, on the same closed-loop problem (true E0 = 5, '
                    'c_tilde = 0.028, wind 10 + 5 sin(0.2 pi t) m/s, x_init = [20, 30, 0] deg, '
                    'CVODES plant), in one process with the implementations\' steps '
                    'interleaved. do-mpc is optional: ' + INSTALL_HINT + '.')
    ap.add_argument('--steps', type=_positive_steps, default=DEFAULT_STEPS,
                    help=f'closed-loop steps per implementation and design '
                         f'(default {DEFAULT_STEPS} = 150 s at Ts = 0.3 s)')
    ap.add_argument('--designs', type=_designs, default=list(DESIGNS),
                    help='comma-separated design names or YAML paths '
                         f'(default {",".join(DESIGNS)})')
    ap.add_argument('--json', action='store_true',
                    help='print the report as JSON on stdout (progress stays on stderr)')
    ap.add_argument('--out', type=Path, default=None,
                    help='also write the JSON report to this file')
    ap.add_argument('--no-dompc', action='store_true', help='do not run do-mpc even if installed')
    ap.add_argument('--no-fast', action='store_true', help='do not run our fast path')
    ap.add_argument('--fast-clock', choices=FAST_CLOCKS, default='realtime',
                    help='run the fast path as under kite-run --clock realtime (default: no '
                         'step waits for IPOPT) or lockstep (a step outside the tolerances is '
                         're-solved by IPOPT; the preparation waits for the background solve)')
    ap.add_argument('--compute-slowdown', type=float, default=1.0, metavar='F',
                    help='also fly the fast path as on a computer F times slower (every '
                         'step, preparation and background IPOPT solve takes F times its '
                         'compute time), beside the unslowed one (default 1: off)')
    ap.add_argument('--quiet', action='store_true', help='no progress lines')
    return ap


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)

    def log(line: str) -> None:
        if not args.quiet:
            print(line, file=sys.stderr, flush=True)

    # SIGINT / SIGTERM end the timed loop between steps: the report covers the steps
    # taken so far.
    StopRequest.requested = False
    previous = {sig: signal.signal(sig, StopRequest.handler)
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        if args.out is not None:
            check_out_file('out', args.out)
        for name in args.designs:  # fail on a bad design before any long work
            load_controller_settings(name)
        report = benchmark(args.designs, args.steps, use_fast=not args.no_fast,
                           use_dompc=not args.no_dompc, log=log, fast_clock=args.fast_clock,
                           slowdown=args.compute_slowdown)
    except SettingsError as err:
        print(f'kite-bench: {err}', file=sys.stderr)
        sys.exit(2)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if args.out is not None:
        try:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(report, indent=2, allow_nan=False) + '\n',
                                encoding='utf-8')
        except OSError as err:
            print(f'kite-bench: cannot write {args.out}: {err.strerror}', file=sys.stderr)
            sys.exit(1)
    if args.json:
        print(json.dumps(report, indent=2, allow_nan=False))
    else:
        print(format_report(report))


if __name__ == '__main__':
    main()

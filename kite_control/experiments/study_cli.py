"""``kite-study``: the closed-loop study of the published paper through the real nodes
(table2, table4, grid) and the Monte Carlo campaign, resumable; see
:mod:`kite_control.experiments.study` for the runner,
:mod:`kite_control.experiments.study_tables` for the tables and
:mod:`kite_control.experiments.campaign_study` for the campaign.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

from kite_control.cli import OneLineParser, check_out_dir
from kite_control.design.settings import load_controller_settings
from kite_control.experiments.campaign_pair import Side, describe, pair
from kite_control.experiments.campaign_study import plan_from_args, report_json, run_campaign
from kite_control.experiments.engines import ENGINES, make_engine
from kite_control.experiments.study import (TABLE4_CONTROLLERS, Study, engine_scope, grid_runs,
                                            load_grid, monitor_supported)
from kite_control.experiments.study_tables import table2, table4, tabulate
from kite_control.tools.launch import stop_signals_as_interrupt
from kite_plant.params import SEED_MAX, SettingsError, check_int, check_real
from kite_plant.simulator import check_noise_std_deg


def _horizons(text: str) -> list[int]:
    """``--horizons 20,40``: comma-separated horizons N, each an integer in [1, 1000]."""
    allowed = 'comma-separated integers in [1, 1000]'
    try:
        values = [int(v) for v in text.split(',')]
    except ValueError:
        raise SettingsError('horizons', text, allowed) from None
    if not values:
        raise SettingsError('horizons', text, allowed)
    return [check_int('horizons', v, 1, 1000) for v in values]


def main(argv: list[str] | None = None) -> None:
    ap = OneLineParser(prog='kite-study', description=__doc__.split('\n\n')[0])
    sub = ap.add_subparsers(dest='study', required=True, parser_class=OneLineParser)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument('--out', type=Path, required=True, help='study folder')
    common.add_argument('--jobs', type=int, default=1,
                        help='local engine: runs in parallel (default 1)')
    common.add_argument('--engine', choices=ENGINES, default='local',
                        help='local (default): kite-run processes on this machine; ray: '
                             'one Ray task per run on a running cluster (--address)')
    common.add_argument('--address', default=None,
                        help="--engine ray: the cluster, e.g. auto, 127.0.0.1:6379 or "
                             "ray://host:10001 (default $RAY_ADDRESS, else auto); no "
                             "cluster is started")
    common.add_argument('--rerun-other-code', action='store_true',
                        help='run again the finished runs that other code made (their '
                             "run.json records the package's source fingerprint)")
    t2 = sub.add_parser('table2', parents=[common], help='settled orbit per horizon N')
    t2.add_argument('--horizons', default='20,40,60,80,100', help='comma-separated N values')
    t2.add_argument('--duration', type=float, default=300.0, help='run length [s] (default 300)')
    t4 = sub.add_parser('table4', parents=[common], help='nine cases x five controllers')
    t4.add_argument('--controllers', default=','.join(TABLE4_CONTROLLERS),
                    help='comma-separated designs')
    t4.add_argument('--duration', type=float, default=150.0, help='run length [s] (default 150)')
    t4.add_argument('--report-only', action='store_true',
                    help='write the tables and figures from the runs finished so far; run nothing')
    g = sub.add_parser('grid', parents=[common], help='a custom grid file (YAML)')
    g.add_argument('file', type=Path, help='YAML with controllers, cases, duration, wind')
    c = sub.add_parser('campaign', parents=[common],
                       help='Monte Carlo draws of plant, wind and start, every controller '
                            'flying every draw (paired)')
    c.add_argument('--draws', type=int, required=True, help='number of draws')
    c.add_argument('--seed', type=int, required=True, help='the draws are a pure function of it')
    c.add_argument('--controllers', default='standard_1,multistage_1',
                   help='comma-separated designs (default standard_1,multistage_1)')
    c.add_argument('--realtime', default='',
                   help='comma-separated designs of --controllers that also fly every draw on '
                        'the wall clock (one run at a time, after the lock-step runs)')
    c.add_argument('--slowed', action='append', metavar='NAME=F',
                   help='a --realtime design flies its real-time runs once more with its '
                        'controller slowed F times, as on an F times slower computer '
                        '(kite-run --compute-slowdown; label NAME@realtime_Fx; repeatable)')
    c.add_argument('--limit', action='append', metavar='NAME=K',
                   help='controller NAME (or a twin: NAME@realtime, NAME@realtime_Fx) flies '
                        'only the first K draws (repeatable)')
    c.add_argument('--reference', default='standard_1',
                   help='the controller the paired thrust differences are taken to')
    c.add_argument('--duration', type=float, default=150.0, help='run length [s] (default 150)')
    c.add_argument('--outside', type=float, default=0.0,
                   help="share of draws just outside the tree's box (default 0)")
    c.add_argument('--noise-std', type=lambda t: [float(v) for v in t.split(',')],
                   default=[0.0, 0.0, 0.0],
                   help='measurement noise std "theta,phi,psi" [deg] (default none)')
    c.add_argument('--drift-E0', type=float, default=0.0,
                   help="every draw's E0 drifts from its drawn value at this rate [1/s]")
    c.add_argument('--drift-c-tilde', type=float, default=0.0,
                   help="every draw's c_tilde drifts at this rate [1/s]")
    c.add_argument('--json', action='store_true', help='print the report as JSON on stdout')
    c.add_argument('--report-only', action='store_true',
                   help='write the report from the runs finished so far; run nothing')
    for p in (t4, g, c):
        p.add_argument('--monitor', choices=('observe', 'gate', 'off'), default='observe',
                       help='height-safety monitor mode in each run (default observe)')
    for p in (g, c):
        p.add_argument('--estimator', choices=('off', 'on'), default='off',
                       help='the estimator node beside every run (default off; on anyway '
                            'for a design with an adaptive tree)')
    pr = sub.add_parser('pair', help='one design of a campaign folder against one of '
                                     'another folder of the same draws, paired')
    pr.add_argument('a', help='FOLDER:DESIGN, e.g. runs/campaign:multistage_1')
    pr.add_argument('b', help='FOLDER:DESIGN, e.g. runs/campaign_gated:standard_1')
    pr.add_argument('--json', action='store_true', help='print the figures as JSON')
    args = ap.parse_args(argv)
    if args.study == 'pair':
        _pair(args)
        return
    stop_signals_as_interrupt()
    try:
        check_out_dir('out', args.out)
        check_int('jobs', args.jobs, 1, 64)
        if args.study in ('table2', 'table4', 'campaign'):
            check_real('duration', args.duration, 0.0, 1e6, low_open=True)
        if args.study == 'campaign':
            check_int('draws', args.draws, 1, 100_000)
            check_int('seed', args.seed, 0, SEED_MAX)
            check_real('outside', args.outside, 0.0, 1.0)
            args.noise_std = check_noise_std_deg('noise_std', args.noise_std)
        if getattr(args, 'monitor', 'observe') != 'observe' and not monitor_supported():
            raise SettingsError('monitor', args.monitor, "'observe' (no monitor node installed)")
        if args.address is not None and args.engine != 'ray':
            raise SettingsError('address', args.address, 'only with --engine ray')
        with engine_scope(make_engine(args.engine, args.jobs, args.address)):
            _run(args)
    except SettingsError as err:
        print(f'kite-study: {err}', file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        sys.exit(130)


def _pair(args: argparse.Namespace) -> None:
    """``kite-study pair A B``: print the pair's figures (campaign_pair)."""
    try:
        a, b = Side.parse('a', args.a), Side.parse('b', args.b)
        result = pair(a, b)
    except SettingsError as err:
        print(f'kite-study: {err}', file=sys.stderr)
        sys.exit(2)
    print(json.dumps(result, indent=1) if args.json else describe(result, a, b))


def _run(args: argparse.Namespace) -> None:
    """The study a parsed command line asks for (on the engine in scope)."""
    if args.study == 'table2':
        horizons = _horizons(args.horizons)
        table2(args.out, args.jobs, horizons, args.duration, args.rerun_other_code)
    elif args.study == 'table4':
        controllers = [c for c in args.controllers.split(',') if c]
        for c in controllers:
            load_controller_settings(c)
        table4(args.out, args.jobs, controllers, args.duration, args.monitor,
               report_only=args.report_only, rerun_other_code=args.rerun_other_code)
    elif args.study == 'campaign':
        controllers = [c for c in args.controllers.split(',') if c]
        if not controllers:
            raise SettingsError('controllers', args.controllers, 'comma-separated design names')
        for c in controllers + [args.reference]:
            load_controller_settings(c)
        if args.reference not in controllers:
            raise SettingsError('reference', args.reference, f'one of {controllers}')
        plan, outside = plan_from_args(args)
        # With --json, stdout holds the report alone: progress lines go to stderr.
        with contextlib.redirect_stdout(sys.stderr if args.json else sys.stdout):
            report = run_campaign(args.out, plan, args.jobs, reference=args.reference,
                                  report_only=args.report_only,
                                  rerun_other_code=args.rerun_other_code, outside=outside)
        if args.json:
            print(report_json(report))
    else:
        controllers, cases, duration, wind = load_grid(args.file)
        runs = grid_runs(controllers, cases, duration, wind, args.monitor, args.estimator)
        args.out.mkdir(parents=True, exist_ok=True)
        summaries = Study(args.out, args.jobs, args.rerun_other_code).run_all(runs)
        tabulate(args.out, 'grid', runs, summaries)


if __name__ == '__main__':
    main()

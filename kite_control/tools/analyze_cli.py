"""``kite-analyze BAG [BAG ...]``: everything about a run from its recording alone.

For each bag: the run's figures (the keys and values of kite-run's summary.json that
the recording holds, :func:`kite_control.analysis.figures.bag_figures`), per-topic counts and
rates, gaps and lost messages (:func:`kite_control.bags.info.gap_report`), the plant's
samples the recording lacks (``recording_gaps`` and ``recording_loss_s`` in the figures,
:mod:`kite_control.bags.gaps`; of the run's steps when the bag is a kite-run's
``<run>/bag`` with its run.json) and solver statistics
(:func:`kite_control.bags.info.solver_stats`). With two or more bags, a
side-by-side table and overlaid plots. ``--json`` prints all of it as JSON, ``--csv DIR``
writes one CSV per topic (``DIR/<label>/`` per bag when there are several), ``--plots
DIR`` writes ``DIR/<label>.png`` for one bag, ``DIR/comparison.png`` (the runs overlaid)
for several.

A bag is a rosbag2 directory, a kite-run output folder (its ``bag/``) or a .mcap file
inside a bag; its label is the directory name (the run folder's name for ``.../bag``).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from kite_control.analysis.figures import bag_figures
from kite_control.bags.gaps import run_steps
from kite_control.bags.info import BagError, bag_info, bag_label, gap_report, resolve_bag, \
    solver_stats
from kite_control.bags.reader import BagReadError, read_run
from kite_control.cli import OneLineParser

PROG = 'kite-analyze'


def analyze(bag: str | Path) -> tuple[dict[str, Any], Any]:
    """(the analysis of one bag as plain Python values, its RunRecord)."""
    path = resolve_bag(bag)
    info = bag_info(path)
    record = read_run(path)
    result = {
        'label': bag_label(path),
        'bag': str(path),
        'summary': bag_figures(record, steps=run_steps(path)),
        'bag_info': {k: v for k, v in info.to_dict().items() if k != 'topics'},
        'topics': [{'name': t.name, 'type': t.type, 'count': t.count, 'rate_hz': t.rate_hz,
                    'first_ns': t.first_ns, 'last_ns': t.last_ns, 'type_hash': t.type_hash}
                   for t in info.topics],
        'gaps': gap_report(record),
        'solver': solver_stats(record),
    }
    return result, record


def flatten(values: dict[str, Any], prefix: str = '') -> dict[str, Any]:
    """{'a': {'b': 1}} -> {'a.b': 1}."""
    out: dict[str, Any] = {}
    for k, v in values.items():
        key = f'{prefix}{k}'
        if isinstance(v, dict):
            out.update(flatten(v, key + '.'))
        else:
            out[key] = v
    return out


def _fmt(value: Any) -> str:
    if value is None:
        return '-'
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return f'{value:.6g}'
    return str(value)


def _table(rows: list[list[str]], right: Sequence[bool]) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return ['  ' + '  '.join(c.rjust(w) if right[i] else c.ljust(w)
                             for i, (c, w) in enumerate(zip(r, widths))).rstrip()
            for r in rows]


def _solver_rows(solver: dict[str, Any]) -> dict[str, Any]:
    ms = {k: (v * 1e3 if v is not None else None) for k, v in solver['solve_time_s'].items()}
    return {
        'solves': solver['solves'], 'success': solver['success'],
        'infeasible': solver['infeasible'], 'failed': solver['failed'],
        'fallbacks': solver['fallbacks'],
        **{f'iterations.{k}': v for k, v in solver['iterations'].items()},
        **{f'solve_time_ms.{k}': v for k, v in ms.items()},
    }


def _gap_rows(gaps: dict[str, Any], summary: dict[str, Any]) -> dict[str, Any]:
    return {'recording_loss_s': summary.get('recording_loss_s'),
            'missing_steps': len(gaps['missing_steps']),
            'unanswered_states': len(gaps['unanswered_states']),
            'lost_messages': sum(gaps['lost'].values()),
            'stamp_gaps': sum(len(v) for v in gaps['stamp_gaps'].values()),
            'stamps_backwards': sum(gaps['stamps_backwards'].values())}


def _figures(summary: dict[str, Any]) -> dict[str, Any]:
    """The flattened figures of the human report (the recording gaps have their own line)."""
    return flatten({k: v for k, v in summary.items() if k != 'recording_gaps'})


def _recording_text(summary: dict[str, Any], limit: int = 3) -> str:
    """``samples not recorded: ...`` of the figures' recording gaps [s]."""
    loss = summary.get('recording_loss_s')
    if loss is None:
        return 'samples not recorded: unknown (no Ts)'
    parts = []
    for topic, g in (summary.get('recording_gaps') or {}).items():
        if g['missing_samples']:
            spans = ', '.join(f'{a:g}-{b:g} s' for a, b in g['ranges'][:limit])
            more = ', ...' if len(g['ranges']) > limit else ''
            parts.append(f"{topic} {g['missing_samples']} ({spans}{more})")
    return (f"samples not recorded: {loss:g} s: " + '; '.join(parts) if parts
            else 'samples not recorded: none')


def _listing(values: list, limit: int = 8) -> str:
    if not values:
        return 'none'
    shown = ', '.join(_fmt(v) for v in values[:limit])
    return f"{len(values)}: {shown}" + (', ...' if len(values) > limit else '')


def format_run(run: dict[str, Any]) -> str:
    """The human-readable report of one bag."""
    info, gaps, solver = run['bag_info'], run['gaps'], run['solver']
    lines = [f"{run['label']} ({run['bag']}): rosbag2 v{info['version']}, "
             f"{info['storage_identifier']}, {info['duration_s']:.3f} s, "
             f"{info['message_count']} messages on {len(run['topics'])} topics", '', 'figures']
    lines += _table([[k, _fmt(v)] for k, v in _figures(run['summary']).items()],
                    (False, True))
    lines += ['', 'topics']
    lines += _table([['topic', 'type', 'count', 'rate [Hz]']]
                    + [[t['name'], t['type'], str(t['count']), _fmt(t['rate_hz'])]
                       for t in run['topics']], (False, False, True, True))
    lines += ['', f"gaps and losses (Ts {_fmt(gaps['Ts_s'])} s, {gaps['samples']} samples)"]
    lines.append(f"  {_recording_text(run['summary'])}")
    lines.append(f"  missing steps: {_listing(gaps['missing_steps'])}")
    if gaps['duplicate_steps']:
        lines.append(f"  duplicate steps: {_listing(gaps['duplicate_steps'])}")
    lines.append(f"  states without an answer [s]: {_listing(gaps['unanswered_states'])}")
    if gaps['answers_without_state']:
        lines.append(f"  answers without a state [s]: {_listing(gaps['answers_without_state'])}")
    lost = ', '.join(f'{t} {n}' for t, n in gaps['lost'].items()) or 'none'
    lines.append(f"  lost messages: {lost}")
    gap_text = ', '.join(f"{t} {len(v)} (first {v[0][0]:g} -> {v[0][1]:g} s)"
                         for t, v in gaps['stamp_gaps'].items()) or 'none'
    lines.append(f"  stamp gaps > 1.5 Ts: {gap_text}")
    if gaps['stamps_backwards']:
        lines.append('  stamps going backwards: ' + ', '.join(
            f'{t} {n}' for t, n in gaps['stamps_backwards'].items()))
    sources = ', '.join(f'{s} {n}' for s, n in gaps['command_sources'].items()) or 'none'
    lines.append(f"  command sources: {sources}")
    lines += ['', f"solver ({solver['solves']} solves)"]
    status = ', '.join(f'{s} {n}' for s, n in solver['status'].items()) or 'none'
    lines.append(f"  status: {status}")
    soft = solver.get('height_softened_m') or {}
    if soft.get('steps'):
        lines.append(f"  height softened [m below h_min]: {soft['steps']} steps, "
                     f"median {_fmt(soft['median'])}, max {_fmt(soft['max'])}")
    lines.append(f"  success {solver['success']}, infeasible {solver['infeasible']}, "
                 f"failed {solver['failed']}, fallbacks {solver['fallbacks']}")
    it = solver['iterations']
    lines.append('  iterations: ' + ', '.join(f'{k} {_fmt(it[k])}' for k in it))
    st = {k: (v * 1e3 if v is not None else None) for k, v in solver['solve_time_s'].items()}
    lines.append('  solve time [ms]: ' + ', '.join(f'{k} {_fmt(v)}' for k, v in st.items()))
    return '\n'.join(lines)


def format_comparison(runs: list[dict[str, Any]]) -> str:
    """The side-by-side table of several bags: figures, topic counts, gaps, solver."""
    labels = [r['label'] for r in runs]
    sections = [
        ('figures', [_figures(r['summary']) for r in runs]),
        ('messages per topic', [{t['name']: t['count'] for t in r['topics']} for r in runs]),
        ('gaps and losses', [_gap_rows(r['gaps'], r['summary']) for r in runs]),
        ('solver', [_solver_rows(r['solver']) for r in runs]),
    ]
    lines = [f"{len(runs)} runs: " + ', '.join(f"{r['label']} ({r['bag']})" for r in runs)]
    for title, per_run in sections:
        keys: dict[str, None] = {}
        for values in per_run:
            keys.update(dict.fromkeys(values))
        rows = [[title] + labels] + [[k] + [_fmt(values.get(k)) for values in per_run]
                                     for k in keys]
        lines += [''] + _table(rows, [False] + [True] * len(labels))
    return '\n'.join(lines)


def _unique(labels: list[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for label in labels:
        seen[label] = seen.get(label, 0) + 1
        out.append(label if seen[label] == 1 else f'{label}_{seen[label]}')
    return out


def parser() -> OneLineParser:
    ap = OneLineParser(
        prog=PROG,
        description="Everything about recorded runs from their bags alone: the run's figures "
                    '(as in summary.json), per-topic counts and rates, gaps and lost messages, '
                    'solver statistics; with several bags a side-by-side table and overlaid '
                    'plots.')
    ap.add_argument('bags', nargs='+', metavar='BAG',
                    help='rosbag2 directory, kite-run output folder, or .mcap file of a bag')
    ap.add_argument('--json', action='store_true', help='print the analysis as JSON on stdout')
    ap.add_argument('--csv', type=Path, metavar='DIR',
                    help='write one CSV per topic into DIR (DIR/<label>/ with several bags)')
    ap.add_argument('--plots', type=Path, metavar='DIR',
                    help='write DIR/<label>.png (DIR/comparison.png, overlaid, with several bags)')
    ap.add_argument('--quiet', action='store_true', help='no progress lines on stderr')
    return ap


def main(argv: Sequence[str] | None = None) -> None:
    args = parser().parse_args(argv)

    def say(text: str) -> None:
        if not args.quiet:
            print(f'[{PROG}] {text}', file=sys.stderr, flush=True)

    try:
        bags = [resolve_bag(b) for b in args.bags]
    except BagError as err:
        print(f'{PROG}: BAG {err}', file=sys.stderr, flush=True)
        sys.exit(2)
    for option in ('csv', 'plots'):
        target = getattr(args, option)
        if target is not None and target.exists() and not target.is_dir():
            print(f'{PROG}: --{option} {str(target)!r} exists and is not a directory',
                  file=sys.stderr, flush=True)
            sys.exit(2)
    runs, records = [], []
    try:
        for bag in bags:
            say(f'reading {bag}')
            run, record = analyze(bag)
            runs.append(run)
            records.append(record)
        for run, label in zip(runs, _unique([r['label'] for r in runs])):
            run['label'] = label
        output: dict[str, Any] = {'runs': runs}
        if args.csv is not None:
            from kite_control.bags.to_csv import export_csv
            for run in runs:
                folder = args.csv if len(runs) == 1 else args.csv / run['label']
                say(f"CSV of {run['label']} -> {folder}")
                run['csv'] = export_csv(run['bag'], folder)
        if args.plots is not None:
            from kite_control.analysis.plots import plot_runs
            args.plots.mkdir(parents=True, exist_ok=True)
            if len(runs) == 1:
                path = args.plots / f"{runs[0]['label']}.png"
                title = runs[0]['label']
            else:
                path = args.plots / 'comparison.png'
                title = ' vs '.join(r['label'] for r in runs)
            say(f'plot -> {path}')
            plot_runs(records, path, [r['label'] for r in runs], title=title)
            output['plot'] = str(path)
    except (BagError, BagReadError) as err:
        print(f'{PROG}: {err}', file=sys.stderr, flush=True)
        sys.exit(1)
    if args.json:
        print(json.dumps(output, indent=2))
    else:
        texts = [format_run(run) for run in runs]
        if len(runs) > 1:
            texts.append(format_comparison(runs))
        print('\n\n'.join(texts))


if __name__ == '__main__':
    main()

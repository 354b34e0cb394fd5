"""What a campaign reports (ROS-free), per controller: the violation probability (runs
whose minimum height is below h_min - 0.5 m) with its Wilson interval, time below h_min
and the lowest height; thrust (mean, median, p5, p95) and the paired difference to a
reference controller with a bootstrap interval; infeasible, failed and fallback steps;
solve time per step. Inside the tree's box, drifted out of it within the flight (a
drifting campaign's plant drawn inside whose drift takes it out), and just outside it,
separately. Each design
variant is also paired with the design it varies (``multistage_1_adaptive`` with
``multistage_1``, ``multistage_1_fast@realtime`` with ``multistage_1_fast``): the
thrust difference over the draws both flew and the violations of each there. Where the
estimator flew beside the runs, its accuracy 30 s in (median and p95 over the draws).
Written as ``campaign.json``, ``campaign.csv``, ``campaign.md`` and three figures.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from kite_control.experiments.campaign import (VIOLATION_MARGIN_M, ControllerFigures, Draw,
                                               paired_bootstrap, wilson)
from kite_plant.params import DEFAULTS

Results = dict[tuple[str, str], dict]   # (draw id, controller) -> the run's summary


def _finite(values) -> np.ndarray:
    a = np.asarray([v for v in values if v is not None], dtype=float)
    return a[np.isfinite(a)]


def _spread(values) -> dict:
    a = _finite(values)
    if not len(a):
        return {'mean': None, 'median': None, 'p5': None, 'p95': None, 'max': None}
    return {'mean': float(a.mean()), 'median': float(np.median(a)),
            'p5': float(np.percentile(a, 5)), 'p95': float(np.percentile(a, 95)),
            'max': float(a.max())}


def _violations(lows, h_min: float) -> int:
    """Runs whose minimum height (None: none recorded) is below h_min - VIOLATION_MARGIN_M."""
    return sum(1 for h in lows if h is None or h < h_min - VIOLATION_MARGIN_M)


def controller_figures(draws: Sequence[Draw], results: Results, controller: str,
                       reference: str, h_min: float = DEFAULTS.h_min,
                       seed: int = 0) -> ControllerFigures:
    runs = [results[(d.id, controller)] for d in draws if (d.id, controller) in results]
    f = ControllerFigures(runs=len(runs))
    if not runs:
        return f
    lows = [r.get('min_height_m') for r in runs]
    f.violations = _violations(lows, h_min)
    f.violation = wilson(f.violations, len(runs))
    finite = _finite(lows)
    f.lowest_height_m = float(finite.min()) if len(finite) else None
    below = _finite([r.get('time_below_hmin_s') for r in runs])
    f.time_below_hmin_s = {'mean': float(below.mean()) if len(below) else None,
                           'max': float(below.max()) if len(below) else None}
    f.thrust_kN = _spread([r.get('avg_thrust_kN') for r in runs])
    pairs = [(results[(d.id, controller)].get('avg_thrust_kN'),
              results[(d.id, reference)].get('avg_thrust_kN'))
             for d in draws if (d.id, controller) in results and (d.id, reference) in results]
    diffs = [a - b for a, b in pairs if a is not None and b is not None]
    mean, lo, hi = paired_bootstrap(diffs, seed=seed)
    f.paired_diff_kN = {'reference': reference, 'pairs': len(diffs), 'mean': mean,
                        'ci95_low': lo, 'ci95_high': hi}
    f.steps = {k: int(sum(int(r.get(k) or 0) for r in runs))
               for k in ('infeasible_steps', 'failed_steps', 'fallback_steps', 'steps')}
    medians = _finite([(r.get('solve_time_s') or {}).get('median') for r in runs])
    f.solve_time_median_s = float(np.median(medians)) if len(medians) else None
    return f


def variant_base(controller: str, controllers: Sequence[str]) -> str | None:
    """The design ``controller`` varies, among ``controllers``: the longest other name
    it extends by ``_<suffix>`` or ``@<clock>`` (None for a design of its own)."""
    bases = [b for b in controllers if b != controller
             and (controller.startswith(b + '_') or controller.startswith(b + '@'))]
    return max(bases, key=len) if bases else None


def variant_pair(draws: Sequence[Draw], results: Results, variant: str, base: str,
                 h_min: float = DEFAULTS.h_min, seed: int = 0) -> dict:
    """``variant`` against ``base`` over the draws both flew: the paired thrust
    difference (mean, 95 % bootstrap interval) and each one's violations there (below
    h_min - VIOLATION_MARGIN_M, Wilson interval)."""
    both = [d for d in draws if (d.id, variant) in results and (d.id, base) in results]
    diffs = [results[(d.id, variant)].get('avg_thrust_kN') for d in both]
    diffs = [a - results[(d.id, base)]['avg_thrust_kN'] for a, d in zip(diffs, both)
             if a is not None and results[(d.id, base)].get('avg_thrust_kN') is not None]
    mean, lo, hi = paired_bootstrap(diffs, seed=seed)
    out = {'variant': variant, 'base': base, 'pairs': len(diffs), 'diff_kN_mean': mean,
           'diff_kN_ci95_low': lo, 'diff_kN_ci95_high': hi}
    for who, name in (('variant', variant), ('base', base)):
        k = _violations([results[(d.id, name)].get('min_height_m') for d in both], h_min)
        p, wlo, whi = wilson(k, len(both))
        out[f'{who}_violations'] = {'count': k, 'p': p, 'wilson_low': wlo, 'wilson_high': whi}
    return out


def estimator_accuracy(draws: Sequence[Draw], results: Results, controller: str) -> dict | None:
    """The estimator's errors 30 s in over the runs of ``controller`` that had it
    (``summary['estimator']``): median and p95 of |E0|, |c_tilde| and |v0| errors, the
    median share of confident estimates after 30 s; None without such runs."""
    blocks = [results[(d.id, controller)].get('estimator') for d in draws
              if (d.id, controller) in results]
    blocks = [b for b in blocks if isinstance(b, dict) and b.get('estimates')]
    if not blocks:
        return None
    out: dict = {'runs': len(blocks)}
    for name in ('E0', 'c_tilde', 'v0'):
        err = _finite([(b.get(f'{name}_abs_error') or {}).get('at_30s') for b in blocks])
        out[f'{name}_abs_error_at_30s'] = (
            {'median': float(np.median(err)), 'p95': float(np.percentile(err, 95))}
            if len(err) else {'median': None, 'p95': None})
    share = _finite([b.get('confident_share_after_30s') for b in blocks])
    out['confident_share_after_30s_median'] = float(np.median(share)) if len(share) else None
    return out


def campaign_report(draws: Sequence[Draw], results: Results, controllers: Sequence[str],
                    reference: str = 'standard_1', h_min: float = DEFAULTS.h_min,
                    meta: dict | None = None, duration_s: float | None = None) -> dict:
    """Per controller its figures over the draws inside the box and, if any, those
    drifted out of it within the flight (``duration_s``, default the meta's) and those
    outside; each variant against its base design (:func:`variant_pair`), and the
    estimator's accuracy where it flew (:func:`estimator_accuracy`), inside the box."""
    duration = float(duration_s if duration_s is not None
                     else (meta or {}).get('duration_s') or 0.0)
    drifted = {d.id for d in draws if d.drifts_out(duration)}
    groups = {'inside': [d for d in draws if not d.outside and d.id not in drifted],
              'drifts_out': [d for d in draws if d.id in drifted],
              'outside': [d for d in draws if d.outside]}
    out = {'meta': dict(meta or {}), 'reference': reference, 'h_min_m': h_min,
           'violation_margin_m': VIOLATION_MARGIN_M,
           'draws': {k: len(v) for k, v in groups.items()},
           'redrawn_starts': int(sum(d.redrawn for d in draws)), 'controllers': {}}
    for c in controllers:
        out['controllers'][c] = {
            name: controller_figures(group, results, c, reference, h_min).as_dict()
            for name, group in groups.items() if group}
    out['variants'] = [variant_pair(groups['inside'], results, c, b, h_min)
                       for c in controllers
                       if (b := variant_base(c, controllers)) is not None]
    out['estimator'] = {c: a for c in controllers
                        if (a := estimator_accuracy(groups['inside'], results, c)) is not None}
    return out


def _fmt(v, spec: str = '.2f') -> str:
    return '-' if v is None or (isinstance(v, float) and not math.isfinite(v)) else \
        format(v, spec)


def _ci(value, low, high, spec: str = '.2f') -> str:
    """``value [low, high]``, the bounds formatted by ``spec``."""
    return f"{value} [{_fmt(low, spec)}, {_fmt(high, spec)}]"


def _table(title: str, columns: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """A titled markdown table and the blank line after it."""
    def row(cells: Sequence[str]) -> str:
        return '|' + '|'.join(f' {c} ' if c else ' ' for c in cells) + '|'
    return [f'### {title}', '', row(columns), '|' + '---|' * len(columns), *map(row, rows), '']


def markdown(report: dict) -> str:
    drifted = report['draws'].get('drifts_out', 0)
    lines = [f"Campaign: {report['draws']['inside']} draws inside the tree's box, "
             + (f"{drifted} drawn inside whose drift takes the plant out of it within the "
                "flight, " if drifted else '')
             + f"{report['draws']['outside']} just outside; {report['redrawn_starts']} starts "
             f"redrawn. Violation: minimum height below h_min - "
             f"{report['violation_margin_m']:g} m (95 % Wilson interval). Paired thrust "
             f"difference to {report['reference']} (95 % bootstrap interval).", '']
    titles = {'inside': 'inside', 'drifts_out': 'drifts out of the box within the flight',
              'outside': 'outside'}
    for group in titles:
        figures = [(c, g[group]) for c, g in report['controllers'].items() if group in g]
        if not figures:
            continue
        rows = []
        for c, f in figures:
            if not f['runs']:   # (listed, none of its runs finished yet)
                rows.append([c, '0', 'no run finished yet', '', '', '', '', ''])
                continue
            v, t, d = f['violation'], f['thrust_kN'], f['paired_diff_kN']
            solve = f['solve_time_median_s']
            rows.append([
                c, str(f['runs']), _ci(f['violations'], v['wilson_low'], v['wilson_high'], '.3f'),
                _fmt(f['lowest_height_m']), f"{_fmt(t['mean'])} / {_fmt(t['p5'])} / "
                f"{_fmt(t['p95'])}", _ci(_fmt(d['mean']), d['ci95_low'], d['ci95_high']),
                f"{f['steps'].get('infeasible_steps', 0)} / "
                f"{f['steps'].get('fallback_steps', 0)}",
                _fmt(solve * 1e3 if solve is not None else None, '.0f')])
        lines += _table(titles[group], [
            'controller', 'runs', 'violations [95 % CI]', 'lowest h [m]',
            'thrust mean / p5 / p95 [kN]', 'paired diff [kN] [95 % CI]',
            'infeasible / fallback steps', 'solve median [ms]'], rows)
    if report.get('variants'):
        lines += _table(
            'variants against their base design (inside, paired)',
            ['variant', 'base', 'pairs', 'thrust diff [kN] [95 % CI]',
             'violations variant [95 % CI]', 'violations base [95 % CI]'],
            [[v['variant'], v['base'], str(v['pairs']),
              _ci(_fmt(v['diff_kN_mean']), v['diff_kN_ci95_low'], v['diff_kN_ci95_high']),
              *(_ci(w['count'], w['wilson_low'], w['wilson_high'], '.3f')
                for w in (v['variant_violations'], v['base_violations']))]
             for v in report['variants']])
    if report.get('estimator'):
        rows = []
        for c, a in report['estimator'].items():
            e, ct, v = (a[f'{n}_abs_error_at_30s'] for n in ('E0', 'c_tilde', 'v0'))
            rows.append([c, str(a['runs']),
                         f"{_fmt(e['median'], '.3f')} / {_fmt(e['p95'], '.3f')}",
                         f"{_fmt(ct['median'], '.4f')} / {_fmt(ct['p95'], '.4f')}",
                         f"{_fmt(v['median'])} / {_fmt(v['p95'])}",
                         _fmt(a['confident_share_after_30s_median'])])
        lines += _table('estimator accuracy 30 s in (inside; median / p95 over the runs)',
                        ['controller', 'runs', 'abs. E0 error', 'abs. c_tilde error',
                         'abs. v0 error [m/s]', 'confident after 30 s (median share)'], rows)
    return '\n'.join(lines)


def write_report(report: dict, draws: Sequence[Draw], results: Results, out: Path) -> None:
    """campaign.json, campaign.md, campaign.csv (one row per run) and the figures."""
    out.mkdir(parents=True, exist_ok=True)
    (out / 'campaign.json').write_text(json.dumps(report, indent=2, default=float))
    (out / 'campaign.md').write_text(markdown(report))
    by_id = {d.id: d for d in draws}
    with open(out / 'campaign.csv', 'w', newline='', encoding='utf-8') as fh:
        w = csv.writer(fh)
        duration = float(report.get('meta', {}).get('duration_s') or 0.0)
        w.writerow(['draw', 'controller', 'outside', 'drifts_out', 'E0', 'c_tilde',
                    'avg_thrust_kN',
                    'min_height_m', 'time_below_hmin_s', 'infeasible_steps', 'complete'])
        for (draw_id, c), s in sorted(results.items()):
            d = by_id.get(draw_id)
            if d is None:
                continue
            w.writerow([draw_id, c, d.outside, d.drifts_out(duration), d.E0, d.c_tilde,
                        s.get('avg_thrust_kN'),
                        s.get('min_height_m'), s.get('time_below_hmin_s'),
                        s.get('infeasible_steps'), s.get('complete')])
    plot_campaign(report, draws, results, out)


def plot_campaign(report: dict, draws: Sequence[Draw], results: Results, out: Path) -> None:
    """The CDF of minimum height per controller, (E0, c_tilde) scatters coloured by the
    minimum height (one panel per controller), and the paired thrust differences."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    controllers = list(report['controllers'])
    h_min = report['h_min_m']
    fig = Figure(figsize=(7, 4.5))
    ax = fig.add_subplot()
    for c in controllers:
        h = np.sort(_finite([results[(d.id, c)].get('min_height_m') for d in draws
                             if (d.id, c) in results]))
        if len(h):
            ax.step(h, np.arange(1, len(h) + 1) / len(h), where='post', label=c)
    ax.axvline(h_min - VIOLATION_MARGIN_M, color='k', ls='--', lw=0.8)
    ax.set(xlabel='minimum height [m]', ylabel='share of runs', title='minimum height')
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    FigureCanvasAgg(fig).print_png(str(out / 'campaign_min_height_cdf.png'))
    fig = Figure(figsize=(3.2 * len(controllers), 3.2))
    for i, c in enumerate(controllers):
        ax = fig.add_subplot(1, len(controllers), i + 1)
        pts = [(d.E0, d.c_tilde, results[(d.id, c)].get('min_height_m')) for d in draws
               if (d.id, c) in results and results[(d.id, c)].get('min_height_m') is not None]
        if pts:
            e, ct, h = np.array(pts).T
            sc = ax.scatter(e, ct, c=h, cmap='viridis', vmin=h_min - 5, vmax=h_min + 20, s=14)
            fig.colorbar(sc, ax=ax, label='min height [m]')
        ax.set(xlabel='E0', ylabel='c_tilde', title=c)
    fig.tight_layout()
    FigureCanvasAgg(fig).print_png(str(out / 'campaign_scatter.png'))
    fig = Figure(figsize=(7, 4))
    ax = fig.add_subplot()
    ref = report['reference']
    for i, c in enumerate(c for c in controllers if c != ref):
        diffs = [results[(d.id, c)]['avg_thrust_kN'] - results[(d.id, ref)]['avg_thrust_kN']
                 for d in draws if (d.id, c) in results and (d.id, ref) in results
                 and results[(d.id, c)].get('avg_thrust_kN') is not None
                 and results[(d.id, ref)].get('avg_thrust_kN') is not None]
        ax.scatter(np.full(len(diffs), i) + np.linspace(-0.2, 0.2, len(diffs)), diffs, s=10,
                   label=c)
    ax.axhline(0.0, color='k', lw=0.8)
    ax.set(ylabel=f'thrust - {ref} [kN]', title='paired thrust differences')
    if len(controllers) > 1:
        ax.legend(fontsize=8)
    FigureCanvasAgg(fig).print_png(str(out / 'campaign_paired.png'))

"""The study's tables and figures (ROS-free): table 2 (nominal NMPC against N, the settled
orbits) and table 4 (the designs on the nine plants), their JSON, Markdown and plots,
from the runs' summaries.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import numpy as np
import yaml

from kite_control.design.settings import load_yaml, resolve_design
from kite_control.experiments.study import (SINUSOID, TABLE4_CASES, Study, StudyRun, case_tag,
                                            grid_runs, recorded_code)
from kite_control.tools.provenance import same_code


TABLE2_REFERENCE_KN = {20: 243.11, 40: 250.21, 60: 241.24, 80: 255.10, 100: 252.35}


PERIODIC_REFERENCE_KN = 256.18


#: The cases the published study left out of its average row (SPEC section 3); the
#: table's second average row is over the other seven, for comparison with it.
TABLE4_PUBLISHED_EXCLUDED = [(3.0, 0.028), (3.0, 0.04)]


def table2(out: Path, jobs: int, horizons: list[int], duration: float,
           rerun_other_code: bool = False) -> dict:
    from kite_control.bags.reader import read_run
    from kite_control.analysis.orbit import DETECTION_TEXT, settled_orbit
    from kite_control.solvers.periodic import solve_periodic
    designs = out / 'designs'
    designs.mkdir(parents=True, exist_ok=True)
    base = load_yaml(resolve_design('standard_1'))
    runs = []
    for N in horizons:
        path = designs / f'nominal_N{N}.yaml'
        path.write_text(yaml.safe_dump({**base, 'name': f'nominal_N{N}', 'horizon': N},
                                       sort_keys=False))
        runs.append(StudyRun(run_id=f'N{N}', controller=str(path.resolve()),
                             true={'E0': 5.0, 'c_tilde': 0.028},
                             wind={'kind': 'constant', 'mean': 10.0}, duration=duration))
    print(f"[kite-study] table2: {len(runs)} runs of {duration:g} s, constant wind 10 m/s, "
          f"exact model; {DETECTION_TEXT}", flush=True)
    Study(out, jobs, rerun_other_code).run_all(runs)
    orbit = solve_periodic(80)
    rows, orbits = [], {}
    for N, run in zip(horizons, runs):
        record = read_run(out / 'runs' / run.run_id / 'bag')
        so = settled_orbit(record.state.phi, record.thrust.T_F)
        orbits[N] = (record, so)
        ref = TABLE2_REFERENCE_KN.get(N)
        rows.append({'N': N, 'avg_thrust_kN': so.avg_thrust_kN, 'reference_kN': ref,
                     'deviation_percent': None if ref is None else
                     100 * (so.avg_thrust_kN - ref) / ref,
                     'periods': len(so.periods), 'period_samples': so.period_samples,
                     'period_spread_kN': so.spread_kN})
    result = {'rows': rows, 'periodic_kN': orbit.avg_thrust_kN,
              'periodic_reference_kN': PERIODIC_REFERENCE_KN, 'periodic_samples': 80,
              'detection': DETECTION_TEXT, 'duration_s': duration}
    (out / 'table2.json').write_text(json.dumps(result, indent=2))
    lines = ['| N | settled avg thrust [kN] | reference [kN] | deviation | periods | '
             'period [samples] | spread [kN] |', '|---|---|---|---|---|---|---|']
    for r in rows:
        dev = '' if r['deviation_percent'] is None else f"{r['deviation_percent']:+.2f} %"
        lines.append(f"| {r['N']} | {r['avg_thrust_kN']:.2f} | {r['reference_kN'] or ''} | {dev} |"
                     f" {r['periods']} | {r['period_samples']:.1f} | "
                     f"{r['period_spread_kN']:.2f} |")
    dev = 100 * (orbit.avg_thrust_kN - PERIODIC_REFERENCE_KN) / PERIODIC_REFERENCE_KN
    lines.append(f"| periodic OCP (80) | {orbit.avg_thrust_kN:.2f} | {PERIODIC_REFERENCE_KN} | "
                 f"{dev:+.2f} % | | 80 | |")
    text = '\n'.join(lines) + f"\n\n{DETECTION_TEXT}.\n"
    (out / 'table2.md').write_text(text)
    print(text, flush=True)
    _plot_table2(out / 'table2_orbits.png', orbits, orbit)
    return result


def _plot_table2(path: Path, orbits: dict, periodic) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from kite_control.analysis.figures import phi_theta_axes
    fig = Figure(figsize=(8, 6), layout='constrained')
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    phi_theta_axes(ax, phi_lim_deg=(-70, 70), theta_lim_deg=(10, 45))
    for N, (record, so) in orbits.items():
        if so.periods:
            a, b = so.periods[-1]
            ax.plot(np.degrees(record.state.phi[a:b + 1]), np.degrees(record.state.theta[a:b + 1]),
                    label=f'N = {N}: {so.avg_thrust_kN:.2f} kN')
    ax.plot(np.degrees(periodic.x[:, 1]), np.degrees(periodic.x[:, 0]), 'k--', linewidth=2,
            label=f'periodic OCP: {periodic.avg_thrust_kN:.2f} kN')
    ax.legend(fontsize='small', loc='upper right')
    ax.set_title('settled closed-loop orbits (last period) and the periodic OCP')
    fig.savefig(path, dpi=120)


def _case_key(run: StudyRun) -> tuple:
    """What makes a run's case, the controller aside: true parameters, initial state,
    wind and length (two cases of a grid may differ in the initial state alone)."""
    return (tuple(sorted((k, float(v)) for k, v in run.true.items())),
            tuple(float(v) for v in run.x0_deg), json.dumps(run.wind, sort_keys=True),
            float(run.duration))


def _case_label(run: StudyRun) -> str:
    """``3, 0.04`` for a case given by its parameters, else the case's own ``id``."""
    tag = case_tag(run.true)
    suffix = run.run_id.split('__', 1)[1] if '__' in run.run_id else tag
    return ', '.join(f'{v:g}' for v in run.true.values()) if suffix == tag else suffix


def _mean_thrust(cell: dict, cases: list, controllers: list) -> dict:
    """Per controller, the mean thrust over ``cases`` (None unless every run of those
    cases is complete and did not crash)."""
    average = {}
    for ctrl in controllers:
        rows = [cell.get((c, ctrl)) for c in cases]
        ok = cases and all(r is not None and r['complete'] and not r['crashed'] for r in rows)
        average[ctrl] = float(np.mean([r['avg_thrust_kN'] for r in rows])) if ok else None
    return average


def tabulate(out: Path, name: str, runs: list[StudyRun], summaries: list[dict],
             published_excluded: list[tuple] | None = None) -> dict:
    """Write DIR/<name>.md, .csv, .json: thrust per case and controller, `inf.` where a run
    had an infeasible solve, and the average over cases where no controller did. With
    ``published_excluded`` ((E0, c_tilde) pairs), a second average row over the other
    cases, infeasible solves or not, as the published study averaged."""
    rows = []
    for run, s in zip(runs, summaries):
        rows.append({'run_id': run.run_id, 'case': _case_label(run),
                     'controller': Path(run.controller).stem,
                     **{k: float(v) for k, v in run.true.items()},
                     'avg_thrust_kN': s.get('avg_thrust_kN'),
                     'min_height_m': s.get('min_height_m'),
                     'time_below_hmin_s': s.get('time_below_hmin_s'),
                     'infeasible_steps': s.get('infeasible_steps'),
                     'failed_steps': s.get('failed_steps'),
                     'solve_time_s': {k: (s.get('solve_time_s') or {}).get(k)
                                      for k in ('median', 'p95', 'max')},
                     'crashed': bool(s.get('crashed')), 'crash_time_s': s.get('crash_time_s'),
                     'complete': bool(s.get('complete')), 'pending': bool(s.get('pending')),
                     'wall_time_s': s.get('wall_time_s'),
                     'same_code': None if s.get('pending') else
                     same_code(recorded_code(out / 'runs' / run.run_id))})
    controllers = list(dict.fromkeys(r['controller'] for r in rows))
    keys = [_case_key(run) for run in runs]
    cases = list(dict.fromkeys(keys))
    cell = {(key, r['controller']): r for key, r in zip(keys, rows)}
    true_of = {key: dict(key[0]) for key in keys}
    label_of = {key: r['case'] for key, r in zip(keys, rows)}
    clean = [c for c in cases if all(
        (c, ctrl) in cell and cell[(c, ctrl)]['complete'] and not cell[(c, ctrl)]['crashed']
        and not cell[(c, ctrl)]['infeasible_steps'] for ctrl in controllers)]
    average = _mean_thrust(cell, clean, controllers)
    left_out = [c for c in cases if c not in clean]
    excluded = [true_of[c] for c in left_out]
    result = {'runs': rows, 'average_row': average,
              'average_over_cases': [true_of[c] for c in clean],
              'excluded_cases': excluded,
              'pending_runs': sum(1 for r in rows if r['pending']),
              'runs_by_other_code': [r['run_id'] for r in rows if r['same_code'] is False],
              'run_wall_time_sum_s': float(sum(r['wall_time_s'] or 0.0 for r in rows))}
    published = None
    if published_excluded is not None:
        skip = {tuple(float(v) for v in pair) for pair in published_excluded}
        kept = [c for c in cases if (true_of[c].get('E0'), true_of[c].get('c_tilde')) not in skip]
        published = _mean_thrust(cell, kept, controllers)
        result['average_row_published_cases'] = published
        result['published_cases'] = [true_of[c] for c in kept]
    (out / f'{name}.json').write_text(json.dumps(result, indent=2))
    with open(out / f'{name}.csv', 'w', newline='', encoding='utf-8') as f:
        w = csv.writer(f)
        w.writerow(['case', 'controller', 'E0', 'c_tilde', 'avg_thrust_kN', 'min_height_m',
                    'time_below_hmin_s', 'infeasible_steps', 'failed_steps', 'solve_median_s',
                    'solve_p95_s', 'solve_max_s'])
        for r in rows:
            w.writerow([r['case'], r['controller'], r.get('E0'), r.get('c_tilde'),
                        r['avg_thrust_kN'], r['min_height_m'], r['time_below_hmin_s'],
                        r['infeasible_steps'], r['failed_steps'], *r['solve_time_s'].values()])

    def fmt(r, key, spec):
        v = r.get(key)
        return '-' if v is None else format(v, spec)
    head = '| case (E0, c_tilde) | ' + ' | '.join(controllers) + ' |'
    sep = '|---' * (len(controllers) + 1) + '|'
    md = ['## Average thrust over the run [kN] (`inf.`: a solve was infeasible; crashed: the '
          'kite hit the water and the run ended)', '', head, sep]
    for c in cases:
        cells = []
        for ctrl in controllers:
            r = cell.get((c, ctrl))
            if r is None or not r['complete']:
                cells.append(_unfinished(r))
            elif r['crashed']:
                cells.append(f"crashed at {r['crash_time_s']:.0f} s")
            elif r['infeasible_steps']:
                cells.append(f"inf. ({r['avg_thrust_kN']:.2f})")
            else:
                cells.append(f"{r['avg_thrust_kN']:.2f}")
        md.append(f"| {label_of[c]} | " + ' | '.join(cells) + ' |')
    md.append('| **average performance** | ' + ' | '.join(
        '-' if average[c] is None else f'**{average[c]:.2f}**' for c in controllers) + ' |')
    if published is not None:
        md.append(f'| average over the published {len(result["published_cases"])} cases | '
                  + ' | '.join('-' if published[c] is None else f'{published[c]:.2f}'
                               for c in controllers) + ' |')
    pending = result['pending_runs']
    md += ['', f"Average performance: over the {len(clean)} cases where no controller went "
           f"infeasible; excluded: {', '.join(f'({label_of[c]})' for c in left_out) or 'none'}."
           + ('' if published is None else
              " The row below it averages every case but those the published study left out ("
              + ', '.join(str(tuple(p)) for p in published_excluded)
              + "), infeasible steps or not.")
           + (f" {pending} runs are still pending: the table is partial." if pending else '')
           + (f" {len(result['runs_by_other_code'])} of the runs were made by other code than"
              " this table's (`run.json`, `code`; `--rerun-other-code` runs them again)."
              if result['runs_by_other_code'] else ''),
           '',
           '## Minimum height [m] / time below h_min [s] / infeasible steps', '', head, sep]
    for c in cases:
        cells = []
        for ctrl in controllers:
            r = cell.get((c, ctrl))
            cells.append(_unfinished(r) if r is None or not r['complete'] else
                         f"{fmt(r, 'min_height_m', '.2f')} / "
                         f"{fmt(r, 'time_below_hmin_s', '.1f')} / {r['infeasible_steps']}")
        md.append(f"| {label_of[c]} | " + ' | '.join(cells) + ' |')
    md += ['', '## Solve time per step [ms]: median / p95 / max', '', head, sep]
    for c in cases:
        cells = []
        for ctrl in controllers:
            r = cell.get((c, ctrl))
            st = r['solve_time_s'] if r else {}
            cells.append('-' if not r or st.get('median') is None else
                         f"{st['median'] * 1e3:.0f} / {st['p95'] * 1e3:.0f} / "
                         f"{st['max'] * 1e3:.0f}")
        md.append(f"| {label_of[c]} | " + ' | '.join(cells) + ' |')
    text = '\n'.join(md) + '\n'
    (out / f'{name}.md').write_text(text)
    print(text, flush=True)
    return result


def _unfinished(row: dict | None) -> str:
    """The table cell of a run without a complete summary."""
    return 'pending' if row is not None and row['pending'] else 'failed'


def table4(out: Path, jobs: int, controllers, duration: float, monitor: str,
           report_only: bool = False, rerun_other_code: bool = False) -> dict:
    cases = [{'E0': E0, 'c_tilde': c} for E0, c in TABLE4_CASES]
    runs = grid_runs(controllers, cases, duration, dict(SINUSOID), monitor)
    study = Study(out, jobs, rerun_other_code)
    if report_only:
        out.mkdir(parents=True, exist_ok=True)
        summaries = study.collect(runs)
        pending = sum(1 for s in summaries if s.get('pending'))
        print(f"[kite-study] table4 report: {len(runs) - pending} of {len(runs)} runs "
              f"finished, {pending} pending (nothing is run)", flush=True)
        result = tabulate(out, 'table4', runs, summaries, TABLE4_PUBLISHED_EXCLUDED)
        _plot_table4(out, runs)
        return result
    print(f"[kite-study] table4: {len(runs)} runs ({len(cases)} cases x {len(controllers)} "
          f"controllers) of {duration:g} s, {jobs} at a time", flush=True)
    t0 = time.monotonic()
    summaries = study.run_all(runs)
    result = tabulate(out, 'table4', runs, summaries, TABLE4_PUBLISHED_EXCLUDED)
    result['wall_time_s'] = time.monotonic() - t0
    (out / 'table4.json').write_text(json.dumps(result, indent=2))
    _plot_table4(out, runs)
    print(f"[kite-study] table4 done in {result['wall_time_s']:.0f} s (this invocation; "
          f"the runs' own wall times add up to {result['run_wall_time_sum_s']:.0f} s) -> {out}",
          flush=True)
    return result


def _plot_table4(out: Path, runs: list[StudyRun]) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from kite_control.analysis.figures import phi_theta_axes, plot_phi_theta
    from kite_control.bags.reader import read_run
    by_id = {r.run_id: r for r in runs}

    def rid(ctrl, E0, c):
        return f"{ctrl}__{case_tag({'E0': E0, 'c_tilde': c})}"

    def record(ctrl, E0, c):
        if rid(ctrl, E0, c) not in by_id:
            return None
        try:
            d = out / 'runs' / rid(ctrl, E0, c)
            if not json.loads((d / 'summary.json').read_text())['complete']:
                return None
            return read_run(d / 'bag')
        except Exception:  # noqa: BLE001 (a failed run has no figure)
            return None

    def records(ctrls, E0, c, name):
        """The recordings of a figure's runs, or None (and the figure file left as it
        is: e.g. drawn before, from a study folder whose bags are gone) when one of
        them is missing."""
        recs = {ctrl: record(ctrl, E0, c) for ctrl in ctrls}
        missing = [ctrl for ctrl, r in recs.items() if r is None]
        if missing and all(rid(ctrl, E0, c) in by_id for ctrl in ctrls):
            print(f"[kite-study] {name} not drawn: no complete run with its bag of "
                  f"{', '.join(missing)} on E0 = {E0:g}, c_tilde = {c:g}", flush=True)
        return None if missing else recs

    recs = records(('standard_1', 'multistage_1'), 3.0, 0.04, 'table4_trajectories')
    if recs is not None:
        fig = Figure(figsize=(8, 6), layout='constrained')
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        phi_theta_axes(ax, phi_lim_deg=(-80, 80), theta_lim_deg=(0, 60))
        for ctrl, r in recs.items():
            plot_phi_theta(ax, r, label=ctrl)
        ax.legend(fontsize='small')
        ax.set_title('true plant E0 = 3, c_tilde = 0.04')
        fig.savefig(out / 'table4_trajectories_E0_3_c_0.04.png', dpi=120)

    recs = records(('standard_2', 'multistage_1'), 7.0, 0.028, 'table4_timeseries')
    if recs is None:
        return
    fig = Figure(figsize=(10, 8), layout='constrained')
    FigureCanvasAgg(fig)
    axes = fig.subplots(4, 1, sharex=True)
    for ctrl, r in recs.items():
        axes[0].plot(r.state.t, np.degrees(r.state.psi), label=ctrl)
        axes[1].plot(r.thrust.t, r.thrust.T_F / 1e3, label=ctrl)
        u = r.plant_status.get('u_applied')
        if u is not None:
            axes[2].step(r.plant_status.t, u, where='post', label=ctrl)
        axes[3].plot(r.wind.t, r.wind.v0, color='tab:gray')
    for ax, lab in zip(axes, ('psi [deg]', 'thrust [kN]', 'u [-]', 'v0 [m/s]')):
        ax.set_ylabel(lab)
        ax.grid(True, alpha=0.3)
    if axes[0].get_lines():
        axes[0].legend(fontsize='small')
    axes[-1].set_xlabel('t [s]')
    fig.suptitle('true plant E0 = 7, c_tilde = 0.028')
    fig.savefig(out / 'table4_timeseries_E0_7_c_0.028.png', dpi=120)

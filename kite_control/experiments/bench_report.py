"""What ``kite-bench`` reports (ROS-free): per-step time statistics of each contender, the
ratios measured side by side, the closed loops' figures, as JSON and as text.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from kite_control.analysis.figures import HEIGHT_TOLERANCE_M

if TYPE_CHECKING:   # (bench imports this module)
    from kite_control.experiments.bench_contender import Contender

#: The two ways our controllers are solved.
PATHS = ('ipopt', 'fast')


def _stats(values: list[float]) -> dict[str, float | None]:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if not v.size:
        return {'median': None, 'p95': None, 'max': None, 'mean': None}
    return {'median': float(np.median(v)), 'p95': float(np.percentile(v, 95)),
            'max': float(np.max(v)), 'mean': float(np.mean(v))}


def breakdown(profiles: list[dict]) -> dict[str, Any]:
    """Where an IPOPT path's step time went: solves per step (a softened step's retries
    are more solves), iterations, the share of the steps that were retried and of the
    solve time they took, and the share spent evaluating the NLP's functions and
    derivatives (the rest is IPOPT's linear algebra and bookkeeping)."""
    solves = np.array([p['solves'] for p in profiles], dtype=float)
    iters = np.array([p['iterations'] for p in profiles], dtype=float)
    solve_s = np.array([p['solve_s'] for p in profiles], dtype=float)
    evaluation_s = np.array([p['evaluation_s'] for p in profiles], dtype=float)
    total = float(solve_s.sum())
    retried = solves > 1
    return {'solves_per_step_mean': float(solves.mean()),
            'iterations_per_step_median': float(np.median(iters)),
            'iterations_per_step_mean': float(iters.mean()),
            'iterations_per_solve_mean': float(iters.sum() / max(solves.sum(), 1.0)),
            'retried_steps': int(retried.sum()),
            'retried_steps_time_share': float(solve_s[retried].sum() / total) if total else None,
            'evaluation_time_share': float(evaluation_s.sum() / total) if total else None}


def summarize(c: Contender, h_min: float, Ts: float) -> dict[str, Any]:
    """The figures of one contender's closed loop (plain Python numbers)."""
    total, fb, solver = _stats(c.step_s), _stats(c.feedback_s), _stats(c.solver_s)
    res = c.results
    n = len(res)
    heights = np.asarray([c.plant.model.height_value(c.plant.x0)] + c.heights_m, dtype=float)
    infeasible = sum(r.infeasible for r in res)
    out: dict[str, Any] = {
        'implementation': c.label,
        'path': {'ours_ipopt': 'ipopt', 'ours_fast': 'fast', 'ours_fast_slowed': 'fast',
                 'do_mpc': 'do-mpc'}[c.key],
        'compute_slowdown': c.slowdown,
        'steps': n,
        'median_s': total['median'], 'p95_s': total['p95'], 'max_s': total['max'],
        'mean_s': total['mean'],
        'feedback_median_s': fb['median'], 'feedback_p95_s': fb['p95'],
        'feedback_max_s': fb['max'],
        'solver_median_s': solver['median'], 'solver_p95_s': solver['p95'],
        'solver_max_s': solver['max'],
        'iterations_median': float(np.median([r.iterations for r in res])) if n else None,
        'iterations_max': int(max(r.iterations for r in res)) if n else None,
        'avg_thrust_kN': float(np.mean(c.thrust_N)) / 1e3 if n else None,
        'min_height_m': float(np.min(heights)) if heights.size else None,
        'time_below_h_min_s': Ts * int(np.count_nonzero(
            np.asarray(c.heights_m) < h_min - HEIGHT_TOLERANCE_M)),
        'failed_steps': sum((not r.success) and not r.infeasible for r in res),
        'infeasible_steps': int(infeasible),
        'fallback_steps': sum(r.fallback for r in res),
        'setup_s': c.setup_s,
        'warmup': c.warmup,
        **c.size,
    }
    if c.profiles:
        out['breakdown'] = breakdown(c.profiles)
    bg = getattr(c.controller, 'background_stats', None)
    if bg and (bg['solve_s'] or bg['merged'] or bg['discarded']):
        solve, wait = _stats(bg['solve_s']), _stats(c.wait_s)
        out['background'] = {
            'merged': bg['merged'], 'late': bg['late'], 'discarded': bg['discarded'],
            'solve_median_s': solve['median'], 'solve_p95_s': solve['p95'],
            'solve_max_s': solve['max'], 'wait_median_s': wait['median'],
            'wait_max_s': wait['max'],
            'lead_s': float(np.median(bg['leads'])) * Ts if bg['leads']
            else c.controller.options.background_lead * Ts}
    if c.pace_s is not None:
        # steps_past_Ts: steps that found Ts already gone (the other contenders' steps
        # took longer), so the background solve had more than a sample.
        out['paced'] = {'Ts_s': c.pace_s, 'slept_median_s': _stats(c.paced_s[1:])['median'],
                        'steps_past_Ts': sum(1 for a in c.paced_s[1:] if a <= 0.0)}
    if c.error:
        out['error'] = c.error
    return out


def ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or not b > 0:
        return None
    return a / b


# ---------------------------------------------------------------------------- report
def json_ready(value: Any) -> Any:
    """``value`` with NaN and infinities replaced by None (strict JSON)."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    return value


def _fmt(v: Any, spec: str) -> str:
    return '-' if v is None else format(v, spec)


def format_report(report: dict[str, Any]) -> str:
    """The human-readable tables of a report."""
    cfg = report['config']
    lines = [
        f"kite-bench: {cfg['steps']} steps of Ts = {cfg.get('Ts', 0.3):g} s per closed loop, "
        f"x_init = {cfg['x_init_deg']} deg, true E0 = {cfg['true']['E0']:g}, "
        f"c_tilde = {cfg['true']['c_tilde']:g}, wind 10 + 5 sin(0.2 pi t) m/s;",
        'plant: PlantSimulator (CVODES) for every implementation; times are the wall time of '
        'the controller per sample (prepare + step on the fast path, which runs as with '
        f"--clock {cfg.get('fast_clock', 'realtime')}).",
        'Each controller solved t = 0 once before its timed loop (untimed warm-up; do-mpc starts '
        'cold from its constant guess, every state at x_init and u = 0).',
        '',
    ]
    head = (f"{'design':<13} {'implementation':<15} {'median s':>9} {'p95 s':>8} {'max s':>8} "
            f"{'solver med':>10} {'iter':>5} {'thrust kN':>9} {'min h m':>8} {'<h_min s':>8} "
            f"{'failed':>6} {'infeas':>6} {'fallbk':>6}")
    lines += [head, '-' * len(head)]
    rows: list[tuple[str, dict]] = []
    for name in report['ratios']:
        for path in PATHS:
            s = (report['ours_paths'].get(path) or {}).get(name)
            if s:
                rows.append((name, s))
        s = (report.get('fast_slowed') or {}).get(name)
        if s:
            rows.append((name, s))
        s = (report['do_mpc'] or {}).get(name)
        if s:
            rows.append((name, s))
    for name, s in rows:
        lines.append(
            f"{name:<13} {s['implementation']:<15} {_fmt(s['median_s'], '9.4f')} "
            f"{_fmt(s['p95_s'], '8.4f')} {_fmt(s['max_s'], '8.3f')} "
            f"{_fmt(s['solver_median_s'], '10.4f')} {_fmt(s['iterations_median'], '5.0f')} "
            f"{_fmt(s['avg_thrust_kN'], '9.2f')} {_fmt(s['min_height_m'], '8.2f')} "
            f"{_fmt(s['time_below_h_min_s'], '8.1f')} {s['failed_steps']:>6} "
            f"{s['infeasible_steps']:>6} {s['fallback_steps']:>6}"
            + (f"  ({s['error']})" if s.get('error') else ''))
    for name, s in rows:
        d = s.get('breakdown')
        if d:
            lines.append(
                f"  {name} {s['implementation']}: {d['solves_per_step_mean']:.2f} IPOPT solves "
                f"per step, {d['iterations_per_step_median']:.0f} iterations per step "
                f"(median), {d['retried_steps']} steps retried taking "
                f"{100 * (d['retried_steps_time_share'] or 0.0):.0f} % of the solve time; "
                f"function and derivative evaluations "
                f"{100 * (d['evaluation_time_share'] or 0.0):.0f} %, the rest IPOPT's "
                f"linear algebra")
        b = s.get('background')
        if b:
            text = (f"  {name} {s['implementation']}: background IPOPT solves {b['merged']} "
                    f"merged, {b['discarded']} discarded ({b['late']} ended late); solve median "
                    f"{_fmt(b['solve_median_s'], '.3f')} s, p95 "
                    f"{_fmt(b['solve_p95_s'], '.3f')} s against a lead of "
                    f"{b['lead_s']:.2f} s (median)")
            if cfg.get('fast_clock') == 'lockstep':
                text += (f"; lock-step wait for it (not counted above) median "
                         f"{_fmt(b['wait_median_s'], '.3f')} s, max "
                         f"{_fmt(b['wait_max_s'], '.3f')} s")
            lines.append(text)
        pace = s.get('paced')
        if pace:
            lines.append(f"  {name} {s['implementation']}: steps paced at Ts = "
                         f"{pace['Ts_s']:g} s as on the wall clock (slept "
                         f"{_fmt(pace['slept_median_s'], '.3f')} s median, not counted); "
                         f"{pace['steps_past_Ts']} of {max(s['steps'] - 1, 0)} steps found "
                         f"Ts already gone (the other implementations' steps took longer)")
    for name, e in (report.get('estimator') or {}).items():
        share = e.get('median_over_ipopt_step')
        lines.append(f"  {name} estimator (EKF, beside ours (IPOPT)): {e['median_s'] * 1e3:.2f} "
                     f"ms median per sample, p95 {e['p95_s'] * 1e3:.2f} ms, max "
                     f"{e['max_s'] * 1e3:.2f} ms"
                     + (f" ({100 * share:.2f} % of the IPOPT step)" if share else ''))
    for name, slow in (report.get('fast_slowed') or {}).items():
        fast = (report['ours_paths'].get('fast') or {}).get(name)
        if fast:
            lines.append(
                f"{name}: fast path {slow['compute_slowdown']:g}x slowed against unslowed, "
                f"side by side: step median {_fmt(slow['median_s'], '.4f')} against "
                f"{_fmt(fast['median_s'], '.4f')} s, thrust {_fmt(slow['avg_thrust_kN'], '.2f')} "
                f"against {_fmt(fast['avg_thrust_kN'], '.2f')} kN, infeasible "
                f"{slow['infeasible_steps']} against {fast['infeasible_steps']}, min height "
                f"{_fmt(slow['min_height_m'], '.2f')} against "
                f"{_fmt(fast['min_height_m'], '.2f')} m")
    lines.append('')
    lines.append('warm-up solve at t = 0 (untimed):')
    for name, s in rows:
        w = s['warmup']
        if 'error' in w:
            lines.append(f"  {name:<13} {s['implementation']:<15} {w['error']}")
        else:
            lines.append(f"  {name:<13} {s['implementation']:<15} {w['iterations']:>5} "
                         f"iterations, {w['time_s']:7.2f} s, {w['status']}")
    lines.append('')
    for name, r in report['ratios'].items():
        best = report['ours'][name]
        if r['median_best'] is None:
            lines.append(f'{name}: no do-mpc ratio (do-mpc not run)')
            continue
        text = (f"{name}: do-mpc / ours ({best['path']} path, our fastest): median "
                f"{r['median_best']:.2f}x, p95 {_fmt(r['p95_best'], '.2f')}x, max "
                f"{_fmt(r['max_best'], '.2f')}x")
        if best['path'] != 'ipopt' and r['median_ipopt'] is not None:
            text += (f"; over our IPOPT path: median {r['median_ipopt']:.2f}x, "
                     f"p95 {_fmt(r['p95_ipopt'], '.2f')}x")
        lines.append(text)
    for key, note in report['notes'].items():
        lines.append(f'note ({key}): {note}')
    return '\n'.join(lines)

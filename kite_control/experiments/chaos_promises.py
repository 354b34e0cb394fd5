"""What kite-chaos promises, judged on the recording alone (ROS-free): :func:`evidence_from`
takes what the promises need from the run's bags, :func:`promises` judges each; pure, so
the tests break each promise on purpose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from kite_plant import topics


#: [s] of message time the killed recorder's own bag may lack before the kill: its chunks
#: close each 1 s of message time, but in lock-step message time runs several times
#: faster than the wall clock, so the recorder's lag behind the plant (a few tenths of a
#: second under load) adds up to about 1 s more (seen: 1.5 s). The restarted recorder's
#: durable history covers the rest (recording_loss_s, 0 s).
LOSS_BOUND_S = 2.0


HEIGHT_MARGIN_M = 1.0


STRANGER = 'kite_chaos'


@dataclass
class Fault:
    name: str
    at_s: float
    done: bool = False
    info: dict = field(default_factory=dict)


@dataclass
class Evidence:
    """What the promises are judged on, taken from the recording (both bags)."""

    h_min: float
    Ts: float
    heights: np.ndarray                  # every recorded height [m]
    plant: dict[str, np.ndarray]         # t, u_applied, source, timeouts, forged_commands
    monitor: dict[str, np.ndarray]       # t, u, override, forged/rejected counts
    controller: dict[str, np.ndarray]    # t, forged_states, rejected_states
    extra_publisher_topics: list[str]    # every 'extra_publisher_topics' value seen
    diagnostics_errors: list[tuple[str, str]]   # (status name, message) at level ERROR
    gaps: dict | None = None             # recording_gaps over both bags
    recovered_states_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    recovery_ok: bool = False
    runner_kill: dict | None = None
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def _col(series, key: str, default=np.nan) -> np.ndarray:
    v = series.get(key)
    return np.full(len(series.t), default, dtype=object if isinstance(default, str) else float
                   ) if v is None else np.asarray(v)


def _merge(series_list, keys: dict[str, object]) -> dict[str, np.ndarray]:
    out = {'t': np.concatenate([s.t for s in series_list]) if series_list else np.zeros(0)}
    for k, default in keys.items():
        out[k] = (np.concatenate([_col(s, k, default) for s in series_list])
                  if series_list else np.zeros(0))
    return out


def evidence_from(parts, diagnostics: list[tuple[str, int, str]], h_min: float, Ts: float
                  ) -> Evidence:
    """Evidence from the RunRecords of the run's bags and their /diagnostics rows."""
    heights = np.concatenate([p.position.z for p in parts]) if parts else np.zeros(0)
    plant = _merge([p.plant_status for p in parts],
                   {'u_applied': np.nan, 'command_source': '', 'timeouts': 0.0,
                    'forged_commands': 0.0})
    monitor = _merge([p.monitor_status for p in parts],
                     {'u': np.nan, 'override': 0.0, 'controller_healthy': 0.0,
                      'predicted_min_height_m': np.nan, 'forged_states': 0.0,
                      'forged_commands': 0.0, 'rejected_states': 0.0,
                      'rejected_commands': 0.0})
    controller = _merge([p.controller_status for p in parts],
                        {'forged_states': 0.0, 'rejected_states': 0.0, 'inactive_states': 0.0})
    extra = sorted({str(v) for p in parts
                    for s in (p.monitor_status, p.controller_status, p.plant_status)
                    for v in (s.get('extra_publisher_topics') if s.get('extra_publisher_topics')
                              is not None else []) if v is not None and v == v})
    errors = [(name, msg) for name, level, msg in diagnostics if level == 2]
    return Evidence(h_min=h_min, Ts=Ts, heights=heights, plant=plant, monitor=monitor,
                    controller=controller, extra_publisher_topics=extra,
                    diagnostics_errors=errors)


def _nanmax(a) -> float:
    a = np.asarray(a, dtype=float)
    return float(np.nanmax(a)) if len(a) and np.isfinite(a).any() else 0.0


def refused_count(d: dict[str, np.ndarray], *keys: str, after: float = -math.inf,
                  until: float = math.inf) -> int:
    """How many inputs a node refused: its counters' growth from before ``after`` [s] to
    the last status before ``until`` [s] (the next fault's, so that one fault's refusals
    never pass for another's)."""
    t = np.asarray(d['t'], float)
    total = 0
    for k in keys:
        v = np.asarray(d[k], float)
        before = v[t < after] if np.isfinite(after) else np.zeros(0)
        total += int(_nanmax(v[t < until]) - _nanmax(before))
    return total


def applied_not_the_gates(ev: Evidence) -> list[float]:
    """Stamps [s] at which the plant applied, as the controller's, an input that was not
    the monitor's decision for that sample."""
    decided: dict[int, float] = {}
    for t, u in zip(ev.monitor['t'], ev.monitor['u']):
        decided[int(round(t / ev.Ts))] = float(u)
    bad = []
    for t, u, src in zip(ev.plant['t'], ev.plant['u_applied'], ev.plant['command_source']):
        if src != 'controller':
            continue
        want = decided.get(int(round(t / ev.Ts)))
        if want is None or not math.isfinite(u) or abs(float(u) - want) > 1e-9:
            bad.append(float(t))
    return bad


def promises(ev: Evidence, faults: list[Fault], restart_after_s: float,
             recorder_kill_t: float | None) -> tuple[dict[str, dict], dict[str, bool]]:
    """Per fault its figures and ``ok``; and every promise. Pure: the tests feed it
    evidence with one thing broken at a time."""
    out: dict[str, dict] = {}
    bad_applied = applied_not_the_gates(ev)
    p: dict[str, bool] = {
        'min_height': bool(len(ev.heights)) and float(ev.heights.min()) >= ev.h_min
        - HEIGHT_MARGIN_M,
        'no_unexpected_exit': not ev.errors and not ev.warnings,
        'applied_inputs_are_the_gates': bool(len(ev.plant['t'])) and not bad_applied,
    }
    injected = sorted(f.info['t_s'] for f in faults if f.info.get('t_s') is not None)
    for f in faults:
        t0 = f.info.get('t_s', math.inf)
        t1 = next((t for t in injected if t > t0), math.inf)   # the next fault's
        r: dict = {'t_s': f.info.get('t_s'), 'injected': f.done}
        if f.name == 'bad_states':
            mon = refused_count(ev.monitor, 'rejected_states', 'forged_states', after=t0,
                                until=t1)
            ctl = refused_count(ev.controller, 'rejected_states', 'forged_states', after=t0,
                                until=t1)
            r.update(monitor_refused=mon, controller_refused=ctl, ok=mon >= 2 and ctl >= 2)
        elif f.name == 'bad_commands':
            mon = refused_count(ev.monitor, 'rejected_commands', 'forged_commands', after=t0,
                                until=t1)
            r.update(monitor_refused=mon, ok=mon >= 2)
        elif f.name == 'stale_burst':
            r.update(applied_not_the_gates=len(bad_applied), ok=not bad_applied)
        elif f.name == 'forged_future_state':
            r.update(_forged_future(ev, t0, t1))
        elif f.name == 'stranger_commands':
            r.update(_stranger(ev, t0, t1, bad_applied))
        elif f.name == 'controller_kill':
            r.update(_controller_kill(ev, t0, restart_after_s))
        elif f.name == 'controller_pause':
            r.update(_controller_pause(ev, t0, restart_after_s, f.info.get('transitions', {})))
        elif f.name == 'recorder_kill':
            r.update(_recorder_kill(ev, recorder_kill_t))
        r['ok'] = bool(f.done and r['ok'])
        out[f.name] = r
    seen = [t for t in ev.extra_publisher_topics if topics.STATE in t and STRANGER in t]
    out['second_publisher'] = {'reported': seen[:3], 'ok': bool(seen)}
    if ev.runner_kill is not None:
        rk = dict(ev.runner_kill)
        rk['ok'] = rk.get('nodes_left_after_5s') == 0 and bool(rk.get('domain_reusable'))
        out['runner_kill'] = rk
    for name, r in out.items():
        p[f'fault_{name}'] = bool(r['ok'])
    return out, p


def _forged_future(ev: Evidence, t0: float, t1: float) -> dict:
    """Refused by both, never the reference: every later state decided, no timeout."""
    mon = refused_count(ev.monitor, 'forged_states', 'rejected_states', after=t0, until=t1)
    ctl = refused_count(ev.controller, 'forged_states', 'rejected_states', after=t0, until=t1)
    t = np.asarray(ev.plant['t'], float)
    timeouts = np.asarray(ev.plant['timeouts'], float)
    later = timeouts[t > t0 + ev.Ts]
    before = timeouts[t <= t0]
    new_timeouts = int(_nanmax(later) - _nanmax(before)) if len(later) else 0
    decided = {int(round(x / ev.Ts)) for x in ev.monitor['t']}
    applied = {int(round(x / ev.Ts)) for x in t[t > t0]}
    undecided = len(applied - decided)
    return {'monitor_refused': mon, 'controller_refused': ctl,
            'timeouts_after': new_timeouts, 'undecided_after': undecided,
            'ok': mon >= 2 and ctl >= 2 and new_timeouts == 0 and undecided == 0}


def _stranger(ev: Evidence, t0: float, t1: float, bad_applied: list[float]) -> dict:
    forged = refused_count(ev.plant, 'forged_commands', after=t0, until=t1)
    raised = [m for n, m in ev.diagnostics_errors
              if n.startswith('kite_plant') and 'forged_commands' in m]
    return {'plant_refused': forged, 'applied': len(bad_applied),
            'diagnostics_error': bool(raised),
            'ok': forged >= 2 and not bad_applied and bool(raised)}


def _controller_kill(ev: Evidence, t0: float, restart_after_s: float) -> dict:
    ot = np.asarray(ev.monitor['t'], float)
    override = np.asarray(ev.monitor['override'], float) > 0.5
    window = (ot > t0 + 0.5) & (ot < t0 + restart_after_s)
    covered = bool(window.any() and override[window].all())
    resumed = bool(np.any(np.asarray(ev.controller['t'], float) > t0 + restart_after_s))
    after = ot > t0 + restart_after_s
    handed_back = bool(np.any(~override[after]))
    # Holding on is right where the controller's own plan went below h_min once it was
    # back (the monitor's worst case of a healthy controller's command): that override
    # is the height's, not the fault's.
    n = len(ot)
    healthy = np.asarray(ev.monitor.get('controller_healthy', np.zeros(n)), float) > 0.5
    worst = np.asarray(ev.monitor.get('predicted_min_height_m', np.full(n, np.nan)), float)
    held_for_height = bool(np.any(after & healthy & (worst < ev.h_min)))
    return {'monitor_covered_the_gap': covered, 'controller_resumed': resumed,
            'handed_back': handed_back, 'held_for_height': held_for_height,
            'ok': covered and resumed and (handed_back or held_for_height)}


def _controller_pause(ev: Evidence, t0: float, pause_s: float,
                      transitions: dict[str, bool | None]) -> dict:
    """The controller, deactivated for ``pause_s``, answered no state meanwhile (it
    counts the states it left unanswered), the monitor flew the kite through the pause,
    and handed back once the controller was active again (or held on for the height:
    see :func:`_controller_kill`)."""
    r = _controller_kill(ev, t0, pause_s)
    ct = np.asarray(ev.controller['t'], float)
    answered = int(np.count_nonzero((ct > t0 + ev.Ts) & (ct < t0 + pause_s - ev.Ts)))
    unanswered = refused_count(ev.controller, 'inactive_states', after=t0)
    switched = transitions.get('deactivate') is True and transitions.get('activate') is True
    r.update(transitions=transitions, answered_while_inactive=answered,
             states_left_unanswered=unanswered,
             ok=r['ok'] and switched and answered == 0 and unanswered >= 1)
    return r


def _recorder_kill(ev: Evidence, t_kill: float | None) -> dict:
    st = ev.recovered_states_t
    expected = np.arange(0.0, (t_kill or 0.0) - LOSS_BOUND_S + 1e-9, ev.Ts)
    have = set(np.round(st / ev.Ts).astype(int).tolist()) if len(st) else set()
    missing = sorted(set(np.round(expected / ev.Ts).astype(int).tolist()) - have)
    gaps = ev.gaps or {}
    loss = gaps.get('recording_loss_s')
    return {'recovered_states': int(len(st)),
            'last_recovered_t_s': float(st.max()) if len(st) else None,
            'missing_older_than_bound': len(missing), 'recording_loss_s': loss,
            'missing_ranges': {k: v.get('ranges') for k, v in gaps.get('topics', {}).items()
                               if v.get('missing_samples')},
            'ok': not missing and ev.recovery_ok and loss == 0.0}

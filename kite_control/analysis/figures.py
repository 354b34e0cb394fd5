"""Figures and plots of one recorded run (SPEC section 3). ROS-free.

:func:`summarize` gives the per-run figures of the closed-loop study;
:func:`plot_trajectory` draws the phi-theta trajectory beside time series. The axes
helpers (:func:`phi_theta_axes`, :func:`plot_phi_theta`) are meant for study plots too.
Figures are built with :class:`matplotlib.figure.Figure` (Agg canvas, no pyplot state).
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from kite_control.bags.gaps import recording_gaps
from kite_control.bags.reader import RunRecord, flag_is, run_h_min, sample_time
from kite_plant import topics
from kite_plant.params import DEFAULTS

#: Tether length [m] and minimum height [m] used when a run does not say (SPEC Table 1).
DEFAULT_L = DEFAULTS.L
DEFAULT_H_MIN = DEFAULTS.h_min
#: The monitor's status topic (kite_plant.topics.MONITOR_STATUS).
MONITOR_STATUS_TOPIC = topics.MONITOR_STATUS
#: A height this far under h_min [m] does not count as time below h_min.
HEIGHT_TOLERANCE_M = 0.01


def summarize(record: RunRecord) -> dict[str, Any]:
    """Per-run figures (plain Python numbers, None where the run gives no data).

    avg_thrust_kN: mean of the thrust samples [kN] (each covers one Ts, so it is the
    time average); min_height_m: min of position z [m]; time_below_hmin_s: Ts times the
    number of position samples with z < h_min - HEIGHT_TOLERANCE_M [s] (1 cm: the
    controllers' collocation leaves the plant up to about 1e-5 m under a constraint it
    flies along, which is no violation); infeasible_steps; failed_steps
    (success false and not infeasible); command_timeouts (max of the plant's
    ``timeouts``); solve_time_s: median, p95 (linear), max [s] and steps; steps: thrust
    samples; duration_s: steps * Ts [s]; deadline_misses (real-time: samples whose
    answer came later than Ts, max of the plant's count); latency_s: median, p95, max of
    the delay from state to command [s] (wall clock, measured by the plant).
    """
    thrust = np.asarray(record.thrust.T_F, dtype=float)
    z = np.asarray(record.position.z, dtype=float)
    Ts = sample_time(record)
    hmin = run_h_min(record)
    cs = record.controller_status
    infeasible = flag_is(cs.get('infeasible'), True, len(cs))
    failed = flag_is(cs.get('success'), False, len(cs)) & ~infeasible
    solve = np.asarray(cs.get('solve_time_s', np.zeros(0)), dtype=float)
    solve = solve[np.isfinite(solve)]
    timeouts = np.asarray(record.plant_status.get('timeouts', np.zeros(0)), dtype=float)
    timeouts = timeouts[np.isfinite(timeouts)]
    steps = int(len(thrust))
    latency = np.asarray(record.plant_status.get('command_latency_s', np.zeros(0)), dtype=float)
    latency = latency[np.isfinite(latency)]
    misses = np.asarray(record.plant_status.get('deadline_misses', np.zeros(0)), dtype=float)
    misses = misses[np.isfinite(misses)]
    return {
        'avg_thrust_kN': float(np.mean(thrust)) / 1e3 if steps else None,
        'min_height_m': float(np.min(z)) if len(z) else None,
        'time_below_hmin_s': (Ts * int(np.count_nonzero(z < hmin - HEIGHT_TOLERANCE_M))
                              if Ts is not None and hmin is not None else None),
        'infeasible_steps': int(np.count_nonzero(infeasible)),
        'failed_steps': int(np.count_nonzero(failed)),
        'command_timeouts': int(np.max(timeouts)) if len(timeouts) else 0,
        'solve_time_s': {
            'median': float(np.median(solve)) if len(solve) else None,
            'p95': float(np.percentile(solve, 95)) if len(solve) else None,
            'max': float(np.max(solve)) if len(solve) else None,
            'steps': int(len(solve)),
        },
        'steps': steps,
        'duration_s': steps * Ts if Ts is not None else None,
        'deadline_misses': int(np.max(misses)) if len(misses) else 0,
        'latency_s': {
            'median': float(np.median(latency)) if len(latency) else None,
            'p95': float(np.percentile(latency, 95)) if len(latency) else None,
            'max': float(np.max(latency)) if len(latency) else None,
        },
    }


REFUSAL_KEYS = ('forged_states', 'forged_commands', 'forged_statuses', 'rejected_states',
                'rejected_commands', 'extra_publishers')


def refused_inputs(record) -> dict[str, dict[str, int]]:
    """Per node (plant, controller, monitor) the inputs it refused by kind, and the extra
    publishers it saw, as its last status says (counters only grow)."""
    out: dict[str, dict[str, int]] = {}
    for node, series in (('plant', record.plant_status), ('controller',
                         record.controller_status), ('monitor', record.monitor_status)):
        counts = {}
        for key in REFUSAL_KEYS:
            v = series.get(key)
            if v is not None and len(v):
                a = np.asarray(v, dtype=float)
                if np.isfinite(a).any():
                    counts[key] = int(np.nanmax(a))
        if counts:
            out[node] = counts
    return out


def bag_figures(record: RunRecord, steps: int | None = None) -> dict[str, Any]:
    """The figures of kite-run's summary.json that the recording holds: :func:`summarize`,
    ``messages`` ({state, command} counts), ``fallback_steps`` (steps flagged
    ``fallback``), for the fast path's background solves ``background`` ({merged,
    discarded, late} at the last step, ``lead_median`` [samples], ``solve_s`` {median,
    p90, max} [s] of the solves that ended), when the monitor status topic was
    recorded ``monitor_overrides`` (status messages with ``override`` true),
    ``crashed`` (the plant's last command source is ``crashed``: the kite hit the
    water) and then ``crash_time_s`` (the stamp of that last plant status [s]);
    ``recording_gaps`` and ``recording_loss_s`` [s]: the plant's samples the bag lacks
    (:func:`kite_control.bags.gaps.recording_gaps`, of ``steps`` samples, None: up
    to the last one recorded); ``refused_inputs``: per node the inputs it refused
    (:func:`refused_inputs`); ``heartbeat_waits``: lock-step samples whose command took
    longer than the command timeout while the controller kept beating. The other keys of
    summary.json describe the run's configuration and processes (controller, true,
    clock, monitor, auth, wall_time_s, complete, errors)."""
    figures = summarize(record)
    figures['messages'] = {'state': len(record.state.t), 'command': len(record.steering.t)}
    cs = record.controller_status
    figures['fallback_steps'] = int(np.count_nonzero(flag_is(cs.get('fallback'), True, len(cs))))
    if cs.get('background_merged') is not None and len(cs):
        # the fast path's background IPOPT solves, counted up to the last step
        last = {k: cs.get(f'background_{k}')[-1] for k in ('merged', 'discarded', 'late')}
        leads = np.asarray(cs.get('background_lead'), dtype=float)
        figures['background'] = {k: int(v) if np.isfinite(v) else None for k, v in last.items()}
        figures['background']['lead_median'] = (float(np.median(leads[leads > 0]))
                                                if np.any(leads > 0) else None)
        # each solve's wall time, read where the count of ended solves goes up
        ended = (np.asarray(cs.get('background_merged'), dtype=float)
                 + np.asarray(cs.get('background_discarded'), dtype=float))
        solve = np.asarray(cs.get('background_solve_s', np.full(len(cs), np.nan)), dtype=float)
        new = np.flatnonzero(np.diff(np.r_[0.0, np.nan_to_num(ended)]) > 0)
        times = solve[new][np.isfinite(solve[new])]
        figures['background']['solve_s'] = (
            {'median': float(np.median(times)), 'p90': float(np.percentile(times, 90)),
             'max': float(np.max(times))} if len(times) else None)
    monitor = getattr(record, 'monitor_status', None)  # read_run of bags with the monitor
    if monitor is not None and MONITOR_STATUS_TOPIC in record.counts:
        override = monitor.get('override')
        figures['monitor_overrides'] = (
            int(np.count_nonzero(np.asarray(override, dtype=bool))) if override is not None
            else 0)
    sources = record.plant_status.get('command_source')
    figures['crashed'] = bool(sources is not None and len(sources)
                              and sources[-1] == 'crashed')
    if figures['crashed']:
        figures['crash_time_s'] = float(record.plant_status.t[-1])
    figures.update(recording_gaps([record], steps=steps).summary_fields())
    figures['refused_inputs'] = refused_inputs(record)
    beats = np.asarray(record.plant_status.get('heartbeat_waits', np.zeros(0)), dtype=float)
    beats = beats[np.isfinite(beats)]
    figures['heartbeat_waits'] = int(beats.max()) if len(beats) else 0
    if len(record.estimate):
        figures['estimator'] = estimator_figures(record)
    adapted = np.asarray(cs.get('adapted_steps', np.zeros(0)), dtype=float)
    if len(adapted) and np.isfinite(adapted).any():
        width = {n: np.asarray(cs.get(f'{n}_high'), float) - np.asarray(cs.get(f'{n}_low'), float)
                 for n in ('E0', 'c_tilde')}
        steps = np.diff(np.r_[0.0, np.nan_to_num(adapted)]) > 0
        figures['adaptation'] = {
            'adapted_steps': int(np.nanmax(adapted)), 'steps': int(len(adapted)),
            **{f'{n}_width_median_adapted': (float(np.median(w[steps])) if steps.any()
                                             else None) for n, w in width.items()}}
    return figures


#: [s] the estimator's accuracy is reported from this time on (the issue's "after 30 s").
ESTIMATOR_SETTLE_S = 30.0


def estimator_figures(record: RunRecord) -> dict[str, Any]:
    """How close the estimates came to the true plant (the plant status's E0 and
    c_tilde, and its wind v0, at each estimate's stamp): the absolute errors at
    ESTIMATOR_SETTLE_S (or the first estimate after it) and at the end, the median error
    from then on, the share of estimates from then on that were confident and
    consistent, and the filter's median cost per sample [s]."""
    est, plant = record.estimate, record.plant_status
    t = np.asarray(est.t, dtype=float)
    out: dict[str, Any] = {'estimates': int(len(t))}
    later = t >= ESTIMATOR_SETTLE_S
    for name in ('E0', 'c_tilde', 'v0'):
        truth_t = np.asarray(plant.t, dtype=float)
        truth = np.asarray(plant.get(name, np.full(len(truth_t), np.nan)), dtype=float)
        if not len(truth_t):
            continue
        true_at = np.interp(t, truth_t, truth)
        err = np.abs(np.asarray(est.get(name), dtype=float) - true_at)
        out[f'{name}_abs_error'] = {
            'at_30s': float(err[later][0]) if later.any() else None,
            'end': float(err[-1]),
            'median_after_30s': float(np.median(err[later])) if later.any() else None}
    for flag in ('confident', 'consistent'):
        v = np.asarray(est.get(flag, np.zeros(len(t))), dtype=float)
        out[f'{flag}_share_after_30s'] = (float(np.mean(v[later] > 0.5)) if later.any()
                                          else None)
    cost = np.asarray(est.get('step_s', np.full(len(t), np.nan)), dtype=float)
    cost = cost[np.isfinite(cost)]
    out['step_s_median'] = float(np.median(cost)) if len(cost) else None
    return out


# ----------------------------------------------------------------------------- plots

def hmin_boundary_deg(phi_deg: np.ndarray, L: float, h_min: float) -> np.ndarray:
    """theta [deg] of the boundary h = L sin(theta) cos(phi) = h_min over phi [deg];
    90 where no theta reaches h_min (the whole column is forbidden)."""
    cos_phi = np.cos(np.radians(np.asarray(phi_deg, dtype=float)))
    ratio = np.full_like(cos_phi, np.inf)
    np.divide(h_min, L * cos_phi, out=ratio, where=cos_phi > 0)
    return np.where(ratio <= 1.0, np.degrees(np.arcsin(np.clip(ratio, 0.0, 1.0))), 90.0)


def phi_theta_axes(ax: Axes, L: float = DEFAULT_L, h_min: float = DEFAULT_H_MIN,
                   phi_lim_deg: tuple[float, float] = (-90.0, 90.0),
                   theta_lim_deg: tuple[float, float] = (0.0, 90.0)) -> Axes:
    """Set up phi [deg] (x) vs theta [deg] (y) axes with the region h < h_min shaded."""
    phi = np.linspace(phi_lim_deg[0], phi_lim_deg[1], 721)
    boundary = hmin_boundary_deg(phi, L, h_min)
    ax.fill_between(phi, theta_lim_deg[0], boundary, color='tab:red', alpha=0.15,
                    linewidth=0, label=f'h < {h_min:g} m')
    ax.plot(phi, boundary, color='tab:red', linewidth=1.0)
    ax.set_xlim(*phi_lim_deg)
    ax.set_ylim(*theta_lim_deg)
    ax.set_xlabel('phi [deg]')
    ax.set_ylabel('theta [deg]')
    ax.grid(True, alpha=0.3)
    return ax


def plot_phi_theta(ax: Axes, record: RunRecord, label: str | None = None, **style: Any):
    """Add the measured phi-theta trajectory of a run to phi-theta axes; returns the line."""
    style = {'linewidth': 1.0, **style}
    (line,) = ax.plot(np.degrees(record.state.phi), np.degrees(record.state.theta),
                      label=label, **style)
    if len(record.state.t):
        ax.plot(math.degrees(record.state.phi[0]), math.degrees(record.state.theta[0]),
                marker='o', color=line.get_color(), markersize=4)
    return line


def _limits(values: np.ndarray, low: float, high: float, margin: float = 5.0):
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if not len(v):
        return low, high
    return max(low, float(v.min()) - margin), min(high, float(v.max()) + margin)


def override_spans(record: RunRecord) -> list[tuple[float, float]]:
    """(first, last) stamps [s] of each run of samples the monitor overrode (its status
    ``override``); empty without a monitor."""
    ms = record.monitor_status
    flags = flag_is(ms.get('override'), True, len(ms))
    spans: list[tuple[float, float]] = []
    start: float | None = None
    last = 0.0
    for t, on in zip(ms.t, flags):
        if on and start is None:
            start = float(t)
        elif not on and start is not None:
            spans.append((start, last))
            start = None
        last = float(t)
    if start is not None:
        spans.append((start, last))
    return spans


def controller_command(record: RunRecord) -> tuple[np.ndarray, np.ndarray]:
    """The controller's own command per sample [s], [-]: the monitor's ``controller_u``
    where a monitor stood between controller and plant, else the recorded command."""
    ms = record.monitor_status
    u = ms.get('controller_u')
    if u is not None and len(u):
        return np.asarray(ms.t, float), np.asarray(u, float)
    return np.asarray(record.steering.t, float), np.asarray(record.steering.u, float)


def plot_trajectory(record: RunRecord, path: str | os.PathLike[str], title: str | None = None,
                    L: float = DEFAULT_L, h_min_m: float | None = None, dpi: int = 120) -> None:
    """Write a PNG: phi-theta trajectory with the forbidden region (left); height with
    h_min, thrust [kN], the applied input u beside the controller's own command, and wind
    [m/s] over time (right); the samples the monitor overrode shaded on every panel."""
    hmin = run_h_min(record, DEFAULT_H_MIN) if h_min_m is None else h_min_m
    fig = Figure(figsize=(12, 6.5), layout='constrained')
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(4, 2, width_ratios=(1.0, 1.2))
    left = fig.add_subplot(grid[:, 0])
    phi_lim = _limits(np.degrees(record.state.phi), -90.0, 90.0)
    low, high = _limits(np.degrees(record.state.theta), 0.0, 90.0)
    # keep the lowest point of the boundary (phi = 0) in view
    theta_lim = (max(0.0, min(low, float(hmin_boundary_deg(np.zeros(1), L, hmin)[0]) - 5.0)),
                 high)
    phi_theta_axes(left, L=L, h_min=hmin, phi_lim_deg=phi_lim, theta_lim_deg=theta_lim)
    plot_phi_theta(left, record, label='trajectory', color='tab:blue')
    left.legend(loc='upper right', fontsize='small')

    axes = [fig.add_subplot(grid[0, 1])]
    axes += [fig.add_subplot(grid[i, 1], sharex=axes[0]) for i in range(1, 4)]
    height, thrust, steer, wind = axes
    height.plot(record.position.t, record.position.z, color='tab:blue')
    height.axhline(hmin, color='tab:red', linewidth=1.0, linestyle='--', label='h_min')
    height.set_ylabel('height [m]')
    height.legend(loc='upper right', fontsize='small')
    thrust.plot(record.thrust.t, np.asarray(record.thrust.T_F) / 1e3, color='tab:green')
    thrust.set_ylabel('thrust [kN]')
    u_applied = record.plant_status.get('u_applied')
    if u_applied is not None and len(u_applied):
        steer.step(record.plant_status.t, u_applied, where='post', color='tab:purple',
                   label='applied')
    t_ctrl, u_ctrl = controller_command(record)
    if len(t_ctrl):
        steer.plot(t_ctrl, u_ctrl, '.', color='tab:orange', markersize=3,
                   label="controller's")
    Ts = sample_time(record) or 0.0
    for i, (a, b) in enumerate(override_spans(record)):
        for ax in axes:
            ax.axvspan(a, b + Ts, color='tab:red', alpha=0.12, linewidth=0,
                       label='monitor overrides' if i == 0 and ax is steer else None)
    if steer.has_data():
        steer.legend(loc='upper right', fontsize='small')
    steer.set_ylabel('u [-]')
    wind.plot(record.wind.t, record.wind.v0, color='tab:gray')
    wind.set_ylabel('v0 [m/s]')
    wind.set_xlabel('t [s]')
    for ax in axes:
        ax.grid(True, alpha=0.3)
    for ax in axes[:-1]:
        ax.tick_params(labelbottom=False)
    if title:
        fig.suptitle(title)
    fig.savefig(os.fspath(path), dpi=dpi)

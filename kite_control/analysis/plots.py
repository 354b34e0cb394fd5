"""The kite-analyze figure: one or more recorded runs overlaid. ROS-free.

Left, the phi-theta trajectory with the region under h_min shaded; right, time series
of theta, phi, psi [deg], height [m] with h_min, thrust [kN], the applied input u (and,
for a single run, the commanded one), wind v0 [m/s] and the solve time [ms].
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from kite_control.analysis.figures import (DEFAULT_H_MIN, DEFAULT_L, controller_command,
                                           hmin_boundary_deg, override_spans, phi_theta_axes,
                                           plot_phi_theta)
from kite_control.bags.info import bag_label
from kite_control.bags.reader import RunRecord, run_h_min, sample_time

#: The time series, four per column (top to bottom) right of the phi-theta axes.
SERIES = ('theta', 'phi', 'psi', 'height', 'thrust', 'input', 'wind', 'solve_time')


def _limits(arrays: Sequence[np.ndarray], low: float, high: float, margin: float = 5.0):
    values = [np.asarray(a, dtype=float) for a in arrays]
    v = np.concatenate(values) if values else np.zeros(0)
    v = v[np.isfinite(v)]
    if not len(v):
        return low, high
    return max(low, float(v.min()) - margin), min(high, float(v.max()) + margin)


def plot_runs(records: Sequence[RunRecord], path: str | os.PathLike[str] | None,
              labels: Sequence[str] | None = None, title: str | None = None,
              L: float = DEFAULT_L, dpi: int = 110) -> dict[str, object]:
    """Write the PNG of one run, or of several overlaid (one colour each), to ``path``
    (None: draw nothing, only build the figure); returns {'path', 'figure', 'axes':
    {series name: Axes}, 'phi_theta': Axes}."""
    if not records:
        raise ValueError('plot_runs needs at least one run')
    labels = list(labels) if labels is not None else [bag_label(r.path) for r in records]
    hmin = run_h_min(records[0], DEFAULT_H_MIN)
    # fixed margins: a constrained layout costs as much as drawing the figure
    fig = Figure(figsize=(16, 8.5))
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(4, 3, width_ratios=(1.15, 1.0, 1.0), left=0.045, right=0.99,
                            bottom=0.065, top=0.93 if title else 0.97, wspace=0.22,
                            hspace=0.12)
    left = fig.add_subplot(grid[:, 0])
    phi_lim = _limits([np.degrees(r.state.phi) for r in records], -90.0, 90.0)
    low, high = _limits([np.degrees(r.state.theta) for r in records], 0.0, 90.0)
    theta_lim = (max(0.0, min(low, float(hmin_boundary_deg(np.zeros(1), L, hmin)[0]) - 5.0)),
                 high)
    phi_theta_axes(left, L=L, h_min=hmin, phi_lim_deg=phi_lim, theta_lim_deg=theta_lim)
    left.set_title('phi-theta trajectory')

    axes = {}
    first = None
    for i, name in enumerate(SERIES):
        row, col = i % 4, 1 + i // 4
        ax = fig.add_subplot(grid[row, col], sharex=first)
        first = first or ax
        axes[name] = ax
    colours = [f'C{i % 10}' for i in range(len(records))]
    single = len(records) == 1
    for record, label, colour in zip(records, labels, colours):
        plot_phi_theta(left, record, label=label, color=colour)
        st = record.state
        axes['theta'].plot(st.t, np.degrees(st.theta), color=colour, label=label)
        axes['phi'].plot(st.t, np.degrees(st.phi), color=colour, label=label)
        axes['psi'].plot(st.t, np.degrees(st.psi), color=colour, label=label)
        axes['height'].plot(record.position.t, record.position.z, color=colour, label=label)
        axes['thrust'].plot(record.thrust.t, np.asarray(record.thrust.T_F) / 1e3,
                            color=colour, label=label)
        u_applied = record.plant_status.get('u_applied')
        if u_applied is not None and len(u_applied):
            axes['input'].step(record.plant_status.t, u_applied, where='post', color=colour,
                               label='applied' if single else label)
        t_ctrl, u_ctrl = controller_command(record)
        if single and len(t_ctrl):
            axes['input'].plot(t_ctrl, u_ctrl, '.', color='tab:orange', markersize=3,
                               label="controller's")
        if single:
            Ts = sample_time(record) or 0.0
            for i, (a, b) in enumerate(override_spans(record)):
                for name, ax in axes.items():
                    ax.axvspan(a, b + Ts, color='tab:red', alpha=0.12, linewidth=0,
                               label='monitor overrides' if i == 0 and name == 'input'
                               else None)
        axes['wind'].plot(record.wind.t, record.wind.v0, color=colour, label=label)
        solve = record.controller_status.get('solve_time_s')
        if solve is not None and len(solve):
            axes['solve_time'].plot(record.controller_status.t,
                                    np.asarray(solve, dtype=float) * 1e3, '.-', color=colour,
                                    markersize=3, linewidth=0.6, label=label)
    axes['height'].axhline(hmin, color='tab:red', linewidth=1.0, linestyle='--', label='h_min')
    units = {'theta': 'theta [deg]', 'phi': 'phi [deg]', 'psi': 'psi [deg]',
             'height': 'height [m]', 'thrust': 'thrust [kN]', 'input': 'u [-]',
             'wind': 'v0 [m/s]', 'solve_time': 'solve time [ms]'}
    for name, ax in axes.items():
        ax.set_ylabel(units[name])
        ax.grid(True, alpha=0.3)
        if SERIES.index(name) % 4 == 3:
            ax.set_xlabel('t [s]')
        else:
            ax.tick_params(labelbottom=False)
    left.legend(loc='upper right', fontsize='small')
    axes['height'].legend(loc='best', fontsize='small')
    if single and axes['input'].has_data():
        axes['input'].legend(loc='best', fontsize='small')
    if title:
        fig.suptitle(title)
    if path is not None:
        fig.savefig(os.fspath(path), dpi=dpi)
    return {'path': None if path is None else os.fspath(path), 'figure': fig, 'axes': axes,
            'phi_theta': left}

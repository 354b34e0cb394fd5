"""Per-run figures and plots from a RunRecord (hand-computed numbers)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

from kite_control.analysis.figures import (hmin_boundary_deg, phi_theta_axes, plot_trajectory,
                                           summarize)
from kite_control.bags.reader import (PositionSeries, RunRecord, StateSeries, StatusSeries,
                                      SteeringSeries, ThrustSeries, WindSeries, read_run)

KEYS = {'avg_thrust_kN', 'min_height_m', 'time_below_hmin_s', 'infeasible_steps',
        'failed_steps', 'command_timeouts', 'solve_time_s', 'steps', 'duration_s',
        'deadline_misses', 'latency_s'}


def synthetic_record() -> RunRecord:
    """5 steps, Ts = 0.3 s, h_min = 100 m, figures below computed by hand."""
    t = 0.3 * np.arange(5)
    return RunRecord(
        path=Path('synthetic'),
        thrust=ThrustSeries(t, np.array([200e3, 250e3, 300e3, 250e3, 260e3])),
        position=PositionSeries(t, np.zeros(5), np.zeros(5),
                                np.array([150.0, 99.0, 120.0, 90.0, 99.995])),
        plant_status=StatusSeries(t, values={
            'Ts_s': np.full(5, 0.3), 'h_min_m': np.full(5, 100.0),
            'timeouts': np.array([0, 0, 1, 3, 3]),
            'deadline_misses': np.array([0, 1, 1, 1, 2]),
            'command_latency_s': np.array([np.nan, 0.1, 0.2, 0.4, 0.3])}),
        controller_status=StatusSeries(t, values={
            'success': np.array([True, False, False, True, True]),
            'infeasible': np.array([False, True, False, False, False]),
            'solve_time_s': np.array([0.1, 0.2, 0.3, 0.4, 1.0])}),
    )


def test_summarize_gives_the_hand_computed_figures():
    s = summarize(synthetic_record())
    assert set(s) == KEYS
    assert s['avg_thrust_kN'] == pytest.approx(252.0)        # 1260 kN / 5
    assert s['min_height_m'] == 90.0
    assert s['time_below_hmin_s'] == pytest.approx(0.6)      # 99 and 90 m; 99.995 m is
    #                                                          within the 1 cm tolerance
    assert s['infeasible_steps'] == 1
    assert s['failed_steps'] == 1                            # step 2: not success, feasible
    assert s['command_timeouts'] == 3
    assert s['solve_time_s'] == pytest.approx(
        {'median': 0.3, 'p95': 0.88, 'max': 1.0, 'steps': 5})  # 0.4 + 0.8 * (1.0 - 0.4)
    assert s['steps'] == 5
    assert s['deadline_misses'] == 2
    assert s['latency_s'] == pytest.approx({'median': 0.25, 'p95': 0.385, 'max': 0.4})
    assert s['duration_s'] == pytest.approx(1.5)
    json.dumps(s)  # plain Python numbers


def test_summarize_of_an_empty_run_has_no_figures_and_zero_counts():
    s = summarize(RunRecord(path=Path('empty')))
    assert set(s) == KEYS
    assert s['avg_thrust_kN'] is None and s['min_height_m'] is None
    assert s['time_below_hmin_s'] is None and s['duration_s'] is None
    assert (s['infeasible_steps'], s['failed_steps'], s['command_timeouts'], s['steps']) == (
        0, 0, 0, 0)
    assert s['solve_time_s'] == {'median': None, 'p95': None, 'max': None, 'steps': 0}


def test_summarize_from_a_recorded_bag(tmp_path):
    from test_recording import write_run
    write_run(tmp_path / 'run', steps=15)  # see test_recording.run_messages
    s = summarize(read_run(tmp_path / 'run'))
    k = np.arange(15)
    z = 400 * np.sin(0.5 + 0.01 * k) * np.cos(0.3 * np.sin(0.2 * k))
    assert s['avg_thrust_kN'] == pytest.approx(7.0)          # mean of 1000 k N, k = 0..14
    assert s['min_height_m'] == pytest.approx(z.min())
    assert s['time_below_hmin_s'] == 0.0                     # z > 190 m throughout
    assert s['infeasible_steps'] == 3 and s['failed_steps'] == 0  # k = 0, 7, 14
    assert s['command_timeouts'] == 1                        # k // 10
    assert s['solve_time_s']['median'] == pytest.approx(0.08)
    assert s['solve_time_s']['max'] == pytest.approx(0.15)
    assert s['steps'] == 15 and s['duration_s'] == pytest.approx(4.5)


def test_hmin_boundary_is_arcsin_of_hmin_over_L_cos_phi():
    theta = hmin_boundary_deg(np.array([0.0, 60.0, -60.0, 80.0]), L=400.0, h_min=100.0)
    assert theta[0] == pytest.approx(math.degrees(math.asin(0.25)))  # 14.48 deg
    assert theta[1] == pytest.approx(30.0) and theta[2] == pytest.approx(30.0)
    assert theta[3] == 90.0                                  # L cos(80 deg) = 69 m < h_min


def test_phi_theta_axes_shade_the_forbidden_region():
    fig = Figure()
    ax = phi_theta_axes(fig.add_subplot(), L=400.0, h_min=100.0)
    (boundary,) = ax.get_lines()
    phi, theta = boundary.get_data()
    assert ax.get_xlim() == (-90.0, 90.0) and ax.get_ylim() == (0.0, 90.0)
    assert theta[np.argmin(abs(phi))] == pytest.approx(14.4775, abs=1e-3)
    assert len(ax.collections) == 1  # the shaded region


def test_plot_trajectory_writes_a_png(tmp_path):
    t = 0.3 * np.arange(100)
    theta, phi = np.radians(40 + 15 * np.sin(0.2 * t)), np.radians(40 * np.sin(0.1 * t))
    record = RunRecord(
        path=Path('synthetic'),
        state=StateSeries(t, theta, phi, np.zeros(100)),
        position=PositionSeries(t, np.zeros(100), np.zeros(100),
                                400 * np.sin(theta) * np.cos(phi)),
        wind=WindSeries(t, 10 + 5 * np.sin(0.2 * np.pi * t)),
        thrust=ThrustSeries(t, np.full(100, 250e3)),
        steering=SteeringSeries(t, np.sin(t)),
        plant_status=StatusSeries(t, values={'u_applied': np.sin(t),
                                             'h_min_m': np.full(100, 100.0),
                                             'Ts_s': np.full(100, 0.3)}))
    out = tmp_path / 'run.png'
    plot_trajectory(record, out, title='synthetic figure eight')
    data = out.read_bytes()
    assert data[:8] == b'\x89PNG\r\n\x1a\n'
    width, height = int.from_bytes(data[16:20], 'big'), int.from_bytes(data[20:24], 'big')
    assert (width, height) == (1440, 780)  # 12 x 6.5 in at 120 dpi
    plot_trajectory(RunRecord(path=Path('empty')), tmp_path / 'empty.png')  # no data: no error
    assert (tmp_path / 'empty.png').stat().st_size > 0


def test_the_monitors_overrides_are_spans_and_its_command_is_the_controllers():
    """trajectory.png shades the samples the monitor overrode and shows the controller's
    own command beside the applied one (the monitor's status carries both)."""
    from kite_control.analysis.figures import controller_command, override_spans
    t = 0.3 * np.arange(10)
    override = np.array([0, 0, 1, 1, 1, 0, 0, 1, 0, 0], dtype=bool)
    controller_u = np.linspace(-5.0, 5.0, 10)
    record = RunRecord(path=Path('synthetic'), monitor_status=StatusSeries(
        t, values={'override': override, 'controller_u': controller_u,
                   'u': np.where(override, 10.0, controller_u)}))
    assert override_spans(record) == [pytest.approx((0.6, 1.2)), pytest.approx((2.1, 2.1))]
    t_c, u_c = controller_command(record)
    assert np.array_equal(u_c, controller_u) and np.array_equal(t_c, t)
    assert override_spans(RunRecord(path=Path('none'))) == []

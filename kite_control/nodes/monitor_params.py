"""The height-safety monitor node's ROS parameters: one declaration per
:class:`~kite_control.safety.monitor.MonitorSettings` field, with its range and meaning,
and the ones a ``ros2 param set`` may change while it runs."""

from __future__ import annotations

from kite_control.safety.monitor import LOOKAHEAD_INPUTS, MAX_LOOKAHEAD, MonitorSettings
from kite_plant.params import PARAMETER_RANGES, TS_RANGE
from kite_plant.ros.runner import declare_choice, declare_float, declare_floats, declare_int

#: The monitor's thresholds a ``ros2 param set`` changes while it runs (the rest of its
#: settings shape its compiled prediction, or are the design's: read-only).
RUNTIME_PARAMETERS = ('warn_margin_m', 'safe_band_m', 'hold_samples', 'stale_command_s',
                      'stale_state_s', 'wind_margin_mps', 'wind_rate_horizon_s')


def declare_monitor_settings(node, clock_mode: str) -> MonitorSettings:
    """Declare the monitor's settings as parameters of ``node`` and build them (the
    defaults: :class:`MonitorSettings`; ``clock_mode`` 'realtime' or 'lockstep')."""
    d = MonitorSettings()   # the defaults (kite_plant.params for h_min, Ts, the box)
    Ts = declare_float(node, 'Ts', d.Ts, *TS_RANGE, 'sample time [s]')
    settings = MonitorSettings(
        h_min=declare_float(node, 'h_min', d.h_min, *PARAMETER_RANGES['h_min'][:2],
                            'minimum height [m]'),
        warn_margin_m=declare_float(node, 'warn_margin_m', d.warn_margin_m, 0.0, 1000.0,
                                    'WARN below h_min + this [m]', runtime=True),
        prediction_s=declare_float(node, 'prediction_s', d.prediction_s, 0.0, 60.0,
                                   'recovery flight in the worst-case prediction [s]'),
        E0_range=tuple(declare_floats(node, 'E0_range', d.E0_range, 'E0 [low, high]', 2)),
        c_tilde_range=tuple(declare_floats(node, 'c_tilde_range', d.c_tilde_range,
                                           'c_tilde [low, high]', 2)),
        v0_range=tuple(declare_floats(node, 'v0_range', d.v0_range, 'v0 [low, high] [m/s]',
                                      2)),
        Ts=Ts,
        stale_command_s=declare_float(node, 'stale_command_s', 2 * Ts, 0.001, 3600.0,
                                      'real-time: a command older than this is stale [s]',
                                      runtime=True),
        stale_state_s=declare_float(node, 'stale_state_s', 2 * Ts, 0.001, 3600.0,
                                    'a state older than this is stale [s]', runtime=True),
        safe_band_m=declare_float(node, 'safe_band_m', d.safe_band_m, 0.0, 1000.0,
                                  'hand back above h_min + this [m]', runtime=True),
        hold_samples=declare_int(node, 'hold_samples', d.hold_samples, 0, 1000,
                                 'healthy samples before handing back', runtime=True),
        k_psi=declare_float(node, 'k_psi', d.k_psi, 0.001, 1000.0, 'recovery gain [1/rad]'),
        k_phi=declare_float(node, 'k_phi', d.k_phi, 0.0, 100.0, 'recovery phi gain [-]'),
        u_max=declare_float(node, 'u_max', d.u_max, 0.001, 100.0, 'input bound [-]'),
        L=declare_float(node, 'L', d.L, *PARAMETER_RANGES['L'][:2], 'tether length [m]'),
        lookahead_samples=declare_int(node, 'lookahead_samples', d.lookahead_samples, 0,
                                      MAX_LOOKAHEAD, 'samples after the command\'s own '
                                      'before the recovery law in the prediction'),
        lookahead_input=declare_choice(node, 'lookahead_input', d.lookahead_input,
                                       LOOKAHEAD_INPUTS, 'what flies those samples'),
        wind_margin_mps=declare_float(node, 'wind_margin_mps', d.wind_margin_mps, 0.0,
                                      60.0, 'the measured wind widens v0_range by this '
                                      '[m/s] ...', runtime=True),
        wind_rate_horizon_s=declare_float(node, 'wind_rate_horizon_s',
                                          d.wind_rate_horizon_s, 0.0, 60.0,
                                          '... plus its rate of change times this [s]',
                                          runtime=True),
        realtime=clock_mode == 'realtime',
        reaction_s=declare_float(node, 'reaction_s', d.reaction_s, 0.0, Ts,
                                 'real-time: the monitor\'s own reaction time in its '
                                 'prediction [s]'))
    return settings

"""Nodes refuse bad parameters at start with one line naming parameter, value and range."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize('module,param,expected', [
    ('kite_plant.ros.plant_node', 'E0:=50.0', 'E0 out of range Min: 0.5, Max: 30.0, value: 50.0'),
    ('kite_plant.ros.plant_node', 'Ts:=5',
     "'Ts' to '5' of type 'INTEGER', expecting type 'DOUBLE'"),
    ('kite_plant.ros.plant_node', 'clock_mode:=fast', "clock_mode = 'fast' is invalid"),
    ('kite_plant.ros.plant_node', 'x0_deg:=[1.0,2.0]', 'x0_deg = [1.0, 2.0] is invalid'),
    ('kite_control.nodes.nmpc_node', 'design:=nope', "design = 'nope' is invalid: allowed one of"),
    ('kite_control.nodes.monitor_node', 'E0_range:=[7.0,3.0]', 'E0_range'),
    ('kite_control.nodes.monitor_node', 'h_min:=-5.0', 'h_min out of range'),
])
def test_bad_parameter_stops_the_node_with_one_line(module, param, expected):
    proc = subprocess.run([sys.executable, '-m', module, '--ros-args', '-p', param],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(errors) == 1 and expected in errors[0], proc.stderr
    assert 'Traceback' not in proc.stderr


def test_a_set_at_run_time_of_a_start_up_parameter_is_refused_with_a_reason():
    """``ros2 param set /kite_plant E0 6.0`` must not answer success and change nothing."""
    import rclpy
    from rclpy.parameter import Parameter

    from kite_plant.ros.plant_node import PlantNode
    rclpy.init()
    try:
        node = PlantNode()
        (result,) = node.set_parameters([Parameter('E0', value=6.0)])
        assert result.successful is False and 'read-only' in result.reason
        assert node.get_parameter('E0').value == 5.0 and node.params.E0 == 5.0
        node.destroy_node()
    finally:
        rclpy.shutdown()


def test_the_monitor_takes_its_run_time_thresholds_and_refuses_the_rest():
    """The monitor's thresholds change at run time through the parameter service (the
    next decision uses them, the change is counted and logged); its box and prediction
    settings are read-only; a value out of range is refused with the range."""
    import math

    import rclpy
    from rclpy.parameter import Parameter

    from kite_control.nodes.monitor_node import MonitorNode
    from kite_control.nodes.monitor_params import RUNTIME_PARAMETERS
    rclpy.init()
    try:
        node = MonitorNode()
        assert {'warn_margin_m', 'safe_band_m', 'hold_samples'} <= set(RUNTIME_PARAMETERS)
        m = node.monitor
        m.state(0.0, [math.asin(105.0 / 400.0), 0.0, 0.0])    # 105 m, heading up
        assert m.decide(0.0, True).level == 'WARN'             # within 10 m of h_min
        (ok,) = node.set_parameters([Parameter('warn_margin_m', value=2.0)])
        assert ok.successful
        assert node.monitor is m and m.settings.warn_margin_m == 2.0
        m.state(0.3, [math.asin(105.0 / 400.0), 0.0, 0.0])
        assert m.decide(0.0, True).level == 'OK'
        assert [text for _, text in node.parameter_changes] == ['warn_margin_m: 10.0 -> 2.0']
        (ro,) = node.set_parameters([Parameter('E0_range', value=[4.0, 6.0])])
        assert ro.successful is False and 'read-only' in ro.reason
        assert m.settings.E0_range == (3.0, 7.0)
        (bad,) = node.set_parameters([Parameter('hold_samples', value=5000)])
        assert bad.successful is False and m.settings.hold_samples == 3
        node.destroy_node()
    finally:
        rclpy.shutdown()

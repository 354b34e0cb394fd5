"""Nodes refuse bad parameters at start with one line naming parameter, value and range."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize('module,param,expected', [
    ('kite_plant.ros.plant_node', 'E0:=50.0', 'E0 out of range Min: 0.5, Max: 30.0, value: 50.0'),
    ('kite_plant.ros.plant_node', 'Ts:=5', "'Ts' to '5' of type 'INTEGER', expecting type 'DOUBLE'"),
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

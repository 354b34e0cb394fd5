"""Plant, NMPC (nominal and multi-stage) and recorder nodes in one process over real DDS
topics (lock-step).

The recording must decode, hold every sample, and agree with the same closed loop
run on the ROS-free cores to 1e-6.
"""

import os

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from kite_control.analysis.figures import summarize
from kite_control.bags.reader import read_run
from kite_control.design.factory import build_controller
from kite_control.design.settings import load_controller_settings
from kite_control.nodes.nmpc_node import NMPCNode
from kite_control.nodes.recorder_node import RecorderNode
from kite_plant.ros.plant_node import PlantNode
from kite_plant.simulator import PlantSimulator
from kite_plant.wind import SinusoidWind

#: Samples per design (the multi-stage one's IPOPT steps cost ten times as much).
STEPS = {'standard_1': 20, 'multistage_1': 10}


def run_in_process(bag, domain_id: int, design: str = 'standard_1'):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    executor = SingleThreadedExecutor(context=ctx)
    nodes = []
    try:
        recorder = RecorderNode(context=ctx, parameter_overrides=[
            Parameter('output', value=str(bag)), Parameter('use_sim_time', value=True)])
        controller = NMPCNode(context=ctx, parameter_overrides=[
            Parameter('design', value=design), Parameter('command_subscribers', value=2),
            Parameter('status_subscribers', value=1)])
        plant = PlantNode(context=ctx, parameter_overrides=[
            Parameter('duration', value=STEPS[design] * 0.3),
            Parameter('state_subscribers', value=2),
            Parameter('startup_timeout', value=300.0), Parameter('command_timeout', value=300.0),
            Parameter('record_subscribers', value=1)])
        nodes = [recorder, controller, plant]
        for n in nodes:
            executor.add_node(n)
        for _ in range(20000):
            if plant.finished:
                break
            executor.spin_once(timeout_sec=0.05)
        assert plant.finished and plant.exit_code == 0
        # Let the last status reach the recorder.
        for _ in range(20):
            executor.spin_once(timeout_sec=0.01)
        return plant, controller, recorder.close()
    finally:
        executor.shutdown()
        for n in nodes:
            n.destroy_node()
        rclpy.shutdown(context=ctx)


def run_without_ros(design: str = 'standard_1'):
    sim = PlantSimulator(wind=SinusoidWind(10.0, 5.0, 0.1))
    ctrl = build_controller(load_controller_settings(design))
    thrust, height, u = [], [], []
    infeasible = 0
    for _ in range(STEPS[design]):
        height.append(sim.current.height)
        r = ctrl.step(sim.current.y)
        infeasible += r.infeasible
        tr = sim.step(r.u)
        thrust.append(tr.thrust)
        u.append(tr.u)
    return np.array(thrust), np.array(height), np.array(u), infeasible


@pytest.mark.parametrize('design', ['standard_1', 'multistage_1'])
def test_lockstep_loop_over_dds_is_recorded_whole_and_matches_the_core_run(tmp_path, design):
    bag = tmp_path / 'bag'
    domain = 201 + (os.getpid() + len(design)) % 30   # kite-run holds 1..100, others 101..200
    plant, controller, counts = run_in_process(bag, domain_id=domain, design=design)
    steps = STEPS[design]
    assert counts['/kite/state'] == steps
    assert counts['/kite/steering_cmd'] == steps
    assert counts['/kite/thrust'] == steps
    assert counts['/kite/controller/status'] == steps
    assert plant.session.timeouts == 0 and controller.steps == steps

    record = read_run(bag)
    thrust, height, u, infeasible = run_without_ros(design)
    np.testing.assert_allclose(record.thrust.T_F, thrust, rtol=0, atol=1e-3)  # N
    np.testing.assert_allclose(record.thrust.T_F, thrust, rtol=1e-6)
    np.testing.assert_allclose(record.position.z, height, rtol=1e-6)
    np.testing.assert_allclose(record.steering.u, u, rtol=1e-6, atol=1e-9)
    # Stamps: sample k at t = 0.3 k, every command answers its state.
    np.testing.assert_allclose(record.state.t, 0.3 * np.arange(steps), atol=1e-9)
    np.testing.assert_allclose(record.steering.t, record.state.t, atol=1e-9)
    s = summarize(record)
    assert s['avg_thrust_kN'] == pytest.approx(thrust.mean() / 1e3, rel=1e-9)
    assert s['min_height_m'] == pytest.approx(height.min(), rel=1e-9)
    assert s['infeasible_steps'] == infeasible and s['solve_time_s']['steps'] == steps

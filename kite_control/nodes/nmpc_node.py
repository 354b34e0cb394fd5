"""Controller node ``kite_nmpc``: economic or multi-stage NMPC on the kite state.

Subscribes to /kite/state, publishes /kite/steering_cmd (stamped with the state it
answers) and /kite/controller/status (IPOPT status, iterations, solve time, predicted
minimum height). Parameter ``design``: a design name from config/ or a YAML path.

With ``auth_key_file`` set it takes states only with a valid tag of the ``plant`` and
signs its commands and statuses as ``controller``; every state is also judged against
the plant's clock (:class:`kite_plant.guard.StampJudge`). What it refuses is counted in
its status and raises ERROR on /diagnostics, as does a second publisher on /kite/state.

A managed node (:mod:`kite_plant.ros.lifecycle`): it builds and compiles the design's
NLP in ``on_configure`` and answers states only while active. Once active, it subscribes
to the state only when its publishers have ``command_subscribers`` and
``status_subscribers`` subscribers, so a plant that waits for its state subscribers knows
that the controller's answers will reach everyone.
"""

from __future__ import annotations

import math
import os
import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.duration import Duration
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from kite_control.design.factory import build_controller
from kite_control.estimation.adaptive import adapted_branch_values
from kite_control.nodes.heartbeat import Heartbeat
from kite_control.design.settings import load_controller_settings
from kite_plant import topics
from kite_plant.auth import Authenticator
from kite_plant.guard import InputGuard, StampJudge
from kite_plant.ros import messages
from kite_plant.ros.lifecycle import ManagedNode
from kite_plant.ros.qos import CONTROL_QOS, SAMPLE_QOS
from kite_plant.status import status_values
from kite_plant.ros.runner import (GuardDiagnostics, declare_choice, declare_float,
                                   declare_int, declare_string, note_publishers, run_node,
                                   subscriber_nodes, table_publisher, table_subscription)

# A short queue: a stray message must not evict the state the plant waits for, and a
# controller slower than Ts still answers the newest state soon.
STATE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
BACKGROUND_WAIT_S = 5.0   # how long close() waits for a running background solve
#: [s] of wall time a state waits for its estimate (``state_source: estimate``).
ESTIMATE_WAIT_S = 1.0


class NMPCNode(ManagedNode):
    def __init__(self, **node_kwargs) -> None:
        super().__init__('kite_nmpc', **node_kwargs)
        self.background_running = False   # set by close() when it left a solve running
        design = declare_string(self, 'design', 'standard_1',
                                'controller design: name in config/ or YAML path')
        self.command_subscribers = declare_int(
            self, 'command_subscribers', 1, 0, 100,
            'subscribers to wait for on /kite/steering_cmd before listening to the state')
        self.status_subscribers = declare_int(
            self, 'status_subscribers', 0, 0, 100,
            'subscribers to wait for on /kite/controller/status before listening')
        self.clock_mode = declare_choice(
            self, 'clock_mode', 'lockstep', ('lockstep', 'realtime'),
            'realtime: never wait for a background solve (the plant runs on the wall clock)')
        key_file = declare_string(self, 'auth_key_file', '',
                                  "the run's key file ('' = no authentication)")
        self.auth = Authenticator.from_file(key_file) if key_file else None
        self.slowdown = declare_float(
            self, 'compute_slowdown', 1.0, 1.0, 100.0,
            'test and benchmark knob: each step, preparation and background solve takes '
            'this many times its compute time (a sleep after it; 1 = off)')
        self.state_source = declare_choice(
            self, 'state_source', 'measured', ('measured', 'estimate'),
            "estimate: solve from the estimator's state estimate of each sample (waits "
            f"up to {ESTIMATE_WAIT_S:g} s for it, then takes the measured state)")
        self.pending = None       # (msg, measured x, t, wall time) waiting for its estimate
        self.estimated_states = 0
        self.estimate_timeouts = 0
        self.settings = load_controller_settings(design)
        self.adaptation = self.settings.adaptation
        self.estimates: dict[float, dict] = {}   # stamp -> the estimator's values
        self.adapted_steps = 0
        self.controller = None
        self.sub_state = None
        self.sub_estimate = None
        self.wait_timer = None
        self.steps = 0
        self.rejected_states = 0
        self.inactive_states = 0   # states that came while the node was not active
        self.last_t: float | None = None
        self.autostart_if_asked()

    def configure(self) -> None:
        """Build and compile the design's NLP (seconds for a multi-stage design)."""
        self.controller = build_controller(self.settings,
                                           realtime=self.clock_mode == 'realtime')
        if self.slowdown > 1.0 and hasattr(self.controller, 'set_compute_slowdown'):
            self.controller.set_compute_slowdown(self.slowdown)
        tree = self.controller.desc.tree
        self.prior_values = tree.branch_values.copy()
        self._set_box(self.prior_values)
        self.adapt_reason = 'off' if self.adaptation is None else 'no estimate'
        self.pub_cmd = table_publisher(self, topics.STEERING_CMD, SAMPLE_QOS)
        self.pub_status = table_publisher(self, topics.CONTROLLER_STATUS, SAMPLE_QOS)
        self.pub_diag = table_publisher(self, topics.DIAGNOSTICS, SAMPLE_QOS)
        self.guard = InputGuard('kite_nmpc')
        self.heartbeat = Heartbeat(self, self.auth)
        self.judge = StampJudge(self.settings.Ts, lockstep=self.clock_mode == 'lockstep')
        self.diagnostics = GuardDiagnostics(self, self.guard, 'kite_nmpc: state authentication',
                                            self.pub_diag)
        self.create_timer(1.0, self.on_graph)
        if self.state_source == 'estimate':
            # (its resolution is a twentieth of the 1 s wait)
            self.create_timer(ESTIMATE_WAIT_S / 20, self.on_estimate_wait)
        if self.adaptation is not None or self.state_source == 'estimate':
            self.sub_estimate = table_subscription(self, topics.ESTIMATE, self.on_estimate,
                                                   CONTROL_QOS)
        self.get_logger().info(
            f"design {self.settings.name}: N {self.settings.horizon}, "
            f"{self.controller.desc.tree.n_scenarios} scenario(s), "
            f"backend {self.settings.solver.backend}")

    def _set_box(self, values) -> None:
        """The parameter box the plan is robust over (every corner is a scenario), as
        the status reports it (the monitor certifies a plan only over a box that covers
        its own)."""
        lo, hi = values.min(axis=0), values.max(axis=0)
        self.box = {'scenarios': len(values),
                    **{f'{n}_low': float(a) for n, a in zip(('E0', 'c_tilde', 'v0'), lo)},
                    **{f'{n}_high': float(b) for n, b in zip(('E0', 'c_tilde', 'v0'), hi)}}

    def on_estimate(self, msg: DiagnosticArray) -> None:
        if self.auth is not None and not messages.signed_by(
                msg, self.auth, 'estimator', self.sub_estimate.topic_name):
            self.refuse('forged_estimates', 'an estimate without a valid tag of the estimator')
            return
        if msg.status:
            t = messages.stamp_seconds(msg.header.stamp)
            self.estimates[round(t, 6)] = status_values(msg.status[0])
            for old in sorted(self.estimates)[:-20]:
                del self.estimates[old]
            if self.active:
                self._solve_pending()

    def _adapt(self, t: float) -> None:
        """Plan this step over the tree adapted to the newest estimate not after ``t``
        (:func:`kite_control.estimation.adaptive.adapted_branch_values`)."""
        stamps = [s for s in self.estimates if s <= t + 1e-6]
        newest = max(stamps) if stamps else None
        age = (t - newest) / self.settings.Ts if newest is not None else math.inf
        tree = adapted_branch_values(self.prior_values, self.estimates.get(newest), age,
                                     self.adaptation)
        self.controller.set_branch_values(tree.values)
        self.controller.set_height_margin(self.adaptation.height_margin if tree.adapted
                                          else 0.0)
        self._set_box(tree.values)
        self.adapt_reason = tree.reason
        self.adapted_steps += int(tree.adapted)

    def activate(self) -> None:
        """Listen to the state once the outputs are matched (the first activation); a
        later activation takes the next state although it skips the samples missed."""
        if self.sub_state is None and self.wait_timer is None:
            self.wait_timer = self.create_timer(0.01, self.on_wait)
        if self.activations > 1:   # the states it missed while inactive are a gap
            self.judge.resume()

    def on_wait(self) -> None:
        if (subscriber_nodes(self, self.pub_cmd.topic_name) >= self.command_subscribers
                and subscriber_nodes(self, self.pub_status.topic_name)
                >= self.status_subscribers):
            self.wait_timer.cancel()
            self.sub_state = table_subscription(self, topics.STATE, self.on_state, STATE_QOS)
            self.get_logger().info('outputs matched; listening to the state')

    def on_state(self, msg: JointState) -> None:
        if not self.active:
            self.inactive_states += 1
            return
        if self.auth is not None and not messages.signed_by(
                msg, self.auth, 'plant', self.sub_state.topic_name):
            self.refuse('forged_states', 'a state without a valid tag of the plant')
            return
        x, problem = messages.state_or_problem(msg)
        t = messages.stamp_seconds(msg.header.stamp)
        if problem is None:
            problem = self.judge.judge(t, time.monotonic())
        if problem:
            self.rejected_states += 1
            self.get_logger().warning(f"state rejected: {problem}")
            return
        self.last_t = t
        self.heartbeat.working(msg.header.stamp)
        if self.state_source == 'estimate':
            # The estimate of this state comes from the estimator (it hears the same
            # state); the solve waits for it, or for ESTIMATE_WAIT_S, then takes the
            # measured state.
            self.pending = (msg, x, t, time.monotonic())
            self._solve_pending()
            return
        self._solve(msg, x, t)

    def _solve_pending(self, timed_out: bool = False) -> None:
        """Solve the pending state from its estimate, or from the measurement once the
        estimate did not come in time."""
        if self.pending is None:
            return
        msg, x, t, _ = self.pending
        est = self.estimates.get(round(t, 6))
        if est is None and not timed_out:
            return
        self.pending = None
        if est is not None and all(isinstance(est.get(n), float)
                                   for n in ('theta', 'phi', 'psi')):
            x = np.array([est['theta'], est['phi'], est['psi']])
            self.estimated_states += 1
        else:
            self.estimate_timeouts += 1
        self._solve(msg, x, t)

    def deactivate(self) -> None:
        self.pending = None   # (a state waiting for its estimate is left unanswered)

    def on_estimate_wait(self) -> None:
        if self.active and self.pending is not None and \
                time.monotonic() - self.pending[3] > ESTIMATE_WAIT_S:
            self._solve_pending(timed_out=True)

    def _solve(self, msg: JointState, x, t: float) -> None:
        if self.adaptation is not None:
            self._adapt(t)
        t0 = time.monotonic()
        result = self.controller.step(x)
        self._slow_down(t0)
        self.heartbeat.idle()
        level = 'OK' if result.success else ('ERROR' if result.infeasible else 'WARN')
        # The status goes out before the command, so a monitor that acts on the command
        # usually has the plan's certificate (success, predicted height, box) already.
        bg = getattr(self.controller, 'background_stats', None)
        background = {} if bg is None else {
            'background_merged': bg['merged'], 'background_discarded': bg['discarded'],
            'background_late': bg['late'],
            'background_lead': bg['leads'][-1] if bg['leads'] else 0,
            'background_solve_s': bg['solve_s'][-1] if bg['solve_s'] else math.nan}
        self.pub_status.publish(messages.sign_status(messages.status_array(
            msg.header.stamp, 'kite_nmpc', level, result.status, {
                'step': self.steps, 'u': result.u, 'success': result.success,
                'infeasible': result.infeasible, 'fallback': result.fallback,
                'iterations': result.iterations, 'solve_time_s': result.solve_time_s,
                'predicted_min_height_m': result.predicted_min_height_m,
                'predicted_avg_thrust_kN': result.predicted_avg_thrust_kN,
                'rejected_states': self.rejected_states,
                'inactive_states': self.inactive_states,
                'reanchored_states': self.judge.reanchors, **self.guard.values(),
                **self.box, **background, 'adaptation': self.adapt_reason,
                'adapted_steps': self.adapted_steps, 'state_source': self.state_source,
                'height_margin_m': getattr(self.controller, 'height_margin', 0.0),
                'estimated_states': self.estimated_states,
                'estimate_timeouts': self.estimate_timeouts,
            }, hardware_id=self.settings.name), self.auth, 'controller',
            self.pub_status.topic_name))
        self.pub_cmd.publish(messages.sign_joint_state(
            messages.steering_msg(msg.header.stamp, result.u), self.auth, 'controller',
            self.pub_cmd.topic_name))
        self.steps += 1
        prepare = getattr(self.controller, 'prepare', None)
        if prepare is not None:
            t0 = time.monotonic()
            prepare()
            self._slow_down(t0)

    def _slow_down(self, t0: float) -> None:
        """The slow-computer emulation: sleep ``compute_slowdown - 1`` times the compute
        time since ``t0`` (a lock-step wait for the background solve is not compute)."""
        if self.slowdown > 1.0:
            work = time.monotonic() - t0 - float(getattr(self.controller, 'last_wait_s', 0.0))
            time.sleep((self.slowdown - 1.0) * max(work, 0.0))

    # --- hostile participants -------------------------------------------------------
    def refuse(self, reason: str, what: str) -> None:
        self.diagnostics.refuse(reason, what, self.last_t or 0.0)

    def on_graph(self) -> None:
        """Note who publishes the state; report a second publisher on /diagnostics."""
        if self.sub_state is not None:
            note_publishers(self, self.guard, [self.sub_state.topic_name] + (
                [self.sub_estimate.topic_name] if self.sub_estimate is not None else []))
        self.diagnostics.publish(self.last_t or 0.0, force=True)

    def close(self) -> None:
        if self.controller is None:   # (never configured)
            return
        self.heartbeat.close()
        close = getattr(self.controller, 'close', None)
        if close is not None and close(timeout=BACKGROUND_WAIT_S) is False:
            # kite-run stops a node with SIGINT and waits 10 s before SIGTERM / SIGKILL;
            # a background IPOPT solve with its retries can outlast that. The process
            # then ends without waiting for it (main exits without finalisation, so
            # nothing is torn down under the solver's thread).
            self.background_running = True
            self.get_logger().warn(
                f"a background IPOPT solve is still running after {BACKGROUND_WAIT_S:g} s; "
                "exiting without it")
        if self.context.ok():
            for pub in (self.pub_cmd, self.pub_status):
                pub.wait_for_all_acked(Duration(seconds=2.0))
            self.get_logger().info(f"{self.steps} steps, {self.rejected_states} states rejected")
        else:
            print(f"[kite_nmpc] {self.steps} steps, {self.rejected_states} states rejected",
                  file=sys.stderr, flush=True)


def main(args: list[str] | None = None) -> None:
    nodes: list[NMPCNode] = []

    def make() -> NMPCNode:
        nodes.append(NMPCNode())
        return nodes[-1]

    code = run_node(make, 'kite_nmpc', args)
    if nodes and nodes[0].background_running:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == '__main__':
    main()

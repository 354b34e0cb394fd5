"""Estimator node ``kite_estimator``: the kite's state, E0, c_tilde and the wind at the boat
from the measured state and the applied inputs (an EKF, :mod:`kite_control.estimation`).

Subscribes to kite/state and kite/plant/status (the input the plant applied over each
sample; with ``auth_key_file`` both only with the plant's tag, the others refused and
counted as ``forged_states`` / ``forged_statuses``, which raises ERROR on /diagnostics
as in the other nodes, as does a second publisher on either input); publishes
kite/estimate (diagnostic_msgs/DiagnosticArray, stamped with the state it folds in):
``theta``, ``phi``, ``psi`` [rad], ``E0``, ``c_tilde``, ``v0`` [m/s], their standard
deviations (``*_std``), the covariance's upper triangle (``covariance``, 21 numbers,
row by row over [theta, phi, psi, E0, c_tilde, v0]), the NIS of the sample and its mean
over the test window, and ``consistent`` / ``confident``, signed as the ``estimator``
(the controller takes its state and its adapted tree from it). Level OK when confident,
WARN while it converges, ERROR when inconsistent.

It is passive: the lock-step plant does not wait for it. A managed node
(:mod:`kite_plant.ros.lifecycle`): it builds the filter in ``on_configure`` and
estimates only while active.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState

from kite_control.estimation.ekf import EKFSettings
from kite_control.estimation.online import (LOOP_E0_RATE, LOOP_Q_PARAM, OnlineEstimator,
                                            OnlineSettings)
from kite_plant import topics
from kite_plant.auth import Authenticator
from kite_plant.guard import InputGuard
from kite_plant.params import TS_DEFAULT, TS_RANGE
from kite_plant.ros import messages
from kite_plant.ros.lifecycle import ManagedNode
from kite_plant.ros.qos import CONTROL_QOS, SAMPLE_QOS
from kite_plant.ros.runner import (GuardDiagnostics, declare_float, declare_floats,
                                   declare_int, declare_string, note_publishers, run_node,
                                   table_publisher, table_subscription)
from kite_plant.status import status_values

NAMES = ('theta', 'phi', 'psi', 'E0', 'c_tilde', 'v0')


class EstimatorNode(ManagedNode):
    def __init__(self, **node_kwargs) -> None:
        super().__init__('kite_estimator', **node_kwargs)
        d = EKFSettings()
        prior = declare_floats(self, 'prior', [d.E0, d.c_tilde, d.v0],
                               'prior E0, c_tilde, v0 [m/s]', length=3)
        self.ekf_settings = EKFSettings(
            Ts=declare_float(self, 'Ts', TS_DEFAULT, *TS_RANGE, 'sample time [s]'),
            E0=prior[0], c_tilde=prior[1], v0=prior[2],
            prior_std=tuple(declare_floats(self, 'prior_std', d.prior_std,
                                           'prior standard deviations', length=3)),
            q_param=tuple(declare_floats(self, 'q_param', LOOP_Q_PARAM,
                                         'parameter random walk per sample', length=3)),
            E0_rate_std=declare_float(self, 'E0_rate_std', LOOP_E0_RATE[0], 0.0, 1.0,
                                      "prior std of E0's drift rate [1/s] (0: no drift)"),
            q_E0_rate=declare_float(self, 'q_E0_rate', LOOP_E0_RATE[1], 0.0, 1.0,
                                    "random walk of E0's drift rate per sample [1/s]"),
            r_state=tuple(math.radians(v) for v in declare_floats(
                self, 'r_state_deg', [math.degrees(v) for v in d.r_state],
                'measurement noise standard deviation [deg]', length=3)))
        o = OnlineSettings()
        self.online_settings = OnlineSettings(
            window=declare_int(self, 'window', o.window, 1, 10000, 'samples of the NIS test'),
            confident_std=tuple(declare_floats(self, 'confident_std', o.confident_std,
                                               'largest std of E0, c_tilde, v0 when '
                                               'confident', length=3)))
        key_file = declare_string(self, 'auth_key_file', '',
                                  "the run's key file ('' = no authentication)")
        self.auth = Authenticator.from_file(key_file) if key_file else None
        self.estimator: OnlineEstimator | None = None
        self.published = 0
        self.guard = InputGuard('kite_estimator')
        self.last_t = 0.0   # [s] the stamp of the last estimate
        self.diagnostics = GuardDiagnostics(
            self, self.guard, 'kite_estimator: input authentication',
            table_publisher(self, topics.DIAGNOSTICS, SAMPLE_QOS))
        self.sub_state = self.sub_status = None
        self.step_s: list[float] = []
        self.create_timer(1.0, self.on_graph)
        self.autostart_if_asked()

    @property
    def forged_states(self) -> int:
        return self.guard.count('forged_states')

    @property
    def forged_statuses(self) -> int:
        return self.guard.count('forged_statuses')

    def configure(self) -> None:
        self.estimator = OnlineEstimator(self.ekf_settings, self.online_settings)
        self.pub = table_publisher(self, topics.ESTIMATE, SAMPLE_QOS)
        self.sub_state = table_subscription(self, topics.STATE, self.on_state, CONTROL_QOS)
        self.sub_status = table_subscription(self, topics.PLANT_STATUS, self.on_status,
                                             CONTROL_QOS)

    def on_status(self, msg: DiagnosticArray) -> None:
        if not self.active or not msg.status:
            return
        if self.auth is not None and not messages.signed_by(
                msg, self.auth, 'plant', self.sub_status.topic_name):
            self.refuse('forged_statuses', 'a plant status without the plant\'s tag')
            return
        values = status_values(msg.status[0])
        u = values.get('u_applied')
        if isinstance(u, (int, float)):
            self._feed(self.estimator.applied, messages.stamp_seconds(msg.header.stamp),
                       float(u))

    def on_state(self, msg: JointState) -> None:
        if not self.active:
            return
        if self.auth is not None and not messages.signed_by(
                msg, self.auth, 'plant', self.sub_state.topic_name):
            self.refuse('forged_states', 'a state without the plant\'s tag')
            return
        x, problem = messages.state_or_problem(msg)
        if problem:
            return
        self._feed(self.estimator.measured, messages.stamp_seconds(msg.header.stamp), x)

    # --- hostile participants -------------------------------------------------------
    def refuse(self, reason: str, what: str) -> None:
        self.diagnostics.refuse(reason, what, self.last_t)

    def on_graph(self) -> None:
        """Note who publishes the estimator's inputs; report a second one on /diagnostics."""
        if self.sub_state is not None:
            note_publishers(self, self.guard, [self.sub_state.topic_name,
                                               self.sub_status.topic_name])
        self.diagnostics.publish(self.last_t)

    def _feed(self, take, *args) -> None:
        """Give the estimator a state or an input; publish what it estimated."""
        t0 = time.perf_counter()
        estimates = take(*args)
        if estimates:
            self.step_s.append((time.perf_counter() - t0) / len(estimates))
        for t, est in estimates:
            self.last_t = max(self.last_t, t)
            judged = self.estimator.judgement()
            z = np.concatenate([est.x, est.p])
            std = np.sqrt(np.clip(np.diag(est.P), 0.0, None))
            upper = est.P[np.triu_indices(6)]
            level = ('OK' if judged.confident else
                     'WARN' if judged.consistent or judged.samples < 2 else 'ERROR')
            values = {**{n: float(v) for n, v in zip(NAMES, z)},
                      **{f'{n}_std': float(s) for n, s in zip(NAMES, std)},
                      'E0_rate': est.E0_rate, 'E0_rate_std': est.E0_rate_std,
                      'nis': est.nis, 'nis_mean': judged.nis_mean,
                      'nis_limit': judged.nis_limit, 'samples': judged.samples,
                      'consistent': judged.consistent, 'confident': judged.confident,
                      'forged_states': self.forged_states,
                      'forged_statuses': self.forged_statuses,
                      'step_s': self.step_s[-1],
                      'covariance': ' '.join(f'{v:.9g}' for v in upper)}
            self.pub.publish(messages.sign_status(messages.status_array(
                messages.time_msg(t), 'kite_estimator', level,
                'confident' if judged.confident else ('converging' if judged.consistent
                                                      else 'inconsistent'), values),
                self.auth, 'estimator', self.pub.topic_name))
            self.published += 1

    def close(self) -> None:
        if self.estimator is not None:
            med = float(np.median(self.step_s)) * 1e3 if self.step_s else math.nan
            self.get_logger().info(f'{self.published} estimates ({med:.2f} ms median per '
                                   f'sample), {self.estimator.dropped} restarts, '
                                   f'{self.forged_states} forged states and '
                                   f'{self.forged_statuses} forged plant statuses refused')


def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(EstimatorNode, 'kite_estimator', args))


if __name__ == '__main__':
    main()

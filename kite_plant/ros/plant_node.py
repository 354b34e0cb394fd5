"""Plant simulator node ``kite_plant``: the true kite integrated with CVODES.

Publishes per sample /clock (lock-step), /kite/state, /kite/position, /kite/wind and,
once the sample's input is applied, /kite/thrust and /kite/plant/status; subscribes to
/kite/steering_cmd. See :mod:`kite_plant.topics` and the README for the topic table.

Clock modes (parameter ``clock_mode``):
- ``lockstep``: the plant is the clock; it publishes /clock and the state at t_k, waits
  for the command stamped t_k (or ``command_timeout`` s of wall time, ``startup_timeout``
  for the first sample: then the last command is applied and counted), then integrates
  to t_k+1. Deterministic.
- ``realtime``: samples follow the wall clock every Ts; the latest command is applied
  from its arrival; the delay from state to command is measured. The wall clock starts
  with the first answer (the controller's cold start, like a kite held until its
  controller is ready; at most ``startup_timeout``): sample 0 then runs Ts from that
  answer, and its latency (the cold start, logged) is left out of the latencies.

A kite at or under the water (h <= 0) ends the run: its state is published with a last
plant status ``crashed`` (ERROR).

Hostile participants: with ``auth_key_file`` set, every state is signed as ``plant``
and a command is applied only with a valid tag of ``command_signer`` (the monitor when
it gates); anything else is refused, counted (``forged_commands``) and raises ERROR on
/diagnostics, as does a second publisher on /kite/steering_cmd. After
``recovery_after`` samples in a row without a command the plant flies its own recovery
law (:mod:`kite_plant.recovery`) until a command answers again.

A managed node (:mod:`kite_plant.ros.lifecycle`): it creates its topics in
``on_configure`` and flies once active; deactivated, it finishes the current sample and
holds the simulation until activated again (then it publishes the next sample).
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from diagnostic_msgs.msg import DiagnosticArray

from kite_plant.ros import messages

from kite_plant import topics
from kite_plant.auth import ROLES, Authenticator
from kite_plant.guard import InputGuard
from kite_plant.heartbeat import AnswerWait
from kite_plant.params import PARAMETER_RANGES, TS_DEFAULT, TS_RANGE, KiteParameters
from kite_plant.recovery import RecoveryLaw
from kite_plant.ros.lifecycle import ManagedNode
from kite_plant.ros.qos import CONTROL_QOS, SAMPLE_QOS
from kite_plant.ros.runner import (GuardDiagnostics, declare_choice, declare_float,
                                   declare_floats, declare_int, declare_string, note_publishers,
                                   run_node, subscriber_nodes, table_publisher,
                                   table_subscription)
from kite_plant.session import AppliedSample, PlantSession
from kite_plant.simulator import DEFAULT_X_INIT_DEG, Drift, PlantSimulator
from kite_plant.wind import wind_from_settings

# [s] of wall time between the start-up and lock-step timeout checks: the samples
# themselves are driven by the commands (lock-step) or the Ts timer (real time). At 5 ms
# a lock-step plant waiting for a multi-stage solve took about 20 % of a core.
#: [s] of wall time between the plant's checks for a start, a timeout or a stale command,
#: by clock mode (lock-step waits for commands; its timeouts are seconds long).
POLL_S = {'lockstep': 0.2, 'realtime': 0.05}


class PlantNode(ManagedNode):
    def __init__(self, **node_kwargs) -> None:
        super().__init__('kite_plant', **node_kwargs)
        self.exit_code = 0
        self.finished = False
        d = KiteParameters()
        self.mode = declare_choice(self, 'clock_mode', 'lockstep', ('lockstep', 'realtime'),
                                   'lock-step with the controller or wall-clock real time')
        Ts = declare_float(self, 'Ts', TS_DEFAULT, *TS_RANGE, 'sample time [s]')
        duration = declare_float(self, 'duration', 150.0, 0.0, 1e6, 'run length [s]')
        values = {}
        for name, desc in (('E0', 'true glide ratio [-]'), ('c_tilde', 'true steering loss [-]'),
                           ('L', 'tether length [m]'), ('A', 'kite area [m^2]'),
                           ('h_min', 'minimum height [m]'), ('rho', 'air density [kg/m^3]'),
                           ('beta', 'wind-to-ship angle [rad]'), ('u_max', 'input bound [-]')):
            low, high, _ = PARAMETER_RANGES[name]
            values[name] = declare_float(self, name, getattr(d, name), low, high, desc)
        params = KiteParameters(**values)
        wind_kind = declare_choice(self, 'wind.kind', 'sinusoid', ('constant', 'sinusoid'),
                                   'wind model')
        wind = {
            'kind': wind_kind,
            'mean': declare_float(self, 'wind.mean', 10.0, 0.01, 60.0, 'mean wind [m/s]'),
            'amplitude': declare_float(self, 'wind.amplitude', 5.0, 0.0, 60.0,
                                       'sinusoid amplitude [m/s]'),
            'frequency': declare_float(self, 'wind.frequency', 0.1, 0.0, 100.0,
                                       'sinusoid frequency [Hz]'),
            'phase': declare_float(self, 'wind.phase', 0.0, -2 * math.pi, 2 * math.pi,
                                   'sinusoid phase [rad]'),
        }
        intensity = declare_float(self, 'wind.turbulence.intensity', 0.0, 0.0, 2.0,
                                  'turbulence std / mean wind [-]')
        if intensity > 0:
            wind['turbulence'] = {
                'intensity': intensity,
                'length_scale': declare_float(self, 'wind.turbulence.length_scale', 200.0, 1.0,
                                              1e5, 'turbulence length scale [m]'),
                'seed': declare_int(self, 'wind.turbulence.seed', 0, 0, 2 ** 31 - 1,
                                    'turbulence seed'),
            }
        x0_deg = declare_floats(self, 'x0_deg', DEFAULT_X_INIT_DEG,
                                'initial state [theta, phi, psi] [deg]', length=3)
        noise_deg = declare_floats(self, 'noise_std_deg', [0.0, 0.0, 0.0],
                                   'measurement noise std per state [deg]', length=3)
        drift = Drift(
            E0_rate=declare_float(self, 'drift.E0_rate', 0.0, -1.0, 1.0, 'E0 drift [1/s]'),
            c_tilde_rate=declare_float(self, 'drift.c_tilde_rate', 0.0, -0.01, 0.01,
                                       'c_tilde drift [1/s]'))
        seed = declare_int(self, 'noise_seed', 0, 0, 2 ** 31 - 1, 'measurement noise seed')
        self.command_timeout = declare_float(
            self, 'command_timeout', 10.0, 0.001, 3600.0,
            'lock-step: wall time to wait for a command, counted from the state or from the '
            "controller's last heartbeat for it [s]")
        self.wait = AnswerWait(self.command_timeout, declare_float(
            self, 'heartbeat_max_s', 3600.0, 0.001, 1e5,
            'lock-step: the longest wait for one command, heartbeats or not [s]'))
        self.state_subscribers = declare_int(self, 'state_subscribers', 1, 0, 100,
                                             'subscribers to wait for on /kite/state')
        self.record_subscribers = declare_int(self, 'record_subscribers', 0, 0, 100,
                                              'subscribers to wait for on the other topics')
        self.startup_timeout = declare_float(self, 'startup_timeout', 60.0, 0.1, 3600.0,
                                             'wall time to wait for subscribers [s]')
        key_file = declare_string(self, 'auth_key_file', '',
                                  "the run's key file ('' = no authentication)")
        self.auth = Authenticator.from_file(key_file) if key_file else None
        self.command_signer = declare_choice(self, 'command_signer', 'monitor', ROLES,
                                             'the role whose signed commands are applied')
        recovery_after = declare_int(self, 'recovery_after', 3, 0, 100000,
                                     'samples without a command before the plant flies '
                                     'its recovery law (0: never)')
        recovery = RecoveryLaw(
            k_psi=declare_float(self, 'recovery.k_psi', 8.0, 0.001, 1000.0,
                                'recovery gain [1/rad]'),
            k_phi=declare_float(self, 'recovery.k_phi', 1.0, 0.0, 100.0,
                                'recovery phi gain [-]'),
            u_max=params.u_max)
        sim = PlantSimulator(params=params, wind=wind_from_settings(wind),
                             x0=np.radians(x0_deg), Ts=Ts, drift=drift,
                             noise_std=tuple(math.radians(v) for v in noise_deg), seed=seed)
        steps = int(round(duration / Ts))
        self.session = PlantSession(sim, steps, recovery=recovery,
                                    recovery_after=recovery_after)
        self.guard = InputGuard('kite_plant')
        self.params = params
        self.Ts = Ts
        self.started = False
        self.held = False   # inactive: the simulation holds before the next sample
        self.live = False   # real time: the wall clock runs (from the first answer)
        self.poll = None
        self.get_logger().info(
            f"{self.mode}, {steps} samples of {Ts} s, E0 {params.E0}, c_tilde {params.c_tilde}, "
            f"wind {wind_kind}")
        self.autostart_if_asked()

    def configure(self) -> None:
        self.pub_clock = self.create_publisher(ClockMsg, topics.CLOCK, CONTROL_QOS)
        self.pub_state = table_publisher(self, topics.STATE, SAMPLE_QOS)
        self.pub_position = table_publisher(self, topics.POSITION, SAMPLE_QOS)
        self.pub_wind = table_publisher(self, topics.WIND, SAMPLE_QOS)
        self.pub_thrust = table_publisher(self, topics.THRUST, SAMPLE_QOS)
        self.pub_status = table_publisher(self, topics.PLANT_STATUS, SAMPLE_QOS)
        self.pub_diag = table_publisher(self, topics.DIAGNOSTICS, SAMPLE_QOS)
        self.sub_cmd = table_subscription(self, topics.STEERING_CMD, self.on_command,
                                          CONTROL_QOS)
        self.sub_beat = table_subscription(self, topics.CONTROLLER_HEARTBEAT, self.on_heartbeat,
                                           CONTROL_QOS)

        self.wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.sample_wall = 0.0
        self.diagnostics = GuardDiagnostics(self, self.guard,
                                            'kite_plant: command authentication',
                                            self.pub_diag)

    def activate(self) -> None:
        """The first activation waits for the subscribers, then flies; a later one
        resumes a held simulation with its next sample."""
        if self.poll is None:
            self.t_start = time.monotonic()
            self.poll = self.create_timer(POLL_S[self.mode], self.on_poll, clock=self.wall)
            self.create_timer(1.0, self.on_graph, clock=self.wall)
            self.get_logger().info('waiting for subscribers')
        elif self.held and not self.session.done:
            self.held = False
            tick = getattr(self, 'tick', None)
            if tick is not None:
                tick.reset()
            self.publish_sample()

    def deactivate(self) -> None:
        self.get_logger().info('the simulation holds after the current sample')

    # --- start-up and lock-step timeout --------------------------------------------
    def _ready(self) -> bool:
        """The nodes the run waits for subscribe (counted by node, so a node with two
        subscriptions on a topic counts once, and a stranger publishing counts for
        nothing)."""
        if subscriber_nodes(self, self.pub_state.topic_name) < self.state_subscribers:
            return False
        if self.count_publishers(self.sub_cmd.topic_name) < (1 if self.state_subscribers else 0):
            return False
        others = (self.pub_position, self.pub_wind, self.pub_thrust, self.pub_status)
        if any(subscriber_nodes(self, p.topic_name) < self.record_subscribers for p in others):
            return False
        return True

    def on_poll(self) -> None:
        now = time.monotonic()
        if not self.started and not self.active:
            return   # (deactivated before the flight started: it starts once active)
        if not self.started:
            if self._ready():
                self.started = True
                self.get_logger().info('subscribers matched; starting')
                self.publish_sample()
            elif now - self.t_start > self.startup_timeout:
                self.get_logger().error(
                    f"no controller/recorder after {self.startup_timeout} s "
                    f"(state subscribers {self.pub_state.get_subscription_count()} of "
                    f"{self.state_subscribers})")
                self.exit_code = 3
                self.finish()
            return
        if self.held:
            return
        # The first answer may take a cold-start solve: it gets the start-up timeout.
        limit = self.startup_timeout if self.session.current.k == 0 else self.command_timeout
        if self.mode == 'realtime':
            if now - self.sample_wall > self.startup_timeout:
                self.get_logger().warning(
                    f"no answer to the first state after {self.startup_timeout} s: "
                    "starting the real-time clock without it")
                self.go_live()
        elif self.wait.expired(now, limit):
            self.end_sample()

    def go_live(self) -> None:
        """Real time: start the wall clock; the current sample (0) begins now."""
        self.poll.cancel()
        self.live = True
        self.sample_wall = time.monotonic()
        self.tick = self.create_timer(self.Ts, self.on_tick, clock=self.wall)

    # --- samples -----------------------------------------------------------------
    def publish_sample(self) -> None:
        s = self.session.current
        stamp = messages.time_msg(s.t)
        if self.mode == 'lockstep':
            self.pub_clock.publish(ClockMsg(clock=stamp))
        self.sample_wall = time.monotonic()
        self.wait.start(s.t, self.sample_wall)
        self.pub_position.publish(messages.position_msg(s.t, s.x, self.params.L))
        self.pub_wind.publish(messages.wind_msg(s.t, s.v0))
        self.pub_state.publish(messages.sign_joint_state(
            messages.state_msg(s.t, s.y), self.auth, 'plant', self.pub_state.topic_name))

    def on_command(self, msg: JointState) -> None:
        if not self.started or self.session.done:
            return
        if self.auth is not None and not messages.joint_state_signed_by(
                msg, self.auth, self.command_signer, self.sub_cmd.topic_name):
            self.refuse('forged_commands', 'a command without a valid tag of the '
                        f'{self.command_signer}')
            return
        try:
            u = messages.steering_from_msg(msg)
        except ValueError as err:
            self.get_logger().warning(f"command rejected: {err}")
            self.session.rejected_commands += 1
            return
        offset = time.monotonic() - self.sample_wall
        stamp = messages.stamp_seconds(msg.header.stamp)
        if self.mode == 'realtime' and not self.live:
            if not self.session.answers_current(stamp):
                self.session.stale_commands += 1
                return
            # The first answer: it holds from the start of sample 0, which starts now.
            self.get_logger().info(f"first answer after {offset:.3f} s (the controller's "
                                   "cold start); starting the real-time clock")
            self.session.command(stamp, u, 0.0, math.nan)
            self.go_live()
            return
        answers = self.session.command(stamp, u, offset, offset)
        if answers and self.mode == 'lockstep':
            self.end_sample()

    # --- hostile participants -------------------------------------------------------
    def refuse(self, reason: str, what: str) -> None:
        self.diagnostics.refuse(reason, what, self.session.current.t)

    def on_graph(self) -> None:
        """Note who publishes on the plant's input; report it on /diagnostics."""
        note_publishers(self, self.guard, [self.sub_cmd.topic_name])
        self.diagnostics.publish(self.session.current.t, force=True)

    def on_heartbeat(self, msg: DiagnosticArray) -> None:
        """The controller is working on a state: in lock-step, the wait for its answer
        goes on (a slow computer gives the same run as a fast one)."""
        if not messages.signed_by(msg, self.auth, 'controller', self.sub_beat.topic_name):
            self.refuse('forged_heartbeats', 'a heartbeat without a valid tag of the controller')
            return
        self.wait.heartbeat(messages.stamp_seconds(msg.header.stamp), time.monotonic())

    def on_tick(self) -> None:
        if self.started and not self.session.done and not self.held:
            self.end_sample()

    def end_sample(self) -> None:
        applied = self.session.end_sample(realtime=self.mode == 'realtime')
        self.publish_applied(applied)
        k, n = self.session.current.k, self.session.steps
        if n >= 10 and k % (n // 10) == 0:
            self.get_logger().info(f"progress: t = {k * self.Ts:.1f} s of {n * self.Ts:.1f} s")
        if self.session.crashed:
            s = self.session.current
            self.get_logger().error(f"the kite hit the water at t = {s.t:.1f} s "
                                    f"(height {s.height:.1f} m): the run ends")
            self.publish_sample()
            self.publish_status(s, 'ERROR', 'crashed', self.session.last_u)
            self.finish()
        elif self.session.done:
            self.finish()
        elif not self.active:
            self.held = True
        else:
            self.publish_sample()

    def publish_status(self, s, level: str, source: str, u: float,
                       latency_s: float = math.nan) -> None:
        """The plant status of sample ``s``: what was applied and where it came from
        (signed: the estimator folds its applied input into the estimate)."""
        self.pub_status.publish(messages.sign_status(messages.status_array(
            messages.time_msg(s.t), 'kite_plant', level, source, {
                'step': s.k, 't_s': s.t, 'Ts_s': self.Ts, 'h_min_m': self.params.h_min,
                'E0': s.E0, 'c_tilde': s.c_tilde, 'v0': s.v0, 'u_applied': u,
                'command_source': source, 'command_latency_s': latency_s,
                'timeouts': self.session.timeouts,
                'deadline_misses': self.session.deadline_misses,
                'stale_commands': self.session.stale_commands,
                'rejected_commands': self.session.rejected_commands,
                'recovery_samples': self.session.recovery_samples,
                'heartbeat_waits': self.wait.extended,
                **self.guard.values(), 'clock_mode': self.mode}), self.auth, 'plant',
            self.pub_status.topic_name))

    def publish_applied(self, a: AppliedSample) -> None:
        s = a.sample
        self.pub_thrust.publish(messages.thrust_msg(s.t, a.transition.thrust))
        self.publish_status(s, 'OK' if a.source == 'controller' else 'WARN', a.source,
                            a.transition.u, a.latency_s)

    def finish(self) -> None:
        """Let the last messages reach every subscriber, then end the process."""
        for pub in (self.pub_thrust, self.pub_status, self.pub_state, self.pub_position,
                    self.pub_wind, self.pub_diag):
            pub.wait_for_all_acked(Duration(seconds=5.0))
        self.get_logger().info(
            f"done: {self.session.current.k} samples, {self.session.timeouts} timeouts, "
            f"{self.session.deadline_misses} deadline misses")
        for timer in (self.poll, getattr(self, 'tick', None)):   # (poll: None if never active)
            if timer is not None:
                timer.cancel()
        self.finished = True


def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(PlantNode, 'kite_plant', args))


if __name__ == '__main__':
    main()

"""Height-safety monitor node ``kite_monitor`` (between controller and plant).

``mode: gate``: subscribes to the controller's command on ``input_topic`` (default
kite/nmpc/steering_cmd in the node's namespace; the controller's kite/steering_cmd is
remapped there) and publishes the command the plant applies on kite/steering_cmd: the
controller's, or the recovery law's when the kite is predicted to cross h_min or the
controller is stale.
``mode: observe``: listens to /kite/steering_cmd and reports what it would do.

Each state is answered once: when the controller's command for it arrives, or when
none came within the answer timeout: ``startup_timeout_s`` of wall time until the
controller has answered once (its cold start; the real-time plant starts its clock at
the first answer), then ``answer_timeout_s`` (20 s) in lock-step and in real time
``stale_command_s`` (default 2 Ts) at most, and only as long as the input the plant flies
meanwhile stays recoverable (``HeightMonitor.wait_budget``; none: the recovery law flies
at the state's arrival). Publishes /diagnostics
(DiagnosticArray, 1 Hz and on every level change) and /kite/monitor/status (one
DiagnosticArray per decision).
Observing a lock-step loop, the plant hears the controller's command when the monitor
does, so the next state can reach the monitor before that command: such a state waits
until the pending one is answered (or timed out), a command for it that comes while it
waits is kept for it, and every state is judged with its own command.
The checks and the recovery law live in :mod:`kite_control.safety.monitor`.

Hostile participants: with ``auth_key_file`` set it takes states only with the
``plant``'s tag and commands and statuses only with the ``controller``'s, and signs its
own commands as ``monitor``. Every state is judged against the plant's clock
(:class:`kite_plant.guard.StampJudge`: /clock in lock-step, the wall clock in real time),
so a forged future stamp never becomes the reference. ``blind_after`` physical,
authentic states refused in a row (the plant is alive, but the monitor cannot accept
what it says) make it answer each with the recovery law, at level ERROR. What it refuses
is counted in /kite/monitor/status; refusals and a second publisher on its inputs raise
ERROR on /diagnostics.

A managed node (:mod:`kite_plant.ros.lifecycle`): it creates its topics in
``on_configure`` and gates only while active.
"""

from __future__ import annotations

import dataclasses
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from sensor_msgs.msg import JointState

from kite_control.nodes.monitor_params import RUNTIME_PARAMETERS, declare_monitor_settings
from kite_control.safety.monitor import ERROR, STALE, HeightMonitor, _RANK
from kite_plant import topics
from kite_plant.auth import Authenticator
from kite_plant.guard import InputGuard, StampJudge
from kite_plant.heartbeat import AnswerWait
from kite_plant.params import SettingsError
from kite_plant.ros import messages
from kite_plant.ros.lifecycle import ManagedNode
from kite_plant.ros.qos import CONTROL_QOS, SAMPLE_QOS
from kite_plant.ros.runner import (declare_choice, declare_float, declare_int, declare_string,
                                   note_publishers, note_refusal, run_node, subscriber_nodes,
                                   table_publisher, table_subscription)
from kite_plant.status import status_values

#: A command may come this many samples ahead of the state the monitor holds (its state
#: is still on the way) and is kept for it.
EARLY_SAMPLES = 2
#: Wind readings kept before a decision takes them up.
WIND_BUFFER = 64
#: [s] of wall time between the monitor's checks for a late command, by clock mode (in
#: real time a command is stale after 2 Ts; in lock-step the wait is seconds long).
POLL_S = {'lockstep': 0.1, 'realtime': 0.02}
NMPC_COMMAND, MONITOR_STATUS, DIAGNOSTICS = (topics.NMPC_COMMAND, topics.MONITOR_STATUS,
                                             topics.DIAGNOSTICS)


class MonitorNode(ManagedNode):
    def __init__(self, **node_kwargs) -> None:
        super().__init__('kite_monitor', **node_kwargs)
        self.finished = False
        self.mode = declare_choice(self, 'mode', 'gate', ('gate', 'observe'),
                                   'gate: forward or override; observe: report only')
        default_in = topics.relative(NMPC_COMMAND if self.mode == 'gate'
                                     else topics.STEERING_CMD)
        input_topic = declare_string(self, 'input_topic', default_in, "controller's command")
        self.clock_mode = declare_choice(self, 'clock_mode', 'lockstep', ('lockstep', 'realtime'),
                                         'how staleness is judged')
        settings = declare_monitor_settings(self, self.clock_mode)
        self.use_wind = declare_choice(self, 'use_wind', 'on', ('on', 'off'),
                                       'on: the worst case covers the wind on /kite/wind') == 'on'
        self.answer_timeout = declare_float(
            self, 'answer_timeout_s', 20.0, 0.001, 3600.0,
            'lock-step: wall time to wait for the controller (keep it under the plant\'s '
            'command_timeout, and above the slowest solve, or lock-step is not deterministic)')
        self.startup_timeout = declare_float(self, 'startup_timeout_s', 120.0, 0.001, 3600.0,
                                             'wall time to wait for the first command')
        # Lock-step: the answer timeout counts from the state or from the controller's last
        # heartbeat for it (a controller at work is not stale, however slow the machine).
        self.wait = AnswerWait(self.answer_timeout)
        self.output_subscribers = declare_int(self, 'output_subscribers', 1, 0, 100,
                                              'subscribers to wait for on /kite/steering_cmd')
        key_file = declare_string(self, 'auth_key_file', '',
                                  "the run's key file ('' = no authentication)")
        self.auth = Authenticator.from_file(key_file) if key_file else None
        self.blind_after = declare_int(self, 'blind_after', 3, 1, 1000,
                                       'refused states in a row before flying the recovery '
                                       'law on them')
        self.monitor = HeightMonitor(settings)
        self.settings = settings
        #: The parameter sets applied at run time: (ROS time [s], 'name: old -> new').
        self.parameter_changes: list[tuple[float, str]] = []
        self.add_on_set_parameters_callback(self.on_set_parameters)
        self.guard = InputGuard('kite_monitor')
        self.input_topic = input_topic
        self.listening = False
        self.poll_timer = None
        self.autostart_if_asked()

    def configure(self) -> None:
        Ts = self.settings.Ts
        self.judge = StampJudge(Ts, lockstep=self.clock_mode == 'lockstep')
        self.refused_run = 0   # refused physical, authentic states in a row
        self.pub_cmd = (table_publisher(self, topics.STEERING_CMD, SAMPLE_QOS)
                        if self.mode == 'gate' else None)
        self.pub_status = table_publisher(self, MONITOR_STATUS, SAMPLE_QOS)
        self.pub_diag = table_publisher(self, DIAGNOSTICS, SAMPLE_QOS)
        self.pending = None   # (stamp msg, stamp [s], wall time of arrival) of the latest state
        # Lock-step observe: states that came before the pending one's command, and
        # commands for those states that came before they were taken up.
        self.deferred: list[JointState] = []
        self.early: dict[float, float] = {}   # state stamp -> checked command u
        self.defer_states = self.mode == 'observe' and self.clock_mode == 'lockstep'
        self.decided_t: float | None = None    # stamp of the last state decided
        self.published_t: float | None = None  # stamp of the last state answered
        self.seen_command = False
        self.applied_u: float | None = None    # the input the plant flies now
        self.deadline_s: float | None = None   # real time: the pending state's wait budget
        self.certificates: dict[float, bool] = {}   # state stamp -> controller's plan certifies
        self.winds: list[tuple[float, float]] = []  # (stamp, v0) readings not yet taken up
        self.last_state_wall: float | None = None
        self.level = STALE
        self.last = None
        self.wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.get_logger().info(f"mode {self.mode}, input {self.input_topic}, "
                               f"h_min {self.settings.h_min}")

    def activate(self) -> None:
        """The first activation starts listening once the output is matched; while
        inactive the monitor neither gates nor judges (its callbacks return at once)."""
        if self.poll_timer is None:
            self.poll_timer = self.create_timer(POLL_S[self.clock_mode], self.on_poll,
                                                clock=self.wall)
            self.create_timer(1.0, self.on_graph, clock=self.wall)
        else:   # the states it missed while inactive are a gap
            self.judge.resume()

    def _listen(self) -> None:
        self.sub_state = table_subscription(self, topics.STATE, self.on_state, CONTROL_QOS)
        self.sub_status = table_subscription(self, topics.CONTROLLER_STATUS, self.on_status,
                                             CONTROL_QOS)
        self.sub_cmd = self.create_subscription(JointState, self.input_topic, self.on_command,
                                                CONTROL_QOS)
        self.sub_beat = table_subscription(self, topics.CONTROLLER_HEARTBEAT, self.on_heartbeat,
                                           CONTROL_QOS)
        if self.use_wind:
            self.sub_wind = table_subscription(self, topics.WIND, self.on_wind, CONTROL_QOS)
        self.listening = True
        self.get_logger().info('output matched; listening')

    # --- inputs -----------------------------------------------------------------------
    def on_state(self, msg: JointState) -> None:
        if not self.active:
            return
        if self.defer_states and self.pending is not None and not self._decided():
            self.deferred.append(msg)
            return
        now = time.monotonic()
        t = messages.stamp_seconds(msg.header.stamp)
        if self.auth is not None and not messages.signed_by(
                msg, self.auth, 'plant', self.sub_state.topic_name):
            self.refuse('forged_states', 'a state without a valid tag of the plant')
            return
        x, reason = messages.state_or_problem(msg)
        if reason is None:
            reanchors = self.judge.reanchors
            reason = self.judge.judge(t, now, self._clock_s())
            if reason is None and self.judge.reanchors > reanchors:
                self.get_logger().warning(f"t = {t:g} s: the states advance on their own "
                                          "clock; it replaces the reference")
                self.monitor.last_state_t = None
            elif reason is not None:
                self.monitor.rejected_states += 1
                self.refused_run += 1
                self.get_logger().warning(f"state rejected: {reason}")
                if self.refused_run >= self.blind_after:
                    self.fly_blind(msg, t, x, reason)
                return
        reason = reason if x is None else self.monitor.state(t, x)   # (counted there)
        if reason:
            self.get_logger().warning(f"state rejected: {reason}")
            return
        self.refused_run = 0
        self.last_state_wall = now
        if self.pending is not None and not self._decided():
            self.answer(None, healthy=False)  # a new state came before the old one's answer
        self.pending = (msg.header.stamp, t, now)
        self.deadline_s = None   # (the pending state's own, set below in real time)
        self.wait.start(t, now)
        early = self.early.pop(round(t, 6), None)
        if early is not None:
            self._judge(early, t, first=False, now=now)
            return
        if self.clock_mode != 'realtime' or self.monitor.x is None:
            return
        if self.monitor.overriding:
            # While the recovery law flies, do not wait for the controller.
            self.publish_command(self.monitor.recovery_input(self.monitor.x))
        elif self.applied_u is not None:
            # The plant flies the last command until the next one arrives: wait for the
            # controller only as long as that stays recoverable; if not at all, now.
            self._take_winds(t)
            self.deadline_s = self.monitor.wait_budget(self.applied_u)
            if self.deadline_s <= 0.0:
                self.answer(None, healthy=False, cannot_wait=True)

    def _clock_s(self) -> float | None:
        """The plant's /clock as this node follows it (lock-step), else None."""
        if self.clock_mode != 'lockstep':
            return None
        return self.get_clock().now().nanoseconds * 1e-9

    def fly_blind(self, msg: JointState, t: float, x, reason: str) -> None:
        """Answer a refused (but physical, authentic) state with the recovery law."""
        if self.pending is not None and not self._decided():
            self.answer(None, healthy=False)
        self.pending = (msg.header.stamp, t, time.monotonic())
        self.deadline_s = None
        self.wait.start(t, self.pending[2])
        self.decided_t = None
        n_switches = len(self.monitor.switches)
        self._publish_decision(self.monitor.blind(x, reason), n_switches)

    def on_status(self, msg: DiagnosticArray) -> None:
        if not self.active:
            return
        if self.auth is not None and not messages.status_signed_by(
                msg, self.auth, 'controller', self.sub_status.topic_name):
            self.refuse('forged_statuses', 'a controller status without its tag')
            return
        if msg.status:
            t = messages.stamp_seconds(msg.header.stamp)
            self.certificates[round(t, 6)] = self.monitor.certifies(
                status_values(msg.status[0]))
            for old in [k for k in self.certificates if k < t - 10.0]:
                del self.certificates[old]

    def on_heartbeat(self, msg: DiagnosticArray) -> None:
        if not self.active:
            return
        if not messages.signed_by(msg, self.auth, 'controller', self.sub_beat.topic_name):
            self.refuse('forged_heartbeats', 'a heartbeat without a valid tag of the controller')
            return
        self.wait.heartbeat(messages.stamp_seconds(msg.header.stamp), time.monotonic())

    def on_command(self, msg: JointState) -> None:
        if not self.active:
            return
        now = time.monotonic()
        if self.auth is not None and not messages.joint_state_signed_by(
                msg, self.auth, 'controller', self.sub_cmd.topic_name):
            self.refuse('forged_commands', 'a command without a valid tag of the controller')
            return
        try:
            u = messages.steering_from_msg(msg)
        except ValueError as err:
            self.get_logger().warning(f"command rejected: {err}")
            return
        reason = self.monitor.check_command(u)
        if reason:
            self.get_logger().warning(f"command rejected: {reason}")
            return
        first = not self.seen_command
        self.seen_command = True
        t = messages.stamp_seconds(msg.header.stamp)
        if any(abs(t - messages.stamp_seconds(d.header.stamp)) < 1e-6 for d in self.deferred):
            self.early[round(t, 6)] = u   # for a state still waiting its turn
            return
        ahead = t - (self.pending[1] if self.pending is not None else -self.settings.Ts)
        if 1e-6 < ahead <= EARLY_SAMPLES * self.settings.Ts:
            # The command came before its state (two publishers, no order between them):
            # it is kept for that state instead of being dropped as stale.
            self.early[round(t, 6)] = u
            for old in [k for k in self.early if k < t - EARLY_SAMPLES * self.settings.Ts]:
                del self.early[old]
            return
        self._judge(u, t, first, now)

    def _judge(self, u: float, t: float, first: bool, now: float) -> None:
        """Decide the pending state with the command ``u`` answering stamp ``t``."""
        if self.pending is None or abs(t - self.pending[1]) > 1e-6 or self._decided():
            return  # the answer to an older state: stale
        # The first answer ends the cold start; the real-time plant's clock starts with it.
        late = (self.clock_mode == 'realtime' and not first
                and now - self.pending[2] > self._realtime_limit())
        self.answer(u, healthy=not late,
                    certified=self.certificates.get(round(t, 6), False))

    def _realtime_limit(self) -> float:
        """Real time: how long the pending state waits for the controller's answer."""
        limit = self.settings.stale_command_s
        return limit if self.deadline_s is None else min(limit, self.deadline_s)

    def _decided(self) -> bool:
        return self.decided_t is not None and abs(self.decided_t - self.pending[1]) < 1e-6

    def on_poll(self) -> None:
        if not self.active:
            return
        if not self.listening:
            if self.pub_cmd is None or subscriber_nodes(
                    self, self.pub_cmd.topic_name) >= self.output_subscribers:
                self._listen()
            return
        now = time.monotonic()
        if self.pending is not None and not self._decided():
            if not self.seen_command:
                # The controller's cold start (seconds for a multi-stage design); the
                # real-time plant starts its clock at the first answer.
                limit = self.startup_timeout
            elif self.clock_mode == 'realtime':
                limit = self._realtime_limit()
            else:
                limit = self.answer_timeout
            expired = (now - self.pending[2] > limit if self.clock_mode == 'realtime'
                       else self.wait.expired(now, limit))
            if expired:
                self.answer(None, healthy=False)
        if (self.clock_mode == 'realtime' and self.last_state_wall is not None
                and now - self.last_state_wall > self.settings.stale_state_s
                and self.level != STALE):
            self.level = STALE
            self.publish_diagnostics(
                message=f'no state for {now - self.last_state_wall:.2f} s')

    # --- output -----------------------------------------------------------------------
    def publish_command(self, u: float) -> None:
        stamp, t, _ = self.pending
        if self.pub_cmd is not None and not (
                self.published_t is not None and abs(self.published_t - t) < 1e-6):
            self.pub_cmd.publish(messages.sign_joint_state(
                messages.steering_msg(stamp, u), self.auth, 'monitor', self.pub_cmd.topic_name))
            self.applied_u = float(u)
        self.published_t = t

    def on_wind(self, msg: Vector3Stamped) -> None:
        """A wind reading, kept until a decision takes it up (:meth:`_take_winds`). A
        reading only ever widens the worst case's wind range, so an unauthenticated one
        can make the monitor override more, never less."""
        if not self.active:
            return
        t = messages.stamp_seconds(msg.header.stamp)
        self.winds.append((t, float(msg.vector.x)))
        del self.winds[:-WIND_BUFFER]

    def _take_winds(self, t: float) -> None:
        """Feed the monitor the readings a decision on the state at ``t`` may use: in
        lock-step those of the samples before (published a round trip before this state,
        so the same ones whatever the message order; the decision does not depend on
        whether this sample's reading came first), in real time up to ``t``."""
        last = t - 0.5 * self.settings.Ts if self.clock_mode == 'lockstep' else t + 1e-6
        keep = []
        for tw, v in sorted(self.winds):
            if tw <= last:
                self.monitor.wind(tw, v)
            else:
                keep.append((tw, v))
        self.winds = keep

    def answer(self, u: float | None, healthy: bool, certified: bool = False,
               cannot_wait: bool = False) -> None:
        self._take_winds(self.pending[1])
        n_switches = len(self.monitor.switches)
        # Real time: until this answer reaches the plant it flies the input before it
        # (from the state's arrival here; the cold start's answer starts the clock).
        dead = (time.monotonic() - self.pending[2]
                if self.clock_mode == 'realtime' and self.applied_u is not None else 0.0)
        decision = self.monitor.decide(u, healthy, certified, dead_time_s=dead,
                                       u_before=self.applied_u, cannot_wait=cannot_wait)
        self._publish_decision(decision, n_switches)
        if self.mode == 'observe' and u is not None:
            self.applied_u = float(u)   # (the plant flies the controller's command)
        while self.deferred and self._decided():
            self.on_state(self.deferred.pop(0))

    def _publish_decision(self, decision, n_switches: int) -> None:
        """Publish the command and the status of a decision on the pending state."""
        stamp, t, _ = self.pending
        self.publish_command(decision.u)
        self.decided_t = t
        for _, text in self.monitor.switches[n_switches:]:
            self.get_logger().warning(f"t = {t:.1f} s: {text}")
        self.last = decision
        self.pub_status.publish(messages.status_array(
            stamp, 'kite_monitor', decision.level, decision.message,
            {**decision.values, **self.guard.values(), 'mode': self.mode,
             'parameter_changes': len(self.parameter_changes)}))
        if decision.level != self.level:
            self.level = decision.level
            self.publish_diagnostics()

    # --- parameters at run time -------------------------------------------------------
    def on_set_parameters(self, params) -> SetParametersResult:
        """A set of the thresholds in :data:`RUNTIME_PARAMETERS` takes effect at the next
        decision, is logged, counted in the status (``parameter_changes``) and reported
        on /diagnostics; a value the monitor's settings refuse is refused with their
        reason. (Every other parameter is read-only: rclpy refuses it before this.)"""
        changes = {p.name: p.value for p in params if p.name in RUNTIME_PARAMETERS}
        if not changes:
            return SetParametersResult(successful=True)
        try:
            new = dataclasses.replace(self.settings, **changes)
        except (SettingsError, TypeError, ValueError) as err:
            return SetParametersResult(successful=False, reason=str(err))
        t = self.get_clock().now().nanoseconds * 1e-9
        for name, value in changes.items():
            text = f'{name}: {getattr(self.settings, name)} -> {value}'
            self.parameter_changes.append((t, text))
            self.get_logger().info(f'parameter set at t = {t:.1f} s: {text}')
        self.settings = self.monitor.settings = new
        self.publish_diagnostics(message='parameters set: ' + '; '.join(
            text for _, text in self.parameter_changes[-len(changes):]))
        return SetParametersResult(successful=True)

    # --- hostile participants -------------------------------------------------------
    def refuse(self, reason: str, what: str) -> None:
        note_refusal(self, self.guard, reason, what)
        self.publish_diagnostics()

    def on_graph(self) -> None:
        """Note who publishes on the monitor's inputs; report it on /diagnostics."""
        if self.listening:
            note_publishers(self, self.guard, [self.sub_state.topic_name,
                                               self.sub_cmd.topic_name])
        self.publish_diagnostics()

    def publish_diagnostics(self, message: str | None = None) -> None:
        d = self.last
        values = dict(d.values) if d is not None else {}
        values.update(self.guard.values(), mode=self.mode)
        level = self.level
        text = message or (d.message if d is not None else 'waiting for the first state')
        guard_level, guard_text = self.guard.diagnostic(time.monotonic())
        if guard_level == ERROR and _RANK[level] < _RANK[ERROR]:
            level, text = ERROR, f'{guard_text}; {text}'
        self.pub_diag.publish(messages.status_array(
            self.get_clock().now().to_msg(), 'kite_monitor: height safety', level, text,
            values, hardware_id='kite'))

    def close(self) -> None:
        if not self.configured:
            return
        for pub in (self.pub_cmd, self.pub_status, self.pub_diag):
            if pub is not None:
                pub.wait_for_all_acked(Duration(seconds=2.0))
        self.get_logger().info(f"{self.monitor.overrides} samples overridden, "
                               f"{len(self.monitor.switches)} switches")


def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(MonitorNode, 'kite_monitor', args))


if __name__ == '__main__':
    main()

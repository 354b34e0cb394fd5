"""``kite_lifecycle_manager``: takes the loop's managed nodes through their transitions.

Parameter ``node_names``: the managed nodes in the loop's order (``kite_monitor``,
``kite_nmpc``, ``kite_plant``; names relative to the manager's namespace). It configures
each in that order (the controller builds its NLP then, so nothing flies before every
solver is ready), then activates each in that order (the plant last: its activation
starts the flight). A node that fails a transition ends the manager with status 2 and
a line naming it.

Once all are active it supervises them: a node that comes back unconfigured (a
controller restarted after a crash) is configured and activated again. A node
deactivated on purpose (``kite-chaos``'s pause, ``ros2 lifecycle set``) is left alone;
it is the deactivating party's to activate it again.
"""

from __future__ import annotations

import sys
import time

from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

from kite_plant.ros.runner import declare_float, run_node

#: [s] between two looks at the managed nodes' states once all are active.
SUPERVISE_S = 0.5
#: [s] a state request left unanswered this long is dropped and asked again.
WATCH_TIMEOUT_S = 2.0


class LifecycleManager(Node):
    def __init__(self, **node_kwargs) -> None:
        super().__init__('kite_lifecycle_manager', **node_kwargs)
        self.finished = False
        self.exit_code = 0
        names = self.declare_parameter(
            'node_names', ['kite_monitor', 'kite_nmpc', 'kite_plant'], ParameterDescriptor(
                description='the managed nodes, configured and activated in this order',
                read_only=True)).value
        self.names = [str(n) for n in names]
        self.timeout_s = declare_float(
            self, 'transition_timeout_s', 600.0, 0.1, 3600.0,
            'wall time a node gets for one transition (a multi-stage configure compiles '
            'its solver) [s]')
        self.change = {n: self.create_client(ChangeState, f'{n}/change_state')
                       for n in self.names}
        self.get = {n: self.create_client(GetState, f'{n}/get_state') for n in self.names}
        self.plan = ([(Transition.TRANSITION_CONFIGURE, n) for n in self.names]
                     + [(Transition.TRANSITION_ACTIVATE, n) for n in self.names])
        self.pending = None    # (future, transition, name, wall time sent)
        self.watching: dict[str, tuple] = {}   # name -> (GetState future, wall time sent)
        self.all_active = False
        self.restarts = 0
        self.t_step = time.monotonic()
        # Fast while a plan runs, cancelled once every node is active (a 50 Hz timer of an
        # idle node cost 3.6 % of a core beside each study run); supervision restarts it.
        self.timer = self.create_timer(0.02, self.on_timer)
        self.supervise = self.create_timer(SUPERVISE_S, self.on_supervise)

    def _fail(self, what: str) -> None:
        self.get_logger().error(what)
        print(f'kite_lifecycle_manager: {what}', file=sys.stderr, flush=True)
        self.exit_code = 2
        self.finished = True

    def on_timer(self) -> None:
        """Send the plan's next transition once the previous one succeeded."""
        if self.finished:
            return
        now = time.monotonic()
        if self.pending is not None:
            future, transition, name, sent = self.pending
            if not future.done():
                if now - sent > self.timeout_s:
                    self._fail(f'{name}: transition {_label(transition)} took longer than '
                               f'{self.timeout_s:g} s')
                return
            result = future.result()
            if result is None or not result.success:
                self._fail(f'{name}: transition {_label(transition)} failed (see its log)')
                return
            self.get_logger().info(f'{name}: {_label(transition)} done in {now - sent:.2f} s')
            self.pending = None
            self.t_step = now
        if not self.plan:
            if not self.all_active:
                self.all_active = True
                self.get_logger().info(f"managed nodes active: {', '.join(self.names)}")
            self.timer.cancel()
            return
        transition, name = self.plan[0]
        client = self.change[name]
        if not client.service_is_ready():
            if now - self.t_step > self.timeout_s:
                self._fail(f'{name}: no lifecycle service {client.srv_name} after '
                           f'{self.timeout_s:g} s')
            return
        self.plan.pop(0)
        request = ChangeState.Request()
        request.transition.id = transition
        self.pending = (client.call_async(request), transition, name, now)

    def on_supervise(self) -> None:
        """Bring a node that came back unconfigured (restarted) up again."""
        if not self.all_active or self.finished or self.plan or self.pending:
            return
        now = time.monotonic()
        for name in self.names:
            future, sent = self.watching.get(name, (None, now))
            if future is None:
                if self.get[name].service_is_ready():
                    self.watching[name] = (self.get[name].call_async(GetState.Request()), now)
                continue
            if not future.done():
                if now - sent > WATCH_TIMEOUT_S:   # (a killed node never answers)
                    self.get[name].remove_pending_request(future)
                    del self.watching[name]
                continue
            del self.watching[name]
            result = future.result()
            if result is not None and result.current_state.id == State.PRIMARY_STATE_UNCONFIGURED:
                self.restarts += 1
                self.get_logger().warning(f'{name} is unconfigured (restarted?): '
                                          'configuring and activating it again')
                self.plan = [(Transition.TRANSITION_CONFIGURE, name),
                             (Transition.TRANSITION_ACTIVATE, name)]
                self.all_active = False
                self.t_step = time.monotonic()
                self.timer.reset()
                return


def _label(transition: int) -> str:
    return {Transition.TRANSITION_CONFIGURE: 'configure',
            Transition.TRANSITION_ACTIVATE: 'activate'}.get(transition, str(transition))


def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(LifecycleManager, 'kite_lifecycle_manager', args))


if __name__ == '__main__':
    main()

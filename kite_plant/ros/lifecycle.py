"""Managed (lifecycle) nodes: the plant, the controller and the monitor.

A :class:`ManagedNode` declares and checks its parameters when it is built (a bad one
ends the process with one line naming it, as before), builds what is expensive in
``on_configure`` (the controller's NLP and its compiled functions), and works only
while active: ``on_activate`` starts it, ``on_deactivate`` stops it answering (the plant
holds its simulation, the controller stops answering states, the monitor stops
gating), ``on_activate`` again resumes; ``shutdown`` ends it from any state.

``autostart`` (default true) takes a node started alone through configure and activate
itself, so ``ros2 run kite_towing plant_node`` still flies; ``kite-run`` and
``launch/kite.launch.py`` set it false and let ``lifecycle_manager`` drive the
transitions in the loop's order (:mod:`kite_control.nodes.lifecycle_manager`).
"""

from __future__ import annotations

import time

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from kite_plant.ros.runner import SETTINGS_ERRORS

SUCCESS = TransitionCallbackReturn.SUCCESS
FAILURE = TransitionCallbackReturn.FAILURE


class ManagedNode(LifecycleNode):
    """A lifecycle node of the suite. Subclasses implement :meth:`configure`,
    :meth:`activate` and :meth:`deactivate`, call :meth:`autostart_if_asked` at the end
    of their ``__init__``, and check :attr:`active` in their callbacks. ``cleanup`` is
    refused (a node is configured anew by starting it again)."""

    def __init__(self, name: str, **node_kwargs) -> None:
        super().__init__(name, **node_kwargs)
        self.active = False
        self.configured = False
        self.activations = 0
        self.configure_s = 0.0
        self._configure_error: BaseException | None = None
        self.autostart = bool(self.declare_parameter(
            'autostart', True, ParameterDescriptor(
                description='configure and activate at start (false: wait for '
                            'lifecycle_manager or a change_state request)',
                read_only=True)).value)

    # --- what a node does in each transition --------------------------------------
    def configure(self) -> None:
        """Build what the node needs to work; raise a settings error if it cannot."""

    def activate(self) -> None:
        """Start (or resume) working."""

    def deactivate(self) -> None:
        """Stop working until activated again."""

    # --- the lifecycle callbacks ----------------------------------------------------
    def autostart_if_asked(self) -> None:
        """With ``autostart``: configure and activate now; a configure error is raised
        (the node's process then ends with one line naming it)."""
        if not self.autostart:
            self.get_logger().info('unconfigured; waiting for the lifecycle manager')
            return
        if self.trigger_configure() != SUCCESS:
            raise self._configure_error or RuntimeError('configure failed')
        self.trigger_activate()

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        t0 = time.monotonic()
        try:
            self.configure()
        except SETTINGS_ERRORS as err:
            self._configure_error = err
            self.get_logger().error(f'configure failed: {err}')
            return FAILURE
        self.configure_s = time.monotonic() - t0
        self.configured = True
        self.get_logger().info(f'configured in {self.configure_s:.2f} s')
        return SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = True
        self.activations += 1
        self.activate()
        self.get_logger().info('active' if self.activations == 1 else 'active again')
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self.deactivate()
        self.get_logger().info('inactive')
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        # What configure built (publishers, subscriptions, the controller's compiled
        # NLP) is not torn down piecemeal: a node is reconfigured by starting it again.
        self.get_logger().warning('cleanup is not supported: shut the node down and start '
                                  'it again to configure it anew')
        return FAILURE

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        return SUCCESS

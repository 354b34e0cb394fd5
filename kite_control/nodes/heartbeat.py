"""The controller's heartbeat while it solves (:mod:`kite_plant.heartbeat`).

A daemon thread publishes, every ``HEARTBEAT_PERIOD_S``, a DiagnosticArray stamped with
the state being solved on ``/kite/controller/heartbeat`` (signed as the controller when
the run authenticates). CasADi releases the GIL in IPOPT, so the beats go out during a
solve; the thread owns its publisher (rclpy publishers are used from one thread each).
"""

from __future__ import annotations

import threading

from builtin_interfaces.msg import Time
from rclpy.node import Node

from kite_plant import topics
from kite_plant.auth import Authenticator
from kite_plant.heartbeat import HEARTBEAT_PERIOD_S
from kite_plant.ros import messages
from kite_plant.ros.qos import CONTROL_QOS
from kite_plant.ros.runner import table_publisher


class Heartbeat:
    """``working(stamp)`` before a solve, ``idle()`` after it."""

    def __init__(self, node: Node, auth: Authenticator | None) -> None:
        self._pub = table_publisher(node, topics.CONTROLLER_HEARTBEAT, CONTROL_QOS)
        self._auth = auth
        self._stamp: Time | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.beats = 0
        self._thread = threading.Thread(target=self._run, name='heartbeat', daemon=True)
        self._thread.start()

    def working(self, stamp: Time) -> None:
        self._stamp = stamp
        self._wake.set()

    def idle(self) -> None:
        self._stamp = None

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait()
            if self._stop.wait(HEARTBEAT_PERIOD_S):
                return
            stamp = self._stamp
            if stamp is None:
                self._wake.clear()
                continue
            msg = messages.status_array(stamp, 'kite_nmpc: heartbeat', 'OK', 'solving',
                                        {'beat': self.beats})
            try:
                self._pub.publish(messages.sign_status(msg, self._auth, 'controller',
                                                       self._pub.topic_name))
                self.beats += 1
            except Exception:   # the context is shutting down: no more beats
                return

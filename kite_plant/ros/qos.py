"""The QoS profiles of the node suite (one place; imports rclpy's QoS types only).

- :data:`SAMPLE_QOS`: every per-sample publisher (state, position, wind, thrust, the
  status topics, the commands). Reliable and **transient-local** with a history of
  :data:`HISTORY_DEPTH` messages, so a subscriber that joins late and asks for the
  history (the recorder, restarted after a crash) gets what it missed.
- :data:`CONTROL_QOS`: what the controller, monitor and plant subscribe with. Reliable
  and volatile: a restarted controller must answer the newest state, never a backlog
  of old ones (a volatile subscription gets no history from a transient-local
  publisher).
- :data:`RECORDER_QOS`: the recorder's subscriptions: reliable, transient-local, as deep
  as the publishers' history.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: Samples each per-sample publisher keeps for late joiners: 1000 samples are 300 s at
#: Ts = 0.3 s, longer than a recorder restart takes (about 5 s) and than a study run.
HISTORY_DEPTH = 1000

SAMPLE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=HISTORY_DEPTH,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)

CONTROL_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)

RECORDER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=HISTORY_DEPTH,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)

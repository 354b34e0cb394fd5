"""The topic table of the node suite (names, types, meaning). ROS-free.

- ``/clock`` (rosgraph_msgs/msg/Clock), plant in lock-step: simulation time t_k.
- ``/kite/state`` (sensor_msgs/msg/JointState), plant: t_k; name [theta, phi, psi],
  position [rad] (measured).
- ``/kite/position`` (geometry_msgs/msg/PointStamped), plant: t_k; kite position [m] in
  frame ``ship``: x downwind, y crosswind, z up (z = height h).
- ``/kite/wind`` (geometry_msgs/msg/Vector3Stamped), plant: t_k; x = wind speed at the
  boat v0 [m/s].
- ``/kite/thrust`` (geometry_msgs/msg/WrenchStamped), plant: t_k, when u_k is applied;
  force.x = tether thrust T_F [N].
- ``/kite/plant/status`` (diagnostic_msgs/msg/DiagnosticArray), plant: t_k, per applied
  sample: applied input, command source, latency.
- ``/kite/steering_cmd`` (sensor_msgs/msg/JointState), controller (the monitor when it
  gates): stamp = stamp of the state answered; name [steering], position [u].
- ``/kite/controller/status`` (diagnostic_msgs/msg/DiagnosticArray), controller: stamp =
  state answered; IPOPT status, iterations, solve time, predicted min height.
- ``/kite/controller/heartbeat`` (diagnostic_msgs/msg/DiagnosticArray), controller: stamp
  = state being solved; every 0.2 s while it solves (lock-step waits while it beats).
- ``/kite/nmpc/steering_cmd`` (sensor_msgs/msg/JointState), controller with the monitor
  gating: the controller's command, remapped, before the monitor.
- ``/kite/monitor/status`` (diagnostic_msgs/msg/DiagnosticArray), monitor: stamp = state
  decided; height, worst-case prediction, override.
- ``/diagnostics`` (diagnostic_msgs/msg/DiagnosticArray), monitor: 1 Hz and on every
  level change (OK, WARN, ERROR, STALE).
"""

from __future__ import annotations

CLOCK = '/clock'
STATE = '/kite/state'
POSITION = '/kite/position'
WIND = '/kite/wind'
THRUST = '/kite/thrust'
PLANT_STATUS = '/kite/plant/status'
STEERING_CMD = '/kite/steering_cmd'
CONTROLLER_STATUS = '/kite/controller/status'
CONTROLLER_HEARTBEAT = '/kite/controller/heartbeat'
NMPC_COMMAND = '/kite/nmpc/steering_cmd'
MONITOR_STATUS = '/kite/monitor/status'
DIAGNOSTICS = '/diagnostics'

#: topic -> ROS 2 message type name
TOPIC_TYPES: dict[str, str] = {
    CLOCK: 'rosgraph_msgs/msg/Clock',
    STATE: 'sensor_msgs/msg/JointState',
    POSITION: 'geometry_msgs/msg/PointStamped',
    WIND: 'geometry_msgs/msg/Vector3Stamped',
    THRUST: 'geometry_msgs/msg/WrenchStamped',
    PLANT_STATUS: 'diagnostic_msgs/msg/DiagnosticArray',
    STEERING_CMD: 'sensor_msgs/msg/JointState',
    CONTROLLER_STATUS: 'diagnostic_msgs/msg/DiagnosticArray',
    CONTROLLER_HEARTBEAT: 'diagnostic_msgs/msg/DiagnosticArray',
    NMPC_COMMAND: 'sensor_msgs/msg/JointState',
    MONITOR_STATUS: 'diagnostic_msgs/msg/DiagnosticArray',
    DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
}

#: The topics a closed-loop run records by default (kite-run adds the monitor's).
RECORDED_TOPICS: tuple[str, ...] = (STATE, POSITION, WIND, THRUST, PLANT_STATUS,
                                    STEERING_CMD, CONTROLLER_STATUS)

MONITOR_TOPICS: tuple[str, ...] = (MONITOR_STATUS, DIAGNOSTICS)

#: Who signs what (kite_plant.auth): topic -> role, with the monitor gating (its command
#: on /kite/steering_cmd, the controller's remapped to /kite/nmpc/steering_cmd) ...
SIGNERS_GATED: dict[str, str] = {STATE: 'plant', STEERING_CMD: 'monitor',
                                 NMPC_COMMAND: 'controller', CONTROLLER_STATUS: 'controller'}
#: ... and without it (the controller's command goes straight to the plant).
SIGNERS_DIRECT: dict[str, str] = {STATE: 'plant', STEERING_CMD: 'controller',
                                  CONTROLLER_STATUS: 'controller'}
#: A recorder with the run's key writes a message that fails its topic's check to
#: ``<topic>`` + this suffix, so nothing is lost and the topic itself stays authentic.
REFUSED_SUFFIX = '/refused'

STATE_JOINTS = ('theta', 'phi', 'psi')
STEERING_JOINT = 'steering'
SHIP_FRAME = 'ship'

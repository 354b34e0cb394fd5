"""The topic table of the node suite (names, types, meaning). ROS-free.

| topic | type | publisher | content |
|---|---|---|---|
| /clock | rosgraph_msgs/msg/Clock | plant (lock-step) | simulation time t_k |
| /kite/state | sensor_msgs/msg/JointState | plant | t_k; name [theta, phi, psi], position [rad] (measured) |
| /kite/position | geometry_msgs/msg/PointStamped | plant | t_k; kite position [m] in frame ``ship``: x downwind, y crosswind, z up (z = height h) |
| /kite/wind | geometry_msgs/msg/Vector3Stamped | plant | t_k; x = wind speed at the boat v0 [m/s] |
| /kite/thrust | geometry_msgs/msg/WrenchStamped | plant | t_k, when u_k is applied; force.x = tether thrust T_F [N] |
| /kite/plant/status | diagnostic_msgs/msg/DiagnosticArray | plant | t_k, per applied sample: applied input, command source, latency |
| /kite/steering_cmd | sensor_msgs/msg/JointState | controller | stamp = stamp of the state answered; name [steering], position [u] |
| /kite/controller/status | diagnostic_msgs/msg/DiagnosticArray | controller | stamp = state answered; IPOPT status, iterations, solve time, predicted min height |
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
}

#: The topics a closed-loop run records by default.
RECORDED_TOPICS: tuple[str, ...] = (STATE, POSITION, WIND, THRUST, PLANT_STATUS,
                                    STEERING_CMD, CONTROLLER_STATUS)

STATE_JOINTS = ('theta', 'phi', 'psi')
STEERING_JOINT = 'steering'
SHIP_FRAME = 'ship'

"""The topic table of the node suite (names, types, meaning). ROS-free.

The names are those of a loop without a namespace. The nodes create them relative
(:func:`relative`), so ``kite-run --namespace boat1`` (or ``-r __ns:=/boat1``) puts a
whole loop under ``/boat1`` (``/boat1/kite/state``, ``/boat1/clock``, ...).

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
- ``/kite/estimate`` (diagnostic_msgs/msg/DiagnosticArray), estimator (``kite-run
  --estimator on``): stamp = state folded in; state, E0, c_tilde, v0, covariance, NIS.
- ``/diagnostics`` (diagnostic_msgs/msg/DiagnosticArray), monitor: 1 Hz and on every
  level change (OK, WARN, ERROR, STALE).
"""

from __future__ import annotations

import re

from kite_plant.params import SettingsError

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
ESTIMATE = '/kite/estimate'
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
    ESTIMATE: 'diagnostic_msgs/msg/DiagnosticArray',
    DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
}

#: The topics a closed-loop run records by default (kite-run adds the monitor's).
RECORDED_TOPICS: tuple[str, ...] = (STATE, POSITION, WIND, THRUST, PLANT_STATUS,
                                    STEERING_CMD, CONTROLLER_STATUS)

MONITOR_TOPICS: tuple[str, ...] = (MONITOR_STATUS, DIAGNOSTICS)

#: Who signs what (kite_plant.auth): topic -> role, with the monitor gating (its command
#: on /kite/steering_cmd, the controller's remapped to /kite/nmpc/steering_cmd) ...
SIGNERS_GATED: dict[str, str] = {STATE: 'plant', STEERING_CMD: 'monitor',
                                 NMPC_COMMAND: 'controller', CONTROLLER_STATUS: 'controller',
                                 PLANT_STATUS: 'plant', ESTIMATE: 'estimator'}
#: ... and without it (the controller's command goes straight to the plant).
SIGNERS_DIRECT: dict[str, str] = {STATE: 'plant', STEERING_CMD: 'controller',
                                  CONTROLLER_STATUS: 'controller', PLANT_STATUS: 'plant',
                                  ESTIMATE: 'estimator'}
#: A recorder with the run's key writes a message that fails its topic's check to
#: ``<topic>`` + this suffix, so nothing is lost and the topic itself stays authentic.
REFUSED_SUFFIX = '/refused'

#: A ROS namespace as kite-run takes it: name tokens (a letter first, then letters,
#: digits, '_') joined by '/', e.g. ``boat1`` or ``fleet/boat1``.
NAMESPACE_PATTERN = re.compile(r'[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*')


def check_namespace(value: object, field: str = 'namespace') -> str:
    """``value`` as a namespace without slashes at its ends ('' = none), or
    SettingsError naming ``field``; a leading '/' is accepted (``/boat1``)."""
    if not isinstance(value, str):
        raise SettingsError(field, value, "a ROS namespace such as 'boat1'")
    ns = value[1:] if value.startswith('/') else value
    if ns and not NAMESPACE_PATTERN.fullmatch(ns):
        raise SettingsError(field, value, "a ROS namespace: tokens of letters, digits and "
                                          "'_' (a letter first) joined by '/', e.g. "
                                          "'boat1' or 'fleet/boat1'")
    return ns


def relative(topic: str) -> str:
    """The name a node creates ``topic`` under: relative, so the node's namespace
    prefixes it (``/kite/state`` -> ``kite/state``, under ``/boat1`` the topic
    ``/boat1/kite/state``). ``/clock`` stays absolute (rclpy's time source subscribes to
    it so): a namespaced loop remaps it, see :func:`clock_remapping`."""
    return topic if topic == CLOCK else topic.lstrip('/')


def resolved(topic: str, namespace: str = '') -> str:
    """The full name of a table topic in a loop under ``namespace`` ('' = none):
    ``resolved('/kite/state', 'boat1')`` = ``/boat1/kite/state``; ``/clock`` too."""
    ns = check_namespace(namespace)
    return f'/{ns}{topic}' if ns else topic


def clock_remapping(namespace: str = '') -> tuple[tuple[str, str], ...]:
    """The remapping that gives a loop under ``namespace`` a clock of its own."""
    ns = check_namespace(namespace)
    return ((CLOCK, resolved(CLOCK, ns)),) if ns else ()


def table_name(topic: str, known: object = None) -> str | None:
    """The table name of a full topic name in some loop's namespace
    (``/boat1/kite/state`` -> ``/kite/state``), None when it is none of ``known``'s
    (default: the topic table's) under a valid namespace."""
    known = TOPIC_TYPES if known is None else known
    if topic in known:
        return topic
    for name in known:
        ns = topic[1:-len(name)] if topic.endswith(name) and topic.startswith('/') else ''
        if ns and NAMESPACE_PATTERN.fullmatch(ns):
            return name
    return None


def bag_namespace(names: object) -> str:
    """The namespace of the loop recorded in a bag of topic ``names``: the prefix of its
    ``.../kite/state`` ('' when it is ``/kite/state`` or absent)."""
    for name in names:
        if isinstance(name, str) and name.endswith(STATE) and name != STATE:
            return name[1:-len(STATE)]
    return ''


STATE_JOINTS = ('theta', 'phi', 'psi')
STEERING_JOINT = 'steering'
SHIP_FRAME = 'ship'

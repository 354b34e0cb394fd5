"""Conversions between the core's values and the standard ROS 2 messages of the topic
table (:mod:`kite_plant.topics`). Imports message packages, not rclpy."""

from __future__ import annotations

import importlib
import math
import time
from typing import Any, Mapping

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, Vector3Stamped, WrenchStamped
from sensor_msgs.msg import JointState

from kite_plant.auth import FRAME_TAG, STATUS_TAG_KEY, Authenticator, split_frame
from kite_plant.model import state_problem
from kite_plant.status import format_value
from kite_plant.topics import SHIP_FRAME, STATE_JOINTS, STEERING_JOINT

LEVELS = {'OK': DiagnosticStatus.OK, 'WARN': DiagnosticStatus.WARN,
          'ERROR': DiagnosticStatus.ERROR, 'STALE': DiagnosticStatus.STALE}


def message_class(type_name: str):
    """``'sensor_msgs/msg/JointState'`` -> the message class."""
    pkg, sub, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{sub}'), name)


def time_msg(t: float) -> Time:
    """Seconds -> builtin_interfaces/Time (rounded to the nanosecond)."""
    ns = int(round(t * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def stamp_seconds(stamp: Time) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def stamp_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def state_msg(t: float, x) -> JointState:
    msg = JointState()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = SHIP_FRAME
    msg.name = list(STATE_JOINTS)
    msg.position = [float(v) for v in x]
    return msg


def state_from_msg(msg: JointState) -> list[float]:
    """[theta, phi, psi] from a state message, by joint name. Raises ValueError when a
    joint is missing."""
    if list(msg.name) == list(STATE_JOINTS) and len(msg.position) == 3:
        return [float(v) for v in msg.position]
    values = dict(zip(msg.name, msg.position))
    try:
        return [float(values[n]) for n in STATE_JOINTS]
    except KeyError as err:
        raise ValueError(f"state message lacks joint {err.args[0]!r}") from None


def state_or_problem(msg: JointState) -> tuple[list[float] | None, str | None]:
    """(x, None) of a well-formed, physical state message; (x, why) of one that is not
    physical (:func:`kite_plant.model.state_problem`); (None, why) of a malformed one."""
    try:
        x = state_from_msg(msg)
    except ValueError as err:
        return None, str(err)
    return x, state_problem(x)


def position_msg(t: float, x, L: float) -> PointStamped:
    theta, phi = float(x[0]), float(x[1])
    msg = PointStamped()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = SHIP_FRAME
    msg.point.x = L * math.cos(theta)
    msg.point.y = L * math.sin(theta) * math.sin(phi)
    msg.point.z = L * math.sin(theta) * math.cos(phi)
    return msg


def wind_msg(t: float, v0: float) -> Vector3Stamped:
    msg = Vector3Stamped()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = SHIP_FRAME
    msg.vector.x = float(v0)
    return msg


def thrust_msg(t: float, thrust: float) -> WrenchStamped:
    msg = WrenchStamped()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = SHIP_FRAME
    msg.wrench.force.x = float(thrust)
    return msg


def steering_msg(stamp: Time, u: float) -> JointState:
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = [STEERING_JOINT]
    msg.position = [float(u)]
    return msg


def steering_from_msg(msg: JointState) -> float:
    if list(msg.name) == [STEERING_JOINT] and len(msg.position) == 1:
        return float(msg.position[0])
    values = dict(zip(msg.name, msg.position))
    if STEERING_JOINT not in values:
        raise ValueError(f"steering message lacks joint {STEERING_JOINT!r}")
    return float(values[STEERING_JOINT])


def status_array(stamp: Time, name: str, level: str, message: str,
                 values: Mapping[str, Any], hardware_id: str = '') -> DiagnosticArray:
    """A DiagnosticArray with one status; floats are written with full precision."""
    status = DiagnosticStatus()
    status.level = LEVELS[level]
    status.name = name
    status.message = message
    status.hardware_id = hardware_id
    status.values = [KeyValue(key=k, value=format_value(v)) for k, v in values.items()]
    arr = DiagnosticArray()
    arr.header.stamp = stamp
    arr.status = [status]
    return arr


# --- authentication (kite_plant.auth): tags on states, commands and statuses -------------

def _joint_parts(msg: JointState) -> tuple[list[str], list[float]]:
    frame, _ = split_frame(msg.header.frame_id)
    return [frame, *msg.name], list(msg.position)


def sign_joint_state(msg: JointState, auth: Authenticator | None, role: str,
                     topic: str) -> JointState:
    """Put ``role``'s tag over stamp, frame, joint names and positions into the frame id
    (``<frame>|hmac:<tag>``); without an authenticator the message is left as it is."""
    if auth is not None:
        parts, values = _joint_parts(msg)
        tag = auth.tag(role, topic, stamp_ns(msg.header.stamp), parts, values)
        msg.header.frame_id = f"{parts[0]}{FRAME_TAG}{tag}"
    return msg


def joint_state_signed_by(msg: JointState, auth: Authenticator, role: str,
                          topic: str) -> bool:
    """Whether ``msg`` carries a valid tag of ``role`` for ``topic``."""
    _, tag = split_frame(msg.header.frame_id)
    parts, values = _joint_parts(msg)
    return auth.verify(tag, role, topic, stamp_ns(msg.header.stamp), parts, values)


def signed_by(msg: JointState | DiagnosticArray, auth: Authenticator | None, role: str,
              topic: str) -> bool:
    """Whether ``msg`` carries a valid tag of ``role`` for ``topic`` (True without an
    authenticator: the run does not authenticate)."""
    if auth is None:
        return True
    if isinstance(msg, DiagnosticArray):
        return status_signed_by(msg, auth, role, topic)
    return joint_state_signed_by(msg, auth, role, topic)


def _status_parts(arr: DiagnosticArray) -> list[str]:
    parts = []
    for s in arr.status:
        parts += [s.name, str(int.from_bytes(s.level, 'little') if isinstance(s.level, bytes)
                              else int(s.level)), s.message, s.hardware_id]
        parts += [f"{kv.key}={kv.value}" for kv in s.values if kv.key != STATUS_TAG_KEY]
    return parts


def sign_status(arr: DiagnosticArray, auth: Authenticator | None, role: str,
                topic: str) -> DiagnosticArray:
    """Append ``role``'s tag (key ``hmac``) to the first status's values."""
    if auth is not None and arr.status:
        tag = auth.tag(role, topic, stamp_ns(arr.header.stamp), _status_parts(arr))
        arr.status[0].values.append(KeyValue(key=STATUS_TAG_KEY, value=tag))
    return arr


def status_signed_by(arr: DiagnosticArray, auth: Authenticator, role: str,
                     topic: str) -> bool:
    if not arr.status:
        return False
    tags = [kv.value for kv in arr.status[0].values if kv.key == STATUS_TAG_KEY]
    return len(tags) == 1 and auth.verify(tags[0], role, topic, stamp_ns(arr.header.stamp),
                                          _status_parts(arr))


def guard_status(t: float, name: str, guard) -> tuple[str, DiagnosticArray]:
    """A :class:`kite_plant.guard.InputGuard`'s state as a /diagnostics message stamped
    ``t`` [s] (the run's time): (level, message)."""
    level, text = guard.diagnostic(time.monotonic())
    return level, status_array(time_msg(t), name, level, text, guard.values(),
                               hardware_id='kite')

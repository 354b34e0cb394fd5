"""Declaring validated ROS parameters and running a node's main loop.

Shared by the nodes of this package; the only rclpy-dependent helpers besides the nodes.
"""

from __future__ import annotations

import sys
from typing import Callable, Sequence

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterUninitializedException)
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from kite_plant.params import SettingsError


def declare_float(node: Node, name: str, default: float, low: float, high: float,
                  description: str) -> float:
    """Declare a double parameter with a FloatingPointRange; return its value."""
    desc = ParameterDescriptor(
        description=description,
        floating_point_range=[FloatingPointRange(from_value=float(low), to_value=float(high))])
    value = node.declare_parameter(name, float(default), desc).value
    return float(value)


def declare_int(node: Node, name: str, default: int, low: int, high: int,
                description: str) -> int:
    desc = ParameterDescriptor(
        description=description,
        integer_range=[IntegerRange(from_value=int(low), to_value=int(high), step=1)])
    return int(node.declare_parameter(name, int(default), desc).value)


def declare_choice(node: Node, name: str, default: str, choices: Sequence[str],
                   description: str) -> str:
    value = node.declare_parameter(
        name, default, ParameterDescriptor(description=f"{description} ({', '.join(choices)})")
    ).value
    if value not in choices:
        raise SettingsError(name, value, f"one of {list(choices)}")
    return str(value)


def declare_string(node: Node, name: str, default: str, description: str) -> str:
    return str(node.declare_parameter(name, default,
                                      ParameterDescriptor(description=description)).value)


def declare_floats(node: Node, name: str, default: Sequence[float], description: str,
                   length: int | None = None) -> list[float]:
    value = node.declare_parameter(name, [float(v) for v in default],
                                   ParameterDescriptor(description=description)).value
    value = [float(v) for v in value]
    if length is not None and len(value) != length:
        raise SettingsError(name, value, f"a list of {length} numbers")
    return value


def run_node(make_node: Callable[[], Node], name: str, args: list[str] | None = None) -> int:
    """init, build the node, spin until shutdown or until the node sets ``finished``;
    a bad parameter or setting ends the process with one line naming it (exit 2).
    The exit status is the node's ``exit_code`` otherwise."""
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = make_node()
        while rclpy.ok() and not getattr(node, 'finished', False):
            rclpy.spin_once(node, timeout_sec=0.1)
    except (SettingsError, InvalidParameterValueException, InvalidParameterTypeException,
            ParameterUninitializedException) as err:
        print(f"{name}: {err}", file=sys.stderr, flush=True)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            close = getattr(node, 'close', None)
            if close is not None:
                close()
            code = code or int(getattr(node, 'exit_code', 0))
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code

"""How the status topics carry their figures (ROS-free): each figure is a KeyValue
string of a DiagnosticStatus, written by the nodes (:mod:`kite_plant.ros.messages`) and
read back from bags (:mod:`kite_control.bags.reader`) with the same two functions.

Floats are written with full precision (``repr``), booleans as ``true`` / ``false``; an
authentication tag (key ``hmac``, :mod:`kite_plant.auth`) is not a figure.
"""

from __future__ import annotations

from typing import Any

from kite_plant.auth import STATUS_TAG_KEY


def format_value(value: Any) -> str:
    """A figure as its KeyValue string."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(value)
    return str(value)


def parse_value(text: str) -> Any:
    """Inverse of the status formatting: 'true'/'false' -> bool, numbers -> int/float."""
    if text == 'true':
        return True
    if text == 'false':
        return False
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def status_values(status) -> dict[str, Any]:
    """Key/values of a DiagnosticStatus (parsed; an authentication tag left out)."""
    return {kv.key: parse_value(kv.value) for kv in status.values if kv.key != STATUS_TAG_KEY}

"""Validated physical parameters of the towing kite (SPEC section 1, Table 1).

Angles are in radians inside the code; ``beta`` is given here in radians too.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping


class SettingsError(ValueError):
    """A setting is missing, of the wrong type, or outside its allowed range.

    The message names the field, the value and the allowed range.
    """

    def __init__(self, field: str, value: Any, allowed: str) -> None:
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field} = {value!r} is invalid: allowed {allowed}")


def check_real(field: str, value: Any, low: float, high: float,
               low_open: bool = False, high_open: bool = False) -> float:
    """Return ``value`` as float if it is a finite real number within the range.

    Raises SettingsError naming the field and the range otherwise.
    """
    lo = '(' if low_open else '['
    hi = ')' if high_open else ']'
    allowed = f"a real number in {lo}{low:g}, {high:g}{hi}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SettingsError(field, value, allowed)
    v = float(value)
    if not math.isfinite(v):
        raise SettingsError(field, value, allowed)
    if v < low or v > high or (low_open and v == low) or (high_open and v == high):
        raise SettingsError(field, value, allowed)
    return v


def check_int(field: str, value: Any, low: int, high: int) -> int:
    """Return ``value`` as int if it is an integer within [low, high]."""
    allowed = f"an integer in [{low}, {high}]"
    if isinstance(value, bool) or not isinstance(value, int) and not (
            isinstance(value, float) and value.is_integer()):
        raise SettingsError(field, value, allowed)
    v = int(value)
    if v < low or v > high:
        raise SettingsError(field, value, allowed)
    return v


#: The largest seed accepted (the nodes' integer parameter ranges).
SEED_MAX = 2 ** 31 - 1


#: Physical ranges accepted for each parameter: (low, high, low_open).
PARAMETER_RANGES: dict[str, tuple[float, float, bool]] = {
    'L': (1.0, 5000.0, False),          # tether length [m]
    'A': (0.1, 5000.0, False),          # kite area [m^2]
    'h_min': (0.0, 5000.0, False),      # minimum height [m]
    'rho': (0.01, 2.0, False),          # air density [kg/m^3]
    'beta': (-math.pi / 2, math.pi / 2, False),  # wind-to-ship angle [rad]
    'v0': (0.0, 60.0, True),            # wind speed at the boat [m/s]
    'c_tilde': (0.0, 1.0, False),       # steering loss coefficient [-]
    'E0': (0.5, 30.0, False),           # glide ratio without steering [-]
    'u_max': (0.0, 100.0, True),        # steering bound |u| <= u_max [-]
}


@dataclass(frozen=True)
class KiteParameters:
    """Kite, tether and wind parameters (SPEC Table 1 defaults).

    L [m], A [m^2], h_min [m], rho [kg/m^3], beta [rad], v0 [m/s],
    c_tilde [-], E0 [-], u_max [-] (input bounds are [-u_max, u_max]).
    """

    L: float = 400.0
    A: float = 300.0
    h_min: float = 100.0
    rho: float = 1.0
    beta: float = 0.0
    v0: float = 10.0
    c_tilde: float = 0.028
    E0: float = 5.0
    u_max: float = 10.0

    def __post_init__(self) -> None:
        for name, (low, high, low_open) in PARAMETER_RANGES.items():
            value = check_real(name, getattr(self, name), low, high, low_open=low_open)
            object.__setattr__(self, name, value)
        # E0 - c_tilde * u^2 may turn negative at full deflection (E0 = 3, c_tilde = 0.04
        # does, at |u| > 8.7): the published study's grid contains that case, so it is
        # allowed; the optimiser avoids such inputs since they cost thrust.

    def replace(self, **changes: float) -> 'KiteParameters':
        """Return a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = '') -> 'KiteParameters':
        """Build from a mapping (e.g. YAML); unknown keys are refused by name."""
        known = {f.name for f in dataclasses.fields(cls)}
        prefix = f"{where}." if where else ''
        for key in data:
            if key not in known:
                raise SettingsError(f"{prefix}{key}", data[key],
                                    f"one of the fields {sorted(known)}")
        try:
            return cls(**dict(data))
        except SettingsError as err:
            raise SettingsError(prefix + err.field, err.value, err.allowed) from None

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


#: The plant's default parameters (SPEC Table 1): the one source of h_min's, L's and
#: u_max's defaults for the plant, the controllers and the monitor.
DEFAULTS = KiteParameters()
#: Sample time of the evaluation protocol [s] (SPEC section 2): the plant's, the designs'
#: and the monitor's default; ``kite-run`` refuses a design whose Ts differs from the
#: plant's.
TS_DEFAULT = 0.3
#: Range of a sample time [s] (plant, monitor, designs).
TS_RANGE = (0.01, 10.0)
#: The published scenario tree's box (SPEC section 3): the uncertain parameters' (low,
#: high). The monitor's default box; ``kite-run`` gives the monitor its design's box.
UNCERTAINTY_BOX: dict[str, tuple[float, float]] = {
    'E0': (3.0, 7.0), 'c_tilde': (0.005, 0.04), 'v0': (5.0, 15.0)}

"""IPOPT's own option list, and the check of a design's ``solver.ipopt`` options against it.

The list comes from IPOPT itself, once per process: a one-variable NLP solved with
``print_options_documentation`` (doxygen mode, advanced options included) prints every
option with its type, its range or its allowed strings. casadi prints IPOPT's output
through Python's ``sys.stdout`` (some builds write to file descriptor 1 directly), so
both are captured. The parsed list is kept for the process (about 20 ms to build).
ROS-free.
"""

from __future__ import annotations

import contextlib
import difflib
import functools
import io
import math
import os
import re
import sys
import tempfile
from dataclasses import dataclass
from typing import Any, Mapping

from kite_plant.params import SettingsError

OPTION_TYPES = ('real', 'integer', 'string')
_BLOCK = re.compile(r'^\\anchor OPT_', re.MULTILINE)
_TYPE = re.compile(r'this (real|integer|string) option')
_RANGE = re.compile(r'The valid range for this \w+ option is (.*?) and its default')
_BOUND = re.compile(r'^(?:(\S+) (<|&le;) )?(\w+)(?: (<|&le;) (\S+))?$')
_VALUE = re.compile(r'^ - (\S+?):', re.MULTILINE)


@dataclass(frozen=True)
class IpoptOption:
    """One IPOPT option: ``kind`` real / integer / string; numeric bounds (None: none;
    ``*_strict``: the bound itself is excluded); ``values``: the allowed strings (None:
    any string)."""

    name: str
    kind: str
    low: float | None = None
    high: float | None = None
    low_strict: bool = False
    high_strict: bool = False
    values: tuple[str, ...] | None = None

    def allowed(self) -> str:
        if self.kind == 'string':
            if self.values is None:
                return 'a string'
            return f"one of the strings {list(self.values)}"
        what = 'a real number' if self.kind == 'real' else 'an integer'
        if self.low is None and self.high is None:
            return what
        lo = '-inf' if self.low is None else f'{self.low:g}'
        hi = '+inf' if self.high is None else f'{self.high:g}'
        lb = '(' if self.low is None or self.low_strict else '['
        hb = ')' if self.high is None or self.high_strict else ']'
        return f"{what} in {lb}{lo}, {hi}{hb}"

    def check(self, field: str, value: Any) -> Any:
        """The value as IPOPT takes it; raises SettingsError naming ``field``."""
        if self.kind == 'string':
            return self._check_string(field, value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            hint = (' (YAML reads 1e-8 as text: write 1.0e-8)'
                    if self.kind == 'real' and _looks_numeric(value) else '')
            raise SettingsError(field, value, self.allowed() + hint)
        if self.kind == 'integer':
            if isinstance(value, float) and not value.is_integer():
                raise SettingsError(field, value, self.allowed())
            value = int(value)
        elif not math.isfinite(value):
            raise SettingsError(field, value, self.allowed())
        if not self._within(float(value)):
            raise SettingsError(field, value, self.allowed())
        return value

    def _within(self, v: float) -> bool:
        if self.low is not None and (v < self.low or (self.low_strict and v == self.low)):
            return False
        return not (self.high is not None
                    and (v > self.high or (self.high_strict and v == self.high)))

    def _check_string(self, field: str, value: Any) -> str:
        if isinstance(value, bool) and self.values is not None and \
                {'yes', 'no'} <= set(self.values):
            return 'yes' if value else 'no'   # YAML reads yes / no as booleans
        if not isinstance(value, str):
            raise SettingsError(field, value, self.allowed())
        if self.values is not None and value.lower() not in self.values:
            raise SettingsError(field, value, self.allowed())
        return value


def _looks_numeric(value: Any) -> bool:
    try:
        return isinstance(value, str) and math.isfinite(float(value))
    except ValueError:
        return False


def _number(text: str) -> float:
    """IPOPT's doxygen numbers: ``0.5``, ``10<sup>-08</sup>``, ``-10<sup>+19</sup>``."""
    m = re.fullmatch(r'([-+]?)(\d+)<sup>([-+]?\d+)</sup>', text)
    if m:
        sign = -1.0 if m.group(1) == '-' else 1.0
        return sign * float(m.group(2)) ** int(m.group(3))
    return float(text)


def _parse_block(block: str) -> IpoptOption | None:
    name = block.split('\n', 1)[0].strip()
    kind = _TYPE.search(block)
    if not name or kind is None:
        return None
    if kind.group(1) == 'string':
        values = tuple(v.lower() for v in _VALUE.findall(block.split('Possible values:', 1)[-1]))
        if 'Possible values:' not in block or '*' in values or not values:
            return IpoptOption(name, 'string')
        return IpoptOption(name, 'string', values=values)
    rng = _RANGE.search(block)
    text = rng.group(1).strip() if rng else 'unrestricted'
    m = _BOUND.match(text)
    if text == 'unrestricted' or m is None:
        return IpoptOption(name, kind.group(1))
    lo, lop, _, hop, hi = m.groups()
    return IpoptOption(name, kind.group(1),
                       low=None if lo is None else _number(lo),
                       high=None if hi is None else _number(hi),
                       low_strict=lop == '<', high_strict=hop == '<')


def parse_documentation(text: str) -> dict[str, IpoptOption]:
    """IPOPT's doxygen option documentation -> name -> IpoptOption."""
    options = {}
    for block in _BLOCK.split(text)[1:]:
        option = _parse_block(block)
        if option is not None:
            options[option.name] = option
    return options


def _documentation() -> str:
    """IPOPT's option documentation, printed by IPOPT itself (stdout captured)."""
    import casadi as ca
    x = ca.SX.sym('x')
    opts = {'ipopt.print_options_documentation': 'yes', 'ipopt.print_options_mode': 'doxygen',
            'ipopt.print_advanced_options': 'yes', 'ipopt.print_level': 3,
            'ipopt.max_iter': 0, 'ipopt.sb': 'yes', 'print_time': False}
    buf = io.StringIO()
    sys.stdout.flush()
    saved = os.dup(1)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 1)
        try:
            with contextlib.redirect_stdout(buf):
                ca.nlpsol('ipopt_options', 'ipopt', {'x': x, 'f': x * x}, opts)(x0=0.0)
        finally:
            os.dup2(saved, 1)
            os.close(saved)
        tmp.seek(0)
        return buf.getvalue() + tmp.read().decode('utf-8', 'replace')


@functools.cache
def ipopt_option_list() -> dict[str, IpoptOption]:
    """Every option of the IPOPT casadi is linked with (built once per process)."""
    options = parse_documentation(_documentation())
    if not options:
        raise RuntimeError('IPOPT printed no option documentation')
    return options


def closest_names(name: str, n: int = 3) -> list[str]:
    return difflib.get_close_matches(name, list(ipopt_option_list()), n=n, cutoff=0.6)


def check_ipopt_options(field: str, options: Any) -> dict[str, Any]:
    """``options`` (a design's ``solver.ipopt``) checked against IPOPT's own list: the
    values as IPOPT takes them. Raises SettingsError naming ``field.<option>``."""
    if not isinstance(options, Mapping):
        raise SettingsError(field, options, "a mapping of IPOPT option -> value")
    known = ipopt_option_list()
    checked = {}
    for name, value in options.items():
        option = known.get(name) if isinstance(name, str) else None
        if option is not None:
            checked[name] = option.check(f'{field}.{name}', value)
            continue
        verdict = _probe(name, value) if isinstance(name, str) else 'name'
        if verdict == 'name':
            close = closest_names(str(name))
            hint = f"closest: {', '.join(close)}" if close else \
                "see IPOPT's option list (print_options_documentation)"
            raise SettingsError(f'{field}.{name}', value, f"an IPOPT option name ({hint})")
        if verdict == 'value':
            raise SettingsError(f'{field}.{name}', value,
                                f"a value IPOPT takes for its undocumented option {name}")
        checked[name] = value
    return checked


def _probe(name: str, value: Any) -> str:
    """An option IPOPT registers but does not document (e.g. ``sb``), tried on a tiny
    NLP: ``'ok'``, ``'name'`` (no such option) or ``'value'`` (the value is refused)."""
    if not isinstance(value, (str, int, float)) or isinstance(value, bool):
        return 'value' if re.fullmatch(r'\w+', name) else 'name'
    return _probe_cached(name, type(value).__name__, value)


@functools.lru_cache(maxsize=64)
def _probe_cached(name: str, _type: str, value: Any) -> str:
    import casadi as ca
    x = ca.SX.sym('x')
    opts = {f'ipopt.{name}': value, 'ipopt.print_level': 0, 'ipopt.max_iter': 0,
            'ipopt.sb': 'yes', 'print_time': False}
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            solver = ca.nlpsol('ipopt_probe', 'ipopt', {'x': x, 'f': x * x}, opts)
            solver(x0=0.0)
    except RuntimeError as err:
        return 'name' if 'No such IPOPT option' in str(err) else 'value'
    return 'value' if solver.stats().get('return_status') == 'Invalid_Option' else 'ok'

"""What ``launch/kite.launch.py`` needs (ROS-free): its launch arguments are ``kite-run``'s
options, and its nodes are :func:`kite_control.tools.loop_nodes.loop_nodes` of the
``RunConfig`` those options make, so ``ros2 launch`` and ``kite-run`` start the same
nodes with the same parameters.

What ``ros2 launch`` leaves out of ``kite-run``'s work: choosing a free ROS domain (the
environment's ``ROS_DOMAIN_ID`` is used), stopping the nodes when the plant has finished,
the summary and the plot (``kite-analyze OUT/bag`` makes them from the bag).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from kite_control.tools.loop import RunConfig, validate
from kite_control.tools.loop_nodes import NodeSpec, loop_nodes
from kite_control.tools.run import config_from_args, parser
from kite_plant.auth import write_key

#: kite-run options that are not launch arguments: its own output and the domain choice.
NOT_LAUNCH_ARGUMENTS = ('help', 'json', 'quiet', 'no_plot', 'domain_id')
#: Where a launched loop records when no ``out`` is given.
DEFAULT_OUT = 'runs/launch'


def _flag(action: argparse.Action) -> str:
    return next(s for s in action.option_strings if s.startswith('--'))


def _text(value) -> str:
    if isinstance(value, (tuple, list)):
        return ','.join(f'{v:g}' if isinstance(v, float) else str(v) for v in value)
    return '' if value is None else str(value)


def launch_arguments() -> list[tuple[str, str, str]]:
    """(name, default, description) of every launch argument: kite-run's options with a
    value, named by their ``dest`` (``c_tilde``, ``wind_mean``, ...)."""
    out = []
    for action in parser()._actions:
        if (not action.option_strings or action.dest in NOT_LAUNCH_ARGUMENTS
                or action.nargs == 0):
            continue
        default = DEFAULT_OUT if action.dest == 'out' else _text(action.default)
        out.append((action.dest, default, f'kite-run {_flag(action)}: {action.help or ""}'))
    return out


def kite_run_argv(values: dict[str, str]) -> list[str]:
    """The kite-run command line of launch argument values ('' = kite-run's default)."""
    flags = {a.dest: _flag(a) for a in parser()._actions if a.option_strings}
    argv = []
    for name, value in values.items():
        if name not in flags or name in NOT_LAUNCH_ARGUMENTS:
            raise ValueError(f'{name!r} is not a launch argument of kite.launch.py')
        if value != '':
            argv.append(f'{flags[name]}={value}')   # (a value may start with '-')
    return argv


def launch_config(values: dict[str, str]) -> RunConfig:
    """The run the launch argument values describe, validated as kite-run validates it."""
    cfg = config_from_args(parser().parse_args(kite_run_argv(values)))
    validate(cfg)
    return cfg


def launch_nodes(values: dict[str, str]) -> list[NodeSpec]:
    """The nodes ``kite.launch.py`` starts: kite-run's for the same options, with a key
    file of this launch's own when it authenticates."""
    cfg = launch_config(values)
    key = str(write_key(tempfile.mkdtemp(prefix='kite_key_'))) if cfg.auth == 'hmac' else ''
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    return list(loop_nodes(cfg, Path(cfg.out) / 'bag', key).values())

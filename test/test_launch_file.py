"""launch/kite.launch.py starts what kite-run starts: its arguments are kite-run's options
and its nodes and parameters are kite-run's for the same options. The launch package is
not installable from pip here, so the launch file runs against stand-ins that record the
actions it builds (the launch API it uses: LaunchDescription, DeclareLaunchArgument,
OpaqueFunction, LaunchConfiguration.perform, launch_ros Node)."""

import ast
import importlib.util
import sys
import types
from pathlib import Path

import pytest
import yaml

from kite_control.tools.launch_file import kite_run_argv, launch_arguments
from kite_control.tools.loop import ClosedLoop
from kite_control.tools.run import config_from_args, parser

LAUNCH_FILE = Path(__file__).parents[1] / 'launch' / 'kite.launch.py'


class Recorded:
    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class LaunchConfiguration:
    def __init__(self, name):
        self.name = name

    def perform(self, context):
        return context[self.name]


@pytest.fixture
def launch_module(monkeypatch):
    stubs = {'launch': {'LaunchDescription': Recorded},
             'launch.actions': {'DeclareLaunchArgument': Recorded, 'OpaqueFunction': Recorded},
             'launch.substitutions': {'LaunchConfiguration': LaunchConfiguration},
             'launch_ros': {}, 'launch_ros.actions': {'Node': Recorded}}
    for name, attrs in stubs.items():
        monkeypatch.setitem(sys.modules, name, types.SimpleNamespace(**attrs))
    spec = importlib.util.spec_from_file_location('kite_launch', LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_launch_file_parses():
    ast.parse(LAUNCH_FILE.read_text())


def _normalised(params: dict) -> dict:
    p = dict(params)
    if 'auth_key_file' in p:
        p['auth_key_file'] = bool(p['auth_key_file'])   # each run has its own key
    return p


@pytest.mark.parametrize('options', [
    {'controller': 'multistage_1', 'E0': '3.0', 'c_tilde': '0.04', 'monitor': 'gate',
     'wind_phase': '-1.5'},
    {'controller': 'standard_2', 'clock': 'realtime', 'monitor': 'observe', 'x0': '25,-12,30',
     'wind': 'constant', 'wind_mean': '12', 'turbulence': '0.1', 'seed': '7'},
    {'monitor': 'off', 'auth': 'off', 'duration': '30'},
    {'namespace': 'fleet/boat1', 'monitor': 'gate', 'clock': 'lockstep'},
])
def test_the_launch_file_starts_kite_runs_nodes_with_kite_runs_parameters(
        launch_module, tmp_path, options):
    description = launch_module.generate_launch_description()
    actions = description.args[0]
    declared = [a for a in actions if 'default_value' in a.kwargs]
    assert [(a.args[0], a.kwargs['default_value']) for a in declared] == [
        (n, d) for n, d, _ in launch_arguments()]
    opaque = actions[-1]
    context = {n: d for n, d, _ in launch_arguments()}
    context.update(options, out=str(tmp_path / 'launched'))
    nodes = opaque.kwargs['function'](context)
    # kite-run with the same options
    argv = kite_run_argv({**options, 'out': str(tmp_path / 'kite_run')})
    loop = ClosedLoop(config_from_args(parser().parse_args(argv)))
    try:
        assert [n.kwargs['executable'] for n in nodes] == [s.executable for s in
                                                           loop.nodes.values()]
        for node, (role, path) in zip(nodes, loop.params.items()):
            spec = loop.nodes[role]
            ours = yaml.safe_load(Path(path).read_text())[spec.full_name]
            ours = ours['ros__parameters']
            assert node.kwargs['name'] == spec.name
            assert node.kwargs['namespace'] == (options.get('namespace') or None)
            (launched,) = node.kwargs['parameters']
            if role == 'recorder':
                assert launched['output'] == str((tmp_path / 'launched' / 'bag').resolve())
                launched = {**launched, 'output': ours['output']}
            assert _normalised(launched) == _normalised(ours), role
            assert node.kwargs['package'] == 'kite_towing'
            assert node.kwargs['remappings'] == list(loop.nodes[role].remappings)
        gate = options.get('monitor', 'gate') == 'gate'
        ctrl = next(n for n in nodes if n.kwargs['executable'] == 'nmpc_node')
        assert (('kite/steering_cmd', 'kite/nmpc/steering_cmd') in ctrl.kwargs['remappings']
                ) == gate
        ns = options.get('namespace')
        for node in nodes:   # a namespaced loop has a clock of its own
            assert (('/clock', f'/{ns}/clock') in node.kwargs['remappings']) == bool(ns)
        recorder = next(n for n in nodes if n.kwargs['executable'] == 'recorder_node')
        recorded = recorder.kwargs['parameters'][0]['topics']
        assert (f'/{ns}/kite/state' if ns else '/kite/state') in recorded
        assert ('monitor_node' in [n.kwargs['executable'] for n in nodes]) == (
            options.get('monitor') != 'off')
    finally:
        loop.drop_key()


def test_a_bad_launch_argument_is_refused_by_name(launch_module):
    context = {n: d for n, d, _ in launch_arguments()}
    context['E0'] = '99'
    opaque = launch_module.generate_launch_description().args[0][-1]
    with pytest.raises(Exception, match='E0'):
        opaque.kwargs['function'](context)
    with pytest.raises(ValueError, match='json'):
        kite_run_argv({'json': 'true'})

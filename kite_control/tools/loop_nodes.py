"""One description of a closed loop's nodes (ROS-free): which executables, under which
node names, with which parameters and remappings. ``kite-run`` writes it to
``OUT/params/*.yaml`` and starts the processes itself; ``launch/kite.launch.py`` turns the
same description into ``launch_ros`` actions, so the two cannot drift.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from kite_control.design.settings import load_controller_settings
from kite_plant import topics
from kite_plant.params import UNCERTAINTY_BOX, KiteParameters

if TYPE_CHECKING:   # (loop imports this module)
    from kite_control.tools.loop import RunConfig

#: The loop's roles in start order (the recorder first, the lifecycle manager last), each
#: with its executable, node name and parameter file name.
ROLES = {'recorder': ('recorder_node', 'kite_recorder', 'recorder.yaml'),
         'monitor': ('monitor_node', 'kite_monitor', 'monitor.yaml'),
         'estimator': ('estimator_node', 'kite_estimator', 'estimator.yaml'),
         'controller': ('nmpc_node', 'kite_nmpc', 'nmpc.yaml'),
         'plant': ('plant_node', 'kite_plant', 'plant.yaml'),
         'manager': ('lifecycle_manager', 'kite_lifecycle_manager', 'manager.yaml')}
#: The managed (lifecycle) roles, in the order the manager configures and activates them:
#: the plant last, since its activation starts the flight.
MANAGED = ('monitor', 'estimator', 'controller', 'plant')


@dataclass(frozen=True)
class NodeSpec:
    """One node of the loop: its ``role``, ``executable`` (of package kite_towing), node
    ``name``, ``parameters`` and topic ``remappings`` (from, to)."""

    role: str
    executable: str
    name: str
    parameters: dict
    remappings: tuple[tuple[str, str], ...] = field(default_factory=tuple)
    #: the loop's namespace ('' = none; ``boat1`` puts the node at /boat1/<name>)
    namespace: str = ''

    @property
    def params_file(self) -> str:
        return ROLES[self.role][2]

    @property
    def full_name(self) -> str:
        """The node's fully qualified name (the key of its parameter file: rclpy takes
        a file's parameters for a namespaced node only under this name)."""
        return f"/{self.namespace}/{self.name}" if self.namespace else self.name


def monitor_box(controller: str) -> dict[str, list[float]]:
    """The monitor's parameter box: the design's tree's, else the published one."""
    box = load_controller_settings(controller).box() or UNCERTAINTY_BOX
    return {f'{name}_range': [float(lo), float(hi)] for name, (lo, hi) in box.items()}


def recorded_topics(cfg: RunConfig) -> list[str]:
    """What the recorder records (full names, under the loop's namespace): the loop's
    topics, the monitor's when it runs, and the controller's own command when the
    monitor gates it."""
    recorded = list(topics.RECORDED_TOPICS)
    if cfg.monitor != 'off':
        recorded += list(topics.MONITOR_TOPICS)
    if cfg.monitor == 'gate':
        recorded.append(topics.NMPC_COMMAND)
    if cfg.estimator == 'on':
        recorded.append(topics.ESTIMATE)
    return [topics.resolved(t, cfg.namespace) for t in recorded]


def estimator_parameters(cfg: RunConfig) -> dict:
    """The estimator's: the sample time, the prior at the middle of the design's box
    (the published box without one), and the measurement noise the run has (the
    filter's defaults for a noise-free one)."""
    box = {k[:-len('_range')]: v for k, v in monitor_box(cfg.controller).items()}
    p = {'Ts': float(cfg.Ts), 'prior': [0.5 * sum(box[n]) for n in ('E0', 'c_tilde', 'v0')],
         'use_sim_time': False}
    if any(v > 0 for v in cfg.noise_std_deg):
        p['r_state_deg'] = [max(float(v), 1e-3) for v in cfg.noise_std_deg]
    return p


def recorder_parameters(cfg: RunConfig, bag: Path, key_file: str) -> dict:
    signers = topics.SIGNERS_GATED if cfg.monitor == 'gate' else topics.SIGNERS_DIRECT
    return {'output': str(Path(bag).resolve()), 'topics': recorded_topics(cfg),
            'use_sim_time': cfg.clock == 'lockstep', 'auth_key_file': key_file,
            'signers': [f'{topics.resolved(t, cfg.namespace)}:{r}'
                        for t, r in signers.items()]}


def remappings(cfg: RunConfig, role: str) -> tuple[tuple[str, str], ...]:
    """A node's remappings: the loop's own clock under a namespace, and with the monitor
    gating, the controller's command to the monitor's input (relative names, so the
    node's namespace applies to both sides)."""
    remap = topics.clock_remapping(cfg.namespace)
    if role == 'controller' and cfg.monitor == 'gate':
        remap += ((topics.relative(topics.STEERING_CMD), topics.relative(topics.NMPC_COMMAND)),)
    return remap


def loop_nodes(cfg: RunConfig, bag: Path, key_file: str = '') -> dict[str, NodeSpec]:
    """The nodes of the loop ``cfg`` describes, in start order (role -> spec); ``bag``
    the recording's folder, ``key_file`` the run's secret ('' = no authentication).
    Who listens to what: the recorder hears everything; the monitor hears the state and
    the controller's command (gate: on its own topic, remapped) and feeds the plant.
    The monitor, the estimator, the controller and the plant are managed nodes
    (``autostart`` off): the lifecycle manager configures them all, then activates them,
    the plant last."""
    lockstep = cfg.clock == 'lockstep'
    monitor = cfg.monitor != 'off'
    estimator = cfg.estimator == 'on'
    gate = cfg.monitor == 'gate'

    def present(role: str) -> bool:
        return {'monitor': monitor, 'estimator': estimator}.get(role, True)

    auth = {'auth_key_file': key_file}
    plant = cfg.plant_parameters()
    plant['state_subscribers'] = 2 + int(monitor) + int(estimator)
    true = KiteParameters(**cfg.true)
    params = {
        'recorder': recorder_parameters(cfg, bag, key_file),
        'monitor': {'mode': 'gate' if gate else 'observe', 'clock_mode': cfg.clock,
                    'Ts': cfg.Ts, 'h_min': true.h_min, 'L': true.L, 'u_max': true.u_max,
                    'output_subscribers': 2, 'use_sim_time': lockstep,
                    'answer_timeout_s': 2.0 * cfg.command_timeout / 3.0,
                    'startup_timeout_s': 2.0 * cfg.startup_timeout() / 3.0, **auth,
                    **monitor_box(cfg.controller), **cfg.monitor_params},
        'controller': {'design': cfg.controller, 'clock_mode': cfg.clock,
                       'command_subscribers': 2 + int(cfg.monitor == 'observe'),
                       'status_subscribers': 1, **auth, 'use_sim_time': False,
                       'compute_slowdown': float(cfg.compute_slowdown),
                       'state_source': cfg.controller_state},
        'plant': {**plant, **auth, 'use_sim_time': False,
                  'command_signer': 'monitor' if gate else 'controller'},
        'estimator': {**estimator_parameters(cfg), **auth},
        'manager': {'node_names': [ROLES[r][1] for r in MANAGED if present(r)],
                    'transition_timeout_s': max(600.0, cfg.startup_timeout()),
                    'use_sim_time': False},
    }
    for role in MANAGED:
        params[role]['autostart'] = False
    return {role: NodeSpec(role, exe, name, params[role], remappings(cfg, role),
                           topics.check_namespace(cfg.namespace))
            for role, (exe, name, _) in ROLES.items() if present(role)}

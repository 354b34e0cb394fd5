"""Build a controller from validated settings (ROS-free)."""

from __future__ import annotations

import dataclasses

from kite_control.design.settings import ControllerSettings
from kite_control.ocp.transcription import OCPDescription
from kite_control.ocp.tree import ScenarioTree
from kite_control.solvers.nmpc import EconomicNMPC, IpoptOptions
from kite_plant.model import KiteModel
from kite_plant.params import SettingsError


def scenario_tree(settings: ControllerSettings) -> ScenarioTree:
    """The scenario tree a design describes (one scenario for a nominal design)."""
    return ScenarioTree.build(settings.horizon, settings.scenario_values(),
                              robust_horizon=settings.robust_horizon if settings.multistage else 0,
                              weights=settings.weights, shared_inputs=settings.shared_inputs)


def ocp_description(settings: ControllerSettings) -> OCPDescription:
    """The OCP a design describes: its model, scenario tree and collocation."""
    tree = scenario_tree(settings)
    return OCPDescription(model=KiteModel.create(settings.model), tree=tree, Ts=settings.Ts,
                          degree=settings.degree, elements=settings.elements,
                          scheme=settings.scheme, h_min=settings.model.h_min,
                          u_max=settings.model.u_max, cost_sample=settings.cost_sample,
                          nominal_p=tuple(KiteModel.uncertain_vector(settings.model)),
                          min_glide_ratio=settings.min_glide_ratio,
                          parametric_tree=settings.adaptation is not None)


def ipopt_options(settings: ControllerSettings) -> IpoptOptions:
    """The IPOPT settings of a design (the reference solve, and the fast path's)."""
    return IpoptOptions(tol=settings.solver.tol, max_iter=settings.solver.max_iter,
                        first_max_iter=settings.solver.first_max_iter,
                        extra=dict(settings.solver.options.get('ipopt', {}) or {}))


def fast_options(settings: ControllerSettings):
    """The fast path's settings of a design (``solver.fast``, its HPIPM settings in
    ``solver.fast.qp`` replacing the defaults one by one); an unknown option or a value
    out of range is refused by its YAML name."""
    from kite_control.solvers.fast.hpipm import HpipmOptions
    from kite_control.solvers.fast.nmpc import FastNMPCOptions
    extra = dict(settings.solver.options.get('fast', {}) or {})
    known = {f.name for f in dataclasses.fields(FastNMPCOptions)} - {'ipopt'}
    for key in extra:
        if key not in known:
            raise SettingsError(f'solver.fast.{key}', extra[key],
                                f"one of the fast-path options {sorted(known)}")
    if 'qp' in extra:
        extra['qp'] = HpipmOptions.from_mapping(extra['qp'], FastNMPCOptions().qp,
                                                'solver.fast.qp')
    return FastNMPCOptions(**extra, ipopt=ipopt_options(settings))


def check_design(settings: ControllerSettings) -> None:
    """What only the controller factory can check before anything starts: the fast
    path's options (``solver.fast``, ``solver.fast.qp``) by name, type and range."""
    if settings.solver.backend == 'fast':
        try:
            fast_options(settings)
        except TypeError as err:
            raise SettingsError('solver.fast', settings.solver.options.get('fast'),
                                f"options of the right types ({err})") from None


def build_controller(settings: ControllerSettings, realtime: bool = False):
    """The NMPC a design asks for: ``step(x) -> StepResult``. ``realtime``: the plant
    runs on the wall clock, so nothing may wait for a background solve."""
    desc = ocp_description(settings)
    height = {'soft_weight': settings.soft_height_weight,
              'height': settings.height_constraint,
              'retries': settings.soft_retries, 'retry_above_m': settings.soft_retry_above_m,
              'retry_cooldown': settings.soft_retry_cooldown}
    if settings.solver.backend == 'fast':
        from kite_control.solvers.fast.nmpc import FastEconomicNMPC
        return FastEconomicNMPC(desc, fast_options(settings), fallback=settings.fallback,
                                realtime=realtime, **height)
    return EconomicNMPC(desc, ipopt_options(settings), fallback=settings.fallback, **height)

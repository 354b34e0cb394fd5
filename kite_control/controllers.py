"""Build a controller from validated settings (ROS-free)."""

from __future__ import annotations

from kite_control.nmpc import EconomicNMPC, IpoptOptions
from kite_control.settings import ControllerSettings
from kite_control.transcription import OCPDescription
from kite_control.tree import ScenarioTree
from kite_plant.model import KiteModel


def ocp_description(settings: ControllerSettings) -> OCPDescription:
    """The OCP a design describes: its model, scenario tree and collocation."""
    tree = ScenarioTree.build(settings.horizon, settings.scenario_values(),
                              robust_horizon=settings.robust_horizon if settings.multistage else 0,
                              weights=settings.weights)
    return OCPDescription(model=KiteModel.create(settings.model), tree=tree, Ts=settings.Ts,
                          degree=settings.degree, elements=settings.elements,
                          scheme=settings.scheme, h_min=settings.model.h_min,
                          u_max=settings.model.u_max, cost_sample=settings.cost_sample,
                          nominal_p=tuple(KiteModel.uncertain_vector(settings.model)))


def build_controller(settings: ControllerSettings):
    """The NMPC a design asks for: ``step(x) -> StepResult``."""
    desc = ocp_description(settings)
    ipopt = IpoptOptions(tol=settings.solver.tol, max_iter=settings.solver.max_iter,
                         first_max_iter=settings.solver.first_max_iter,
                         extra=dict(settings.solver.options.get('ipopt', {}) or {}))
    if settings.solver.backend == 'fast':
        from kite_control.fast_nmpc import FastNMPC  # noqa: PLC0415 (optional path)
        return FastNMPC.from_settings(desc, settings, ipopt)
    return EconomicNMPC(desc, ipopt, fallback=settings.fallback,
                        soft_weight=settings.soft_resolve_weight)

"""The real-time fast path at a fixed background lead, the same on any machine (ROS-free).

On a computer F times slower the background IPOPT solve of a fast design takes F times
as many samples, and the real-time loop merges its plan that much later: what is lost
then is the fast path's own quality over ``lead`` samples of real-time iterations. This
flies the design's real-time controller (no IPOPT re-solve of a failed step, the
real-time fallbacks and IPOPT options) with every background solve for ``lead`` samples
ahead and waited for at its sample, and no wall-clock budget on its rescue iterations
(:meth:`FastEconomicNMPC.set_fixed_lead`), on the benchmark's true plant and wind
(E0 = 5, c_tilde = 0.028, the study's sinusoid; ``--E0`` / ``--c-tilde`` for another):
the same figures on a fast machine as on a slow one, for any lead.

    python -m kite_control.experiments.fixed_lead --controller multistage_1_fast --lead 7
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from kite_control.design.factory import build_controller
from kite_control.design.settings import load_controller_settings
from kite_control.experiments.bench_contender import TRUE_C_TILDE, TRUE_E0, make_plant
from kite_plant.params import SettingsError, check_int


def fly(design: str, lead: int, steps: int, E0: float = TRUE_E0,
        c_tilde: float = TRUE_C_TILDE) -> dict:
    """One closed loop of ``steps`` samples: its figures and every input flown."""
    settings = load_controller_settings(design)
    if settings.solver.backend != 'fast':
        raise SettingsError('controller', design, 'a fast-path design (solver.backend fast)')
    check_int('steps', steps, 1, 100000)
    sim = make_plant(settings.Ts, E0, c_tilde)
    ctrl = build_controller(settings, realtime=True)
    ctrl.set_fixed_lead(lead)
    s = sim.reset()
    u, thrust, height, fallback, infeasible = [], [], [], 0, 0
    t0 = time.perf_counter()
    try:
        for _ in range(steps):
            r = ctrl.step(s.y)
            tr = sim.step(r.u)
            ctrl.prepare()
            u.append(r.u)
            thrust.append(tr.thrust)
            height.append(tr.next.height)
            fallback += bool(r.fallback)
            infeasible += bool(r.infeasible)
            s = tr.next
            if s.height <= 0.0:
                break   # (in the water: the rest is not a flight)
    finally:
        ctrl.close()
    bg = ctrl.background_stats
    h_min = ctrl.desc.h_min
    return {'controller': design, 'lead': lead, 'true': {'E0': E0, 'c_tilde': c_tilde},
            'steps': len(u), 'avg_thrust_kN': float(np.mean(thrust)) / 1e3,
            'min_height_m': float(np.min(height)),
            'time_below_hmin_s': float(np.count_nonzero(np.asarray(height) < h_min)
                                       * settings.Ts),
            'fallback_steps': fallback, 'infeasible_steps': infeasible,
            'background': {'merged': bg['merged'], 'discarded': bg['discarded'],
                           'leads': sorted(set(bg['leads']))},
            'wall_time_s': time.perf_counter() - t0, 'u': u}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog='python -m kite_control.experiments.fixed_lead',
                                 description=__doc__.split('\n\n')[0])
    ap.add_argument('--controller', default='multistage_1_fast', help='a fast-path design')
    ap.add_argument('--lead', type=int, required=True,
                    help='samples the background solve takes (1..N/2)')
    ap.add_argument('--steps', type=int, default=500, help='samples to fly (default 500)')
    ap.add_argument('--E0', type=float, default=TRUE_E0, help='true glide ratio')
    ap.add_argument('--c-tilde', type=float, default=TRUE_C_TILDE, help='true steering gain')
    ap.add_argument('--json', action='store_true', help='print the figures as JSON')
    args = ap.parse_args(argv)
    try:
        out = fly(args.controller, args.lead, args.steps, args.E0, args.c_tilde)
    except SettingsError as err:
        print(f'fixed_lead: {err}', file=sys.stderr)
        sys.exit(2)
    if args.json:
        print(json.dumps({k: v for k, v in out.items() if k != 'u'}, indent=2))
        return
    print(f"{out['controller']} at lead {out['lead']}: {out['avg_thrust_kN']:.2f} kN over "
          f"{out['steps']} samples, min h {out['min_height_m']:.2f} m, below h_min "
          f"{out['time_below_hmin_s']:.1f} s, fallback {out['fallback_steps']}, infeasible "
          f"{out['infeasible_steps']}, background plans merged {out['background']['merged']}")


if __name__ == '__main__':
    main()

"""ROS-free lock-step loop (the study's sinusoid wind, x_init) of a multi-stage design whose
every step after the first is solved twice: from the shifted plan, as the design does, and
from the nominal NMPC's plan (the design's nominal model, its own warm-started loop) copied
to every scenario; the solution that keeps h_min in every scenario with the higher weighted
predicted thrust (by more than 1 N) is flown. `mode` two: both starts; one: the design alone.

    PYTHONPATH=. python docs/results/two_start/two_start.py multistage_1 E0 C_TILDE STEPS OUT.json two|one
"""
import sys, json, time, dataclasses, numpy as np
from kite_control.design.factory import build_controller
from kite_control.design.settings import load_controller_settings
from kite_control.solvers.nmpc import EconomicNMPC, tree_guess_from, SOFT_VIOLATION_TOL_M
from kite_control.ocp.tree import ScenarioTree
from kite_control.ocp.transcription import trajectories
from kite_plant.params import KiteParameters
from kite_plant.simulator import PlantSimulator
from kite_plant.wind import SinusoidWind
design, E0, c, steps, out, mode = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), sys.argv[5], sys.argv[6]
ctrl = build_controller(load_controller_settings(design))
d = ctrl.desc
nom = EconomicNMPC(dataclasses.replace(d, tree=ScenarioTree.nominal(d.N, d.nominal_parameters())), ctrl.ipopt, ctrl.fallback)
sim = PlantSimulator(params=KiteParameters(E0=E0, c_tilde=c), wind=SinusoidWind(10.0, 5.0, 0.1))
s = sim.reset()
log = {'u': [], 'T': [], 'h': [], 'status': [], 't': [], 'switch': []}
t0 = time.time()
for k in range(steps):
    x = s.y
    r = ctrl.step(x)
    u, sw, tt = r.u, 0, r.solve_time_s
    if mode == 'two' and k > 0:
        rn = nom.step(x)
        if nom._w is not None:
            g = tree_guess_from(ctrl.nlp, nom.nlp, nom._w)
            sol, st, el = ctrl._solve(x, g, False)
            tt += el + rn.solve_time_s
            w2 = np.asarray(sol['x']).ravel()
            if st.get('success', False) and np.isfinite(w2).all() and ctrl._violation(w2) <= SOFT_VIOLATION_TOL_M:
                w1 = ctrl._w
                ok1 = r.success and w1 is not None
                f2 = float(ctrl.nlp.avg_thrust(w2))
                f1 = float(ctrl.nlp.avg_thrust(w1)) if ok1 else -np.inf
                if f2 > f1 + 1.0:
                    _, us = trajectories(ctrl.nlp, w2)
                    ctrl._w = w2; ctrl._plan = us[0, 1:].copy()
                    b = ctrl.u_first_max
                    u = float(np.clip(us[0, 0], -b, b)); sw = 1
    tr = sim.step(u)
    log['t'].append(tt); log['u'].append(u); log['T'].append(tr.thrust); log['h'].append(tr.next.height)
    log['status'].append(r.status); log['switch'].append(sw)
    s = tr.next
    if (k + 1) % 50 == 0:
        print(mode, E0, c, k + 1, 'avg', np.mean(log['T']) / 1e3, 'min h', min(log['h']), 'switches', sum(log['switch']), f'{time.time()-t0:.0f}s', flush=True)
log['avg_kN'] = float(np.mean(log['T']) / 1e3)
json.dump(log, open(out, 'w'))
print('DONE', mode, E0, c, steps, log['avg_kN'], min(log['h']), sum(log['switch']), sum(1 for st in log['status'] if 'soft' in st or 'infeas' in st.lower()))

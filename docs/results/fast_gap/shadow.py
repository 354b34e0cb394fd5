"""At each step of a multistage_1_fast loop, IPOPT (the multistage_1 design) solved at the same
measured state from the plan the fast step started from: first inputs and objectives side by
side. `python shadow.py multistage_1_fast 7 0.005 60` (shadow_E0-7_c_tilde-0.005.log)."""
import sys, json, numpy as np
from kite_control.design.factory import build_controller
from kite_control.design.settings import load_controller_settings
from kite_control.solvers.nmpc import EconomicNMPC
from kite_plant.params import KiteParameters
from kite_plant.simulator import PlantSimulator
from kite_plant.wind import SinusoidWind
design, E0, c, steps = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
ctrl = build_controller(load_controller_settings(design))
shadow = build_controller(load_controller_settings('multistage_1'))
sim = PlantSimulator(params=KiteParameters(E0=E0, c_tilde=c), wind=SinusoidWind(10.0, 5.0, 0.1))
s = sim.reset(); rows = []
for k in range(steps):
    y = s.y
    r = ctrl.step(y)
    if k > 0 and ctrl._guess is not None:
        w0 = ctrl._to_w(ctrl._guess)
        for xi in shadow.nlp.layout.x: w0[xi[0]] = y
        shadow._w = None
        rs = shadow.step(y, guess=w0)
        rows.append((k, r.u, rs.u, r.predicted_avg_thrust_kN, rs.predicted_avg_thrust_kN, r.status[:20]))
        print('%3d u fast %.3f ipopt-from-guess %.3f | obj fast %.3f ipopt %.3f gap %+.2f%% %s' % (k, r.u, rs.u, r.predicted_avg_thrust_kN, rs.predicted_avg_thrust_kN, 100*(r.predicted_avg_thrust_kN/rs.predicted_avg_thrust_kN-1), r.status[:25]), flush=True)
    tr = sim.step(r.u); ctrl.prepare(); s = tr.next
g = np.array([100*(r[3]/r[4]-1) for r in rows if 'fast' in r[5]])
print('fast steps: median gap %.3f%%, mean %.3f%%, share below -0.5%%: %.2f' % (np.median(g), g.mean(), np.mean(g < -0.5)))

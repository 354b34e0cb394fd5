"""ROS-free lock-step closed loop (the study's sinusoid wind, x_init), as the nmpc node runs it:
step, plant, prepare. `python loop.py DESIGN E0 C_TILDE STEPS OUT.json` prints the running
average thrust and writes u, thrust, height, status and states per step."""
import sys, json, time, numpy as np
from kite_control.design.factory import build_controller
from kite_control.design.settings import load_controller_settings
from kite_plant.params import KiteParameters
from kite_plant.simulator import PlantSimulator
from kite_plant.wind import SinusoidWind
design, E0, c, steps, out = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
ctrl = build_controller(load_controller_settings(design))
sim = PlantSimulator(params=KiteParameters(E0=E0, c_tilde=c), wind=SinusoidWind(10.0, 5.0, 0.1))
s = sim.reset()
log = {'u': [], 'T': [], 'h': [], 'status': [], 'x': [], 'pred': [], 't': []}
t0 = time.time()
for k in range(steps):
    log['x'].append(s.y.tolist())
    r = ctrl.step(s.y)
    tr = sim.step(r.u)
    if hasattr(ctrl, 'prepare'):
        ctrl.prepare()
    log['t'].append(r.solve_time_s); log['u'].append(r.u); log['T'].append(tr.thrust); log['h'].append(tr.next.height)
    log['status'].append(r.status); log['pred'].append(r.predicted_avg_thrust_kN)
    s = tr.next
    if (k + 1) % 50 == 0:
        print(design, k + 1, 'avg', np.mean(log['T']) / 1e3, 'min h', min(log['h']), f'{time.time()-t0:.0f}s', flush=True)
log['avg_kN'] = float(np.mean(log['T']) / 1e3)
json.dump(log, open(out, 'w'))
print('DONE', design, E0, c, steps, log['avg_kN'], min(log['h']))

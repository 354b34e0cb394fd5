"""SQP iterations (clip, riccati and abs convexification) from a fast step's starting plan
against IPOPT from the same plan, at given samples of a multistage_1_fast loop on E0 = 7,
c_tilde = 0.005. `python conv.py 43 56`."""
import sys, json, numpy as np
from kite_control.design.factory import build_controller
from kite_control.design.settings import load_controller_settings
from kite_control.ocp.transcription import THRUST_SCALE
from kite_plant.params import KiteParameters
from kite_plant.simulator import PlantSimulator
from kite_plant.wind import SinusoidWind
ctrl = build_controller(load_controller_settings('multistage_1_fast'))
shadow = build_controller(load_controller_settings('multistage_1'))
sim = PlantSimulator(params=KiteParameters(E0=7.0, c_tilde=0.005), wind=SinusoidWind(10.0, 5.0, 0.1))
s = sim.reset()
def sqp(it, y, n):
    it = it.copy()
    for i in range(n):
        if i > 0 and not ctrl._assemble(it, ctrl._evaluate(it)): return None
        st, _ = ctrl._solve_qp(it, y)
        if st not in (0, 1): return None
        ctrl._apply_step(it)
    out = ctrl._evaluate(it, full=False)
    return it.U[0] * ctrl.u_max, -float(out[:, 3].sum()) * THRUST_SCALE / 1e3, float(np.max(np.abs(out[:, 0:3] - it.X[1:])))
targets = set(int(a) for a in sys.argv[1:])
for k in range(max(targets) + 1):
    y = s.y
    if k in targets:
        g = ctrl._guess.copy()
        # the guess's linearisation is in the QP already (prepared); sqp() re-assembles from iteration 2
        ctrl._assemble(g, ctrl._evaluate(g))
        w0 = ctrl._to_w(g)
        for xi in shadow.nlp.layout.x: w0[xi[0]] = y
        shadow._w = None; rs = shadow.step(y, guess=w0)
        print(k, 'IPOPT from guess: u %.3f obj %.3f' % (rs.u, rs.predicted_avg_thrust_kN))
        import dataclasses as dc
        keep = ctrl.options
        for conv in ('clip', 'riccati', 'abs'):
            ctrl.options = dc.replace(keep, convexify=conv)
            ctrl._assemble(g, ctrl._evaluate(g))
            for n in (1, 2, 4, 8, 16):
                res = sqp(g, y, n)
                print('   ', conv, 'sqp', n, None if res is None else 'u %.3f obj %.3f defect %.1e' % res, flush=True)
        ctrl.options = keep
        ctrl._assemble(ctrl._guess, ctrl._evaluate(ctrl._guess))
    r = ctrl.step(y)
    tr = sim.step(r.u); ctrl.prepare(); s = tr.next

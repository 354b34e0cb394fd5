"""multistage_1's IPOPT steps over recorded states (the first 40 of
L_multistage_1_7_0.005.json) with IPOPT option variants: iterations, time and the largest
difference of the first input from the design's own settings. `python ipopt_opts.py`."""
from pathlib import Path
import sys, json, time, dataclasses, numpy as np
from kite_control.design.factory import build_controller
from kite_control.design.settings import load_controller_settings
a = json.load(open(Path(__file__).with_name('L_multistage_1_7_0.005.json')))
X = [np.array(x) for x in a['x'][:40]]
base = load_controller_settings('multistage_1')
variants = {
  'baseline': {},
  'bound_push_1e-6': {'bound_push': 1e-6, 'bound_frac': 1e-6},
  'mu_init_1e-2': {'mu_init': 1e-2},
  'nlp_scaling_none': {'nlp_scaling_method': 'none'},
  'mumps_pivtol_1e-4': {'mumps_pivtol': 1e-4},
}
names = sys.argv[1:] or list(variants)
ref_u = None
for name in names:
    s = dataclasses.replace(base, solver=dataclasses.replace(base.solver, options={'ipopt': variants[name]}))
    c = build_controller(s)
    us, its, ts = [], [], []
    for x in X:
        r = c.step(x); us.append(r.u); its.append(r.iterations); ts.append(r.solve_time_s)
    us = np.array(us)
    if ref_u is None: ref_u = us
    print(f'{name:20s} median it {np.median(its[1:]):5.1f} median t {np.median(ts[1:]):.3f}s  max |du| vs baseline {np.abs(us-ref_u).max():.2e}', flush=True)

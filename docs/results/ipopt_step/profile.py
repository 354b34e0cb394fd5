"""Where the multi-stage IPOPT step's time goes: design variants flying their own closed
loops on the CVODES plant (kite-bench's plant and wind, or E0 and C from the environment),
their steps interleaved so machine load hits them alike. Prints per variant the median,
mean, p95 and max step time, IPOPT solves and iterations per step, retried, infeasible
and fallback steps, the timers' shares (function and derivative evaluations), thrust and
minimum height. Used for docs/results/ipopt_step/README.md:

    PYTHONPATH=. python docs/results/ipopt_step/profile.py 100 shipped,pub_soft,pub_soft_madapt
    E0=3 C=0.04 PYTHONPATH=. python docs/results/ipopt_step/profile.py 150 pub_soft,pub_soft_madapt
"""
import dataclasses, json, sys, time
import numpy as np
from kite_control.design.settings import ControllerSettings, design_mapping
from kite_control.design.factory import build_controller
from kite_control.experiments.bench import make_plant as _mp, WIND
import os
from kite_plant.params import KiteParameters
from kite_plant.simulator import DEFAULT_X_INIT_DEG, PlantSimulator
def make_plant(Ts):
    if 'E0' not in os.environ: return _mp(Ts)
    return PlantSimulator(params=KiteParameters(E0=float(os.environ['E0']), c_tilde=float(os.environ['C'])), wind=WIND, x0=np.radians(DEFAULT_X_INIT_DEG), Ts=Ts)
from kite_control.solvers import nmpc as nm

STEPS = int(sys.argv[1]) if len(sys.argv) > 1 else 100
which = sys.argv[2].split(',') if len(sys.argv) > 2 else None
base = design_mapping('docs/results/ipopt_step/multistage_1_shipped_2026_12_18.yaml')
base['name'] = 'multistage_1'
def var(**kw):
    d = dict(base); d.update(kw); return ControllerSettings.from_mapping(d)
ipx = lambda **o: {**base['solver'], 'ipopt': o}
V = {
 'shipped': var(),
 'pub_soft': var(weights=None, min_glide_ratio=None),
 'pub_hard': var(weights=None, min_glide_ratio=None, height_constraint='soften_on_failure'),
 'pub_soft_r0': var(weights=None, min_glide_ratio=None, soft_retries=0),
 'pub_soft_ma10': var(weights=None, min_glide_ratio=None, solver=ipx(mu_init=1e-3)),
 'pub_soft_madapt': var(weights=None, min_glide_ratio=None, solver=ipx(mu_strategy='adaptive')),
}
if which: V = {k: V[k] for k in which}
KEYS = ['t_wall_nlp_f','t_wall_nlp_g','t_wall_nlp_grad_f','t_wall_nlp_jac_g','t_wall_nlp_hess_l','t_wall_total']
class Rec:
    def __init__(s, name, st):
        s.name = name; s.c = build_controller(st); s.p = make_plant(st.Ts)
        s.steps = []; s.cur = None
        orig = s.c._solve
        def wrapped(x0, w0, first):
            sol, stats, el = orig(x0, w0, first)
            if s.cur is not None:
                s.cur['solves'] += 1; s.cur['iters'] += int(stats.get('iter_count', 0))
                for k in KEYS: s.cur[k] = s.cur.get(k, 0.0) + float(stats.get(k, 0.0))
            return sol, stats, el
        s.c._solve = wrapped
        s.c.step(s.p.current.y)  # warm-up at t=0 untimed, as kite-bench
        s.thrust = []; s.h = []
    def step(s):
        s.cur = {'solves': 0, 'iters': 0}
        t0 = time.perf_counter(); r = s.c.step(s.p.current.y); s.cur['wall'] = time.perf_counter() - t0
        s.cur['infeasible'] = r.infeasible; s.cur['fallback'] = r.fallback
        tr = s.p.step(r.u); s.thrust.append(tr.thrust); s.h.append(tr.next.height)
        s.steps.append(s.cur); s.cur = None
recs = [Rec(n, st) for n, st in V.items()]
for k in range(STEPS):
    sh = k % len(recs)
    for r in recs[sh:] + recs[:sh]: r.step()
    if (k+1) % 20 == 0: print(k+1, {r.name: round(float(np.median([s['wall'] for s in r.steps])),3) for r in recs}, file=sys.stderr, flush=True)
out = {}
for r in recs:
    S = r.steps; a = lambda key: np.array([s.get(key, 0.0) for s in S])
    tot = a('t_wall_total').sum()
    out[r.name] = dict(median_s=float(np.median(a('wall'))), mean_s=float(a('wall').mean()), p95_s=float(np.percentile(a('wall'),95)), max_s=float(a('wall').max()),
        solves_per_step=float(a('solves').mean()), iters_per_step_median=float(np.median(a('iters'))), iters_mean=float(a('iters').mean()),
        steps_with_retries=int((a('solves')>1).sum()), infeasible=int(a('infeasible').sum()), fallback=int(a('fallback').sum()),
        share={k: float(a(k).sum()/tot) for k in KEYS[:-1]},
        avg_thrust_kN=float(np.mean(r.thrust)/1e3), min_h=float(np.min(r.h)))
print(json.dumps(out, indent=1))

"""The fast SQP / real-time-iteration NMPC against the IPOPT reference.

Short horizons keep the IPOPT reference cheap; the fast path is the same code for
N = 40 and the 8-scenario tree of multistage_1.
"""

import dataclasses
import math
import time

import casadi as ca
import numpy as np
import pytest

from kite_control.design.settings import load_controller_settings
from kite_control.ocp.transcription import OCPDescription
from kite_control.ocp.tree import ScenarioTree
from kite_control.solvers.fast import shooting as fast_shooting
from kite_control.solvers.fast.codegen import CompiledFunction
from kite_control.solvers.fast.hpipm import (HPIPM_SUCCESS, HpipmOptions, ScenarioTreeQPStructure,
                                             TreeOcpQp)
from kite_control.solvers.fast.nmpc import THETA_FLOOR, FastEconomicNMPC, FastNMPCOptions
from kite_control.solvers.fast.shooting import heights
from kite_control.solvers.fast.sqp import Feedback
from kite_control.solvers.nmpc import EconomicNMPC, IpoptOptions
from kite_plant.model import KiteModel
from kite_plant.params import KiteParameters, SettingsError
from kite_plant.simulator import PlantSimulator
from kite_plant.wind import SinusoidWind

H_MIN = 100.0
#: Converged fast path: enough SQP iterations per step to meet tol_step.
CONVERGED = FastNMPCOptions(prepare_iter=5, max_iter=30, tol_step=1e-7)


def nominal_desc(N=20):
    return OCPDescription(model=KiteModel.create(),
                          tree=ScenarioTree.nominal(N, [5.0, 0.028, 10.0]))


def tree_desc(N=12):
    values = {'E0': [3.0, 7.0], 'c_tilde': [0.005, 0.04], 'v0': [5.0, 15.0]}
    return OCPDescription(model=KiteModel.create(),
                          tree=ScenarioTree.build(N, values, robust_horizon=1))


def sinusoid_plant():
    return PlantSimulator(params=KiteParameters(E0=5.0, c_tilde=0.028),
                          wind=SinusoidWind(10.0, 5.0, 0.1))


def closed_loop(ctrl, steps):
    sim = sinusoid_plant()
    s = sim.reset()
    thrust, height, results, states = [], [], [], []
    for _ in range(steps):
        states.append(s.y.copy())
        r = ctrl.step(s.y)
        tr = sim.step(r.u)
        if hasattr(ctrl, 'prepare'):
            ctrl.prepare()
        thrust.append(tr.thrust)
        height.append(tr.next.height)
        results.append(r)
        s = tr.next
    return np.array(thrust), np.array(height), results, states


@pytest.mark.parametrize('soft,soft_states', [(False, False), (True, False), (True, True)],
                         ids=['hard', 'soft', 'soft_states'])
def test_hpipm_tree_qp_matches_a_dense_qp_solve_to_1e8(soft, soft_states):
    """The tree QP against qpOASES on the same QP written out densely; soft: the
    general constraints' lower bounds are out of reach, so the slacks are active;
    soft_states: the state bounds of the non-root nodes too (the first state's lower
    bound out of reach, its slacks active)."""
    st = ScenarioTreeQPStructure(3, 1, 4)
    assert st.topology.Nn == 13
    qp = TreeOcpQp(st, 3, 1, (0, 1), 1, HpipmOptions(mode='robust'), soft=soft,
                   soft_states=soft_states)
    assert qp.g_slack == (2 if soft_states else 0)
    lg, Zl, zl = (3.0, 0.1, 1.0) if soft else (-0.5, 0.0, 0.0)
    xlb = np.array([4.0, -1.0]) if soft_states else np.array([-1.0, -1.0])
    Zx, zx = 0.2, 0.5   # the state slacks' weights
    rng = np.random.default_rng(0)
    t, nx = st.topology, 3
    offs = np.cumsum([0] + [qp.nu_n[n] + nx for n in range(t.Nn)])
    nv = offs[-1]
    H, g = np.zeros((nv, nv)), np.zeros(nv)
    lbx, ubx = np.full(nv, -np.inf), np.full(nv, np.inf)
    rows, lba, uba = [], [], []
    box_rows, box_lb = [], []
    x0 = 0.3 * rng.standard_normal(nx)
    for n in range(t.Nn):
        nu = qp.nu_n[n]
        M = rng.standard_normal((nu + nx, nu + nx))
        M = M @ M.T + np.eye(nu + nx)
        q = rng.standard_normal(nu + nx)
        sl = slice(offs[n], offs[n + 1])
        H[sl, sl], g[sl] = M, q
        qp.R[n, :nu, :nu], qp.S[n, :, :nu], qp.Q[n] = M[:nu, :nu], M[nu:, :nu], M[nu:, nu:]
        qp.r[n, :nu], qp.q[n] = q[:nu], q[nu:]
        if nu:
            lbx[offs[n]], ubx[offs[n]] = -0.3, 0.3
            qp.lb[n, 0], qp.ub[n, 0] = -0.3, 0.3
        if n == 0:
            lbx[1:4] = ubx[1:4] = x0
            qp.lb[0, 1:4] = qp.ub[0, 1:4] = x0
        else:
            if soft_states:   # soft: rows of the dense QP, their slacks below
                for j in range(2):
                    row = np.zeros(nv)
                    row[offs[n] + nu + j] = 1.0
                    box_rows.append(row)
                    box_lb.append(xlb[j])
            else:
                lbx[offs[n] + nu:offs[n] + nu + 2] = xlb
                ubx[offs[n] + nu:offs[n] + nu + 2] = 1.0
            qp.lb[n, nu:nu + 2], qp.ub[n, nu:nu + 2] = xlb, 1.0
            c = rng.standard_normal(nx)
            qp.C_T[n, :, 0], qp.lg[n], qp.ug[n] = c, lg, 1e4
            g0 = qp.g_slack
            qp.Zl[n, g0], qp.Zu[n, g0], qp.zl[n, g0], qp.zu[n, g0] = Zl, Zl, zl, zl
            qp.Zl[n, :g0], qp.Zu[n, :g0], qp.zl[n, :g0], qp.zu[n, :g0] = Zx, Zx, zx, zx
            row = np.zeros(nv)
            row[offs[n] + nu:offs[n + 1]] = c
            rows.append(row)
            lba.append(lg)
            uba.append(1e4)
    for e in range(t.Nn - 1):
        kid, dad = e + 1, t.dad[e + 1]
        A, B, b = (0.4 * rng.standard_normal((nx, nx)), rng.standard_normal((nx, 1)),
                   0.1 * rng.standard_normal(nx))
        qp.A_T[e], qp.B_T[e], qp.b[e] = A.T, B.T, b
        blk = np.zeros((nx, nv))
        blk[:, offs[kid] + qp.nu_n[kid]:offs[kid + 1]] = -np.eye(nx)
        blk[:, offs[dad] + 1:offs[dad + 1]] += A
        blk[:, offs[dad]:offs[dad] + 1] += B
        rows.extend(blk)
        lba.extend(-b)
        uba.extend(-b)
    status, _ = qp.solve()
    assert status == HPIPM_SUCCESS
    Aall = np.array(rows)
    lba, uba = np.array(lba), np.array(uba)
    ns = t.Nn - 1 if soft else 0
    if soft:
        # Slacks sl (lower) and su (upper) of the soft rows, after the tree variables:
        # c x + sl >= lg and c x - su <= ug; the state rows (bounds xlb, 1) first.
        nb = len(box_rows)
        soft_rows = np.array(box_rows + list(Aall[:ns])) if nb else Aall[:ns]
        lo = np.r_[box_lb, lba[:ns]]
        up = np.r_[np.ones(nb), uba[:ns]]
        m = nb + ns
        eye = np.eye(m)
        Aall = np.block([[soft_rows, eye, 0 * eye], [soft_rows, 0 * eye, -eye],
                         [Aall[ns:], np.zeros((len(Aall) - ns, 2 * m))]])
        lba = np.r_[lo, np.full(m, -np.inf), lba[ns:]]
        uba = np.r_[np.full(m, np.inf), up, uba[ns:]]
        w2 = np.r_[np.full(nb, Zx), np.full(ns, Zl)]
        w1 = np.r_[np.full(nb, zx), np.full(ns, zl)]
        H = np.block([[H, np.zeros((nv, 2 * m))],
                      [np.zeros((2 * m, nv)), np.diag(np.r_[w2, w2])]])
        g = np.r_[g, w1, w1]
        lbx, ubx = np.r_[lbx, np.zeros(2 * m)], np.r_[ubx, np.full(2 * m, np.inf)]
    ref = ca.conic('ref', 'qpoases', {'h': ca.DM(H).sparsity(), 'a': ca.DM(Aall).sparsity()},
                   {'printLevel': 'none'})(h=H, g=g, a=Aall, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
    z = np.concatenate([np.r_[qp.u_sol[n, :qp.nu_n[n]], qp.x_sol[n]] for n in range(t.Nn)])
    z_ref = np.asarray(ref['x']).ravel()
    assert np.abs(z - z_ref[:nv]).max() < 1e-8
    if soft:
        g0 = qp.g_slack
        assert np.abs(qp.sl_sol[1:, g0] - z_ref[nv + nb:nv + nb + ns]).max() < 1e-8
        assert qp.sl_sol[1:, g0].max() > 0.1   # the soft rows are violated
    if soft_states:
        # The dense slacks of (theta, phi) node by node, against HPIPM's.
        ref_sx = z_ref[nv:nv + nb].reshape(-1, 2)
        assert np.abs(qp.sl_sol[1:, :2] - ref_sx).max() < 1e-8
        assert qp.sl_sol[1:, 0].min() > 0.1   # every node is held below xlb[0] = 4


def test_compiled_derivatives_equal_casadi_evaluation_to_1e12():
    x = ca.SX.sym('x', 3)
    f = ca.Function('probe', [x], [ca.vertcat(ca.sin(x[0]) * x[1], ca.exp(x[2]))]).map(5)
    compiled = CompiledFunction(f)
    vm = CompiledFunction(f, compile=False)
    inp = [np.random.default_rng(1).standard_normal((5, 3))]
    a, b = np.zeros((5, 2)), np.zeros((5, 2))
    compiled(inp, [a])
    vm(inp, [b])
    assert np.abs(a - b).max() < 1e-12


def ipopt_first_input_from_fast_solution(fast, y):
    """The first input IPOPT converges to on the reference NLP from the fast solution."""
    solver, nlp = fast.reference._solver, fast.reference.nlp
    sol = solver(x0=fast.bridge.to_w(fast._it), p=y, lbx=nlp.lbw, ubx=nlp.ubw, lbg=nlp.lbg,
                 ubg=nlp.ubg)
    assert solver.stats()['success']
    return float(np.asarray(sol['x']).ravel()[nlp.layout.u[0][0]])


def glide_desc():
    """The tree with min_glide_ratio 2: the first input within sqrt(1 / 0.04) = 5."""
    return dataclasses.replace(tree_desc(), min_glide_ratio=2.0)


@pytest.mark.parametrize('desc_fn', [nominal_desc, tree_desc, glide_desc],
                         ids=['nominal', 'tree', 'tree_min_glide_ratio'])
def test_converged_fast_first_input_equals_ipopt_to_0_02(desc_fn):
    """States from a short fast closed loop; at each, IPOPT started at the fast solution
    converges to the same first input (the SQP solves the same OCP, RK4 vs Radau)."""
    desc = desc_fn()
    fast = FastEconomicNMPC(desc, CONVERGED)
    bound = desc.input_bound()
    sim = sinusoid_plant()
    s = sim.reset()
    compared = 0
    for _ in range(6):
        r = fast.step(s.y)
        assert r.success and abs(r.u) <= bound + 1e-9
        if r.status.startswith('fast'):
            assert r.u == pytest.approx(ipopt_first_input_from_fast_solution(fast, s.y),
                                        abs=0.02)
            compared += 1
        s = sim.step(r.u).next
        fast.prepare()
    assert compared >= 4


def test_soft_design_fast_path_solves_the_soft_problem_where_h_min_is_out_of_reach():
    """A soft design with h_min = 180 m, out of reach of the first samples (x_init is at
    118 m): the QP's slacks carry the NLP's L1 weight, so the converged fast step and
    IPOPT on the soft NLP (started at the fast solution) take the same first input, with
    h_min missed. (With the hard QP these steps fail and go to IPOPT.)"""
    desc = OCPDescription(model=KiteModel.create(), tree=nominal_desc().tree, h_min=180.0)
    fast = FastEconomicNMPC(desc, dataclasses.replace(CONVERGED, tol_height=100.0),
                            height='soft', soft_weight=1.0, retries=0)
    assert fast.soft
    sim = sinusoid_plant()
    s = sim.reset()
    compared = 0
    for _ in range(5):
        r = fast.step(s.y)
        if r.status.startswith('fast'):
            assert r.predicted_min_height_m < 179.0
            assert r.u == pytest.approx(ipopt_first_input_from_fast_solution(fast, s.y),
                                        abs=0.02)
            compared += 1
        s = sim.step(r.u).next
        fast.prepare()
    assert compared >= 3


def test_fast_prediction_holds_the_height_constraint_within_its_tolerance():
    fast = FastEconomicNMPC(tree_desc())
    _, _, results, _ = closed_loop(fast, 12)
    fast_steps = [r for r in results if r.status.startswith('fast')]
    assert len(fast_steps) >= 8
    for r in fast_steps:
        assert r.predicted_min_height_m >= H_MIN - fast.options.tol_height


def test_converged_fast_closed_loop_follows_ipopt_closed_loop_inputs_to_0_02_and_thrust_to_0_1_percent():  # noqa: E501 - the test's name (its id) alone is too long
    """Nominal N = 20 from x_init in the sinusoid wind: both closed loops apply the same
    inputs for the first 18 samples (at sample 19 the two solvers pick different local
    optima of the multi-modal economic problem, so the comparison stops there)."""
    steps = 18
    T_ip, H_ip, r_ip, _ = closed_loop(EconomicNMPC(nominal_desc()), steps)
    T_f, H_f, r_f, _ = closed_loop(FastEconomicNMPC(nominal_desc(), CONVERGED), steps)
    assert all(r.success for r in r_f)
    assert all(math.isfinite(r.u) and abs(r.u) <= 10.0 for r in r_f)
    assert np.abs(np.array([r.u for r in r_f]) - [r.u for r in r_ip]).max() < 0.02
    assert T_f.mean() == pytest.approx(T_ip.mean(), rel=1e-3)
    assert H_f.min() >= min(H_ip.min(), H_MIN) - 0.5


def test_failed_fast_step_falls_back_to_ipopt_and_is_flagged():
    # An impossible defect tolerance makes every fast step fail its acceptance test.
    fast = FastEconomicNMPC(nominal_desc(), FastNMPCOptions(max_iter=1, prepare_iter=0,
                                                            tol_dynamics=1e-14))
    _, _, results, _ = closed_loop(fast, 3)
    assert results[0].status.startswith('cold_start') and not results[0].fallback
    for r in results[1:]:
        assert r.fallback and r.status.startswith('ipopt_fallback')
        assert r.success and math.isfinite(r.u) and abs(r.u) <= 10.0


def test_advanced_step_prepares_at_the_ipopt_solution_for_the_predicted_state():
    """prepare_solver='ipopt': the preparation solves the NLP by IPOPT at the predicted
    state; a step from exactly that state applies IPOPT's first input (RK4 shooting
    against Radau collocation: within 0.02), after at most 2 QP solves."""
    fast = FastEconomicNMPC(nominal_desc(), FastNMPCOptions(prepare_iter=0, max_iter=2,
                                                            prepare_solver='ipopt'))
    sim = sinusoid_plant()
    s = sim.reset()
    compared = 0
    for _ in range(5):
        r = fast.step(s.y)
        s = sim.step(r.u).next
        fast.prepare()
        assert fast.advanced_step_status == 'Solve_Succeeded'
        x_pred = fast._guess.X[0].copy()
        u_ipopt = float(fast.reference._w[fast.reference.nlp.layout.u[0][0]])
        probe = fast._guess.copy()
        fast.workspace.qp.solve(probe, x_pred)
        fast.workspace.qp.apply_step(probe)
        assert float(probe.U[0]) * 10.0 == pytest.approx(u_ipopt, abs=0.02)
        compared += 1
    assert compared == 5


def test_advanced_step_closed_loop_follows_the_ipopt_closed_loop():
    steps = 18
    T_ip, H_ip, r_ip, _ = closed_loop(EconomicNMPC(nominal_desc()), steps)
    fast = FastEconomicNMPC(nominal_desc(), FastNMPCOptions(prepare_iter=0, max_iter=2,
                                                            prepare_solver='ipopt'))
    T_f, H_f, r_f, _ = closed_loop(fast, steps)
    assert all(r.success and not r.fallback for r in r_f)
    assert np.abs(np.array([r.u for r in r_f]) - [r.u for r in r_ip]).max() < 0.05
    assert T_f.mean() == pytest.approx(T_ip.mean(), rel=1e-3)
    assert H_f.min() >= min(H_ip.min(), H_MIN) - 0.5


BACKGROUND = {'prepare_iter': 0, 'max_iter': 2, 'prepare_solver': 'ipopt_background'}


@pytest.mark.parametrize('merge_at', ['prepare', 'step'])
def test_background_ipopt_in_lockstep_is_reproducible_and_follows_the_ipopt_closed_loop(
        merge_at):
    """prepare_solver='ipopt_background', lead 2: one IPOPT solve per 2 samples, each
    waited for at its sample (realtime=False), so two runs give the same inputs; the
    closed loop stays with the converged IPOPT one, whether the plan joins in the
    preparation or at the start of its sample's step."""
    steps = 18
    T_ip, H_ip, r_ip, _ = closed_loop(EconomicNMPC(nominal_desc()), steps)
    runs = []
    for _ in range(2):
        fast = FastEconomicNMPC(nominal_desc(),
                                FastNMPCOptions(**BACKGROUND, background_lead=2,
                                                merge_at=merge_at))
        T_f, H_f, r_f, _ = closed_loop(fast, steps)
        fast.close()
        runs.append([r.u for r in r_f])
        assert all(r.success and not r.fallback for r in r_f)
        # Launched before samples 1, 3, ..., 17; merged before 3, 5, ..., 17.
        assert fast.background_stats['merged'] == 8
        assert fast.background_stats['late'] == 0 and fast.background_stats['discarded'] == 0
        assert np.abs(np.array(runs[-1]) - [r.u for r in r_ip]).max() < 0.1
        assert T_f.mean() == pytest.approx(T_ip.mean(), rel=1e-3)
        assert H_f.min() >= min(H_ip.min(), H_MIN) - 0.5
    assert runs[0] == runs[1]


def test_a_background_plan_started_before_an_ipopt_fallback_is_never_merged_after_it():
    """Lock-step, lead 2, every fast step failing its tolerances: each step is IPOPT's
    re-solve, and the background plan queued then (started from the plan that re-solve
    replaced) is dropped instead of merged a sample later; the next preparation starts
    one from the re-solved plan. The loop is then IPOPT's own."""
    steps = 8
    _, _, r_ip, _ = closed_loop(EconomicNMPC(nominal_desc()), steps)
    fast = FastEconomicNMPC(nominal_desc(), FastNMPCOptions(**BACKGROUND, background_lead=2,
                                                            tol_dynamics=1e-14))
    sim = sinusoid_plant()
    s = sim.reset()
    inputs = []
    for k in range(steps):
        r = fast.step(s.y)
        inputs.append(r.u)
        if k:
            assert r.status.startswith('ipopt_fallback') and r.success
            assert fast.background.job is None
        s = sim.step(r.u).next
        fast.prepare()
        assert fast.background.job is not None and fast.background.job.target == k + 1 + 2
    fast.close()
    stats = fast.background_stats
    assert stats['merged'] == 0
    assert stats['discarded'] == steps - 1
    assert np.abs(np.array(inputs) - [r.u for r in r_ip]).max() < 1e-3


def test_a_flown_ipopt_step_is_retried_after_a_background_solve_whose_retries_failed():
    """The background solves (for predicted states) keep their own retry cooldown: one
    whose retries all failed does not make the IPOPT step flown next skip its retries.
    (Shared, it did: multistage_1_fast on the campaign's draw 4 flew +7.07 into a plan
    9.41 m under h_min at sample 397, and went down to 92.83 m.)"""
    fast = FastEconomicNMPC(nominal_desc(), FastNMPCOptions(**BACKGROUND, background_lead=2,
                                                            tol_dynamics=1e-14),
                            soft_weight=1.0, height='soft', retries=1, retry_cooldown=2)
    ref = fast.reference
    calls = []
    retry = ref._retry
    ref._retry = lambda *args: calls.append(len(calls)) or retry(*args)
    assert fast.step(sinusoid_plant().reset().y).success
    fast.prepare()
    fast.background.wait()
    low = np.radians([15.0, 0.0, 180.0])   # low and diving: no plan is robust
    r_bg, _ = fast.background.solve_ahead(low, fast._guess.copy())
    assert r_bg.infeasible and len(calls) == 1
    assert fast.background.cooldown.left == 2 and ref.cooldown.left == 0
    r = fast.step(low)   # every fast step misses tol_dynamics: IPOPT's step is flown
    fast.close()
    assert r.status.startswith('ipopt_fallback') and r.infeasible
    assert len(calls) == 2 and ref.cooldown.left == 2
    assert fast.background.cooldown.left == 2


def hold_background(fast, seconds):
    """Every background solve of ``fast`` takes at least ``seconds`` longer."""
    solve = fast.background.solve_ahead

    def slow(x, w):
        time.sleep(seconds)
        return solve(x, w)

    fast.background.solve_ahead = slow


def realtime_after_three_samples():
    """A real-time fast controller on the nominal design after 3 samples of the
    sinusoid plant, prepared for the 4th; and the state of that sample."""
    fast = FastEconomicNMPC(nominal_desc(), FastNMPCOptions(), realtime=True)
    sim = sinusoid_plant()
    s = sim.reset()
    for _ in range(3):
        r = fast.step(s.y)
        s = sim.step(r.u).next
        fast.prepare()
    return fast, s


@pytest.mark.parametrize('merge_at', ['prepare', 'step'])
def test_background_ipopt_in_realtime_never_waits_drops_late_solves_and_adapts_its_lead(
        merge_at):
    """realtime=True, samples every Ts on the wall clock: a background solve slower than
    its lead (held 1 s here, lead 1 sample) delays no step or preparation; it is dropped
    when it ends late, and the next solve is for a state far enough ahead
    (1.25 x its measured time, in samples: at least 5) to be merged in time."""
    desc = nominal_desc()
    fast = FastEconomicNMPC(desc, FastNMPCOptions(**BACKGROUND, background_lead=1,
                                                  merge_at=merge_at), realtime=True)
    hold_background(fast, 1.0)
    sim = sinusoid_plant()
    s = sim.reset()
    fast.step(s.y)            # cold start: IPOPT in the foreground
    fast.prepare()
    worst = 0.0
    start = time.perf_counter()
    for k in range(1, 17):
        time.sleep(max(0.0, start + k * desc.Ts - time.perf_counter()))
        t0 = time.perf_counter()
        r = fast.step(s.y)
        s = sim.step(r.u).next
        fast.prepare()
        worst = max(worst, time.perf_counter() - t0)
        assert r.success and not r.fallback
    fast.close()
    assert worst < 0.5
    stats = fast.background_stats
    assert stats['leads'][0] == 1 and stats['discarded'] >= 1 and stats['late'] >= 1
    assert all(t >= 1.0 for t in stats['solve_s'])
    # Each later lead is 1.25 x a median of measured solve times, in samples: at least
    # 1.25 x the 1 s hold, at most 1.25 x the slowest solve (a slow machine adds to both).
    least = math.ceil(1.25 * 1.0 / desc.Ts)
    most = math.ceil(1.25 * max(stats['solve_s']) / desc.Ts)
    assert stats['merged'] >= 1 and len(stats['leads']) >= 2
    assert all(least <= lead <= most for lead in stats['leads'][1:]), (stats, least, most)


def test_close_waits_for_a_running_background_solve_at_most_its_timeout():
    """A node shutting down does not wait for a long background solve: close(timeout)
    returns False after the timeout while the solve (held 1.5 s here) runs, and close()
    waits for it to end."""
    fast = FastEconomicNMPC(nominal_desc(), FastNMPCOptions(**BACKGROUND, background_lead=1),
                            realtime=True)
    hold_background(fast, 1.5)
    s = sinusoid_plant().reset()
    fast.step(s.y)
    fast.prepare()            # launches the held background solve
    t0 = time.perf_counter()
    assert fast.close(timeout=0.2) is False
    assert 0.2 <= time.perf_counter() - t0 < 1.0
    assert fast.close() is True and fast.background.job is None
    assert time.perf_counter() - t0 >= 1.2
    assert fast.close(timeout=0.0) is True


def test_realtime_step_outside_the_tolerances_flies_the_iterate_without_ipopt():
    """realtime=True: a step whose prediction misses h_min by more than tol_height (here
    every step: tol_height 0 on a design whose h_min is above the kite's reach) is not
    re-solved by IPOPT; it flies the fast iterate (or, with tol_height 0, the shifted plan
    where that flies any higher), flagged fallback and infeasible."""
    desc = OCPDescription(model=KiteModel.create(), tree=nominal_desc().tree, h_min=400.0)
    fast = FastEconomicNMPC(desc, FastNMPCOptions(tol_height=0.0), realtime=True,
                            height='soft', soft_weight=1.0, retries=0)
    sim = sinusoid_plant()
    s = sim.reset()
    fast.step(s.y)            # cold start: IPOPT in the foreground

    def no_ipopt(*args):
        raise AssertionError('IPOPT called in a real-time step')

    fast._ipopt_step = no_ipopt
    for _ in range(5):
        fast.prepare()
        r = fast.step(s.y)
        s = sim.step(r.u).next
        assert r.fallback and r.infeasible
        assert r.status.startswith('realtime_fallback(')
        assert r.status.endswith((':iterate', ':shifted_plan'))
        assert -10.0 <= r.u <= 10.0 and r.predicted_min_height_m < 400.0
        assert r.solve_time_s < 0.5
    fast.close()


def test_realtime_fallback_flies_the_shifted_plan_when_the_iterate_would_fly_lower():
    """Of the iterate and the prepared plan, real time flies the one whose inputs keep
    the kite higher (by more than tol_height) when simulated from the measured state:
    an iterate holding u = -5 for the whole horizon (down to far below h_min) loses to
    the shifted plan; an iterate as good as the plan is flown."""
    fast, s = realtime_after_three_samples()
    bad = fast._guess.copy()
    bad.U[:] = -0.5
    h_bad, roll_bad = fast.workspace.evaluator.rollout(bad, s.y)
    h_plan, roll_plan = fast.workspace.evaluator.rollout(fast._guess, s.y)
    assert h_bad.min() < H_MIN - 20.0 and h_plan.min() > h_bad.min() + 20.0
    r = fast._realtime_fallback(bad, s.y, Feedback(h=h_bad, roll=roll_bad),
                                time.perf_counter())
    assert r.status.endswith(':shifted_plan') and r.fallback and r.success
    assert r.u == pytest.approx(float(fast._guess.U[0]) * 10.0, abs=1e-12)
    assert r.predicted_min_height_m == pytest.approx(h_plan.min(), abs=1e-9)
    assert r.infeasible == (H_MIN - h_plan.min() > fast.options.tol_height)
    # The plan kept is re-anchored at the measurement: its root is the measured state
    # and its states are its inputs simulated from there (no shooting defect), so the
    # next prediction is of the input flown.
    kept = fast._it
    assert kept is not fast._guess and np.array_equal(kept.U, fast._guess.U)
    assert np.array_equal(kept.X[0], s.y) and not np.array_equal(fast._guess.X[0], s.y)
    chk = fast.workspace.evaluator.evaluate(kept, full=False)
    assert np.max(np.abs(chk[:, 0:3] - kept.X[1:])) < 1e-12
    h_kept = heights(fast.desc.model.params.L, kept.X[fast.paths[:, 1:].ravel()])[0]
    assert np.max(np.abs(h_kept - h_plan)) < 1e-9
    same = fast._guess.copy()
    r = fast._realtime_fallback(same, s.y, Feedback(h=h_plan, roll=roll_plan),
                                time.perf_counter())
    assert r.status.endswith(':iterate')
    fast.close()


def test_anchoring_stops_where_the_simulated_plan_leaves_the_state_box(monkeypatch):
    """A plan is anchored (states = its inputs simulated from the measurement) only up
    to the sample before its simulation leaves the state box; later states stay the
    plan's. The floor is raised here so that u = -10 held over the horizon crosses it
    (THETA_FLOOR itself is reached only in a crash)."""
    fast, s = realtime_after_three_samples()
    plan = fast._guess.copy()
    plan.U[fast.inner] = -1.0
    roll = fast.workspace.evaluator.rollout(plan, s.y)[1]
    floor = float(roll[0, fast.N - 3, 0]) + 1e-9
    assert roll[0, 0, 0] > floor > THETA_FLOOR
    monkeypatch.setattr(fast_shooting, 'THETA_FLOOR', floor)
    out = int(np.flatnonzero(roll[0, :, 0] < floor)[0])
    assert 0 < out < fast.N - 1
    low = fast.workspace.evaluator.anchored(plan, s.y)
    nodes = fast.paths[0, 1:]
    assert np.array_equal(low.X[0], s.y)
    assert np.array_equal(low.X[nodes[:out]], roll[0, :out])
    assert np.array_equal(low.X[nodes[out:]], plan.X[nodes[out:]])
    fast.close()


def test_height_check_simulates_the_plan_along_every_scenario():
    """The step's height check flies the plan: every scenario simulated from the measured
    state with the inputs along its path. On a converged plan that equals the plan's own
    states (to 1e-6 m); on a plan with shooting defects it differs by them."""
    fast = FastEconomicNMPC(tree_desc(), CONVERGED)
    sim = sinusoid_plant()
    s = sim.reset()
    fast.step(s.y)
    s = sim.step(fast._it.U[0] * 10.0).next
    fast.prepare()
    r = fast.step(s.y)
    assert not r.fallback and fast.timing['defect'] < 1e-9
    plan = fast._it
    rolled = fast.workspace.evaluator.rollout(plan, s.y)[0]
    own = heights(fast.desc.model.params.L, plan.X[fast.paths[:, 1:].ravel()])[0]
    assert rolled.shape == (fast.paths.shape[0] * fast.N,)
    assert np.max(np.abs(rolled - own)) < 1e-6
    assert abs(r.predicted_min_height_m - rolled.min()) < 1e-9
    # Inputs moved away from the plan's states: the simulation follows the inputs.
    moved = plan.copy()
    moved.U[fast.inner] = np.clip(moved.U[fast.inner] + 0.3, -1.0, 1.0)
    assert np.max(np.abs(fast.workspace.evaluator.rollout(moved, s.y)[0] - own)) > 1.0
    fast.close()


def _fly(options: FastNMPCOptions, realtime: bool, samples: int) -> list:
    """(step result, its timing) of ``samples`` prepared steps after a cold start on the
    sinusoid plant."""
    fast = FastEconomicNMPC(nominal_desc(), options, realtime=realtime)
    sim = sinusoid_plant()
    s = sim.reset()
    fast.step(s.y)                       # cold start
    out = []
    for _ in range(samples):
        fast.prepare()
        r = fast.step(s.y)
        out.append((r, dict(fast.timing)))
        s = sim.step(r.u).next
    fast.close()
    return out


def test_rescue_iterations_take_a_step_missing_the_tolerances_back_inside_them():
    """One SQP iteration leaves a shooting defect above a 1e-9 rad tolerance; without
    rescue iterations such steps fall back, with them they are iterated until inside;
    in real time not once the step has used its budget (here none)."""
    def run(rescue, budget=1.0):
        return _fly(FastNMPCOptions(max_iter=1, prepare_iter=0, tol_dynamics=1e-9,
                                    tol_step=1e-7, rescue_iter=rescue, rescue_budget=budget),
                    True, 6)
    plain = run(0)
    assert all(r.fallback and t['sqp_iterations'] == 1 for r, t in plain)
    assert all(t['defect'] > 1e-9 for _, t in plain)
    rescued = run(6)
    assert all(not r.fallback and r.success for r, _ in rescued)
    assert all(1 < t['sqp_iterations'] <= 7 and t['defect'] <= 1e-9 for _, t in rescued)
    no_budget = run(6, budget=0.0)
    assert all(r.fallback and t['sqp_iterations'] == 1 for r, t in no_budget)


def test_iterations_after_min_iter_run_in_real_time_only_within_the_budget():
    """max_iter 4 with min_iter 2 (tol_step 1e-300: no step converges): lock-step takes
    all 4 iterations; in real time with a budget of 0 every step stops after its 2, with
    a whole sample of budget it takes the 4; bad values are refused by name."""
    def iterations(realtime, budget):
        options = FastNMPCOptions(max_iter=4, min_iter=2, prepare_iter=0, tol_step=1e-300,
                                  rescue_budget=budget)
        return [t['sqp_iterations'] for _, t in _fly(options, realtime, 4)]
    assert iterations(False, 0.0) == [4] * 4
    assert iterations(True, 0.0) == [2] * 4
    assert iterations(True, 1.0) == [4] * 4
    for bad in (0, 5):
        with pytest.raises(SettingsError, match='solver.fast.min_iter'):
            FastNMPCOptions(max_iter=4, min_iter=bad)


def test_a_plan_that_cannot_be_linearised_is_dropped_not_raised():
    """A non-finite iterate (a wild full SQP step) must not reach the eigen-decomposition:
    a step whose second linearisation is not finite falls back to IPOPT; a last plan that
    cannot be linearised in the preparation is dropped, and the next step cold-starts."""
    fast = FastEconomicNMPC(nominal_desc())
    sim = sinusoid_plant()
    s = sim.reset()
    fast.step(s.y)
    fast.prepare()
    ev = fast.workspace.evaluator
    evaluate = ev.evaluate
    calls = []

    def broken_after_first(it, full=True):
        out = evaluate(it, full)
        calls.append(full)
        return np.full_like(out, np.nan) if full and len(calls) == 1 else out

    ev.evaluate = broken_after_first
    r = fast.step(s.y)
    assert r.fallback and r.status.startswith('ipopt_fallback(not_finite)')
    ev.evaluate = evaluate
    fast._it.X[5] = np.inf
    fast.prepare()
    r = fast.step(s.y)
    assert r.status.startswith('cold_start') and math.isfinite(r.u)


def test_background_solve_errors_reach_the_caller():
    fast = FastEconomicNMPC(nominal_desc(), FastNMPCOptions(**BACKGROUND, background_lead=1))

    def broken(x, w):
        raise ValueError('no solver')

    fast.background.solve_ahead = broken
    sim = sinusoid_plant()
    s = sim.reset()
    fast.step(s.y)
    fast.prepare()            # launches the broken solve
    fast.step(s.y)
    with pytest.raises(RuntimeError, match='background IPOPT solve failed.*no solver'):
        fast.prepare()


def test_fast_options_name_the_field_and_the_allowed_values():
    with pytest.raises(SettingsError, match='solver.fast.prepare_solver.*ipopt_background'):
        FastNMPCOptions(prepare_solver='threads')
    with pytest.raises(SettingsError, match='solver.fast.background_lead'):
        FastNMPCOptions(background_lead=0)
    with pytest.raises(SettingsError, match='solver.fast.rescue_iter'):
        FastNMPCOptions(rescue_iter=-1)
    with pytest.raises(SettingsError, match='solver.fast.rescue_budget'):
        FastNMPCOptions(rescue_budget=2.0)
    with pytest.raises(SettingsError, match=r'solver.fast.lead_margin.*\[1, 10\]'):
        FastNMPCOptions(lead_margin=0.5)
    with pytest.raises(SettingsError, match='solver.fast.adaptive_lead.*true or false'):
        FastNMPCOptions(adaptive_lead='yes')
    with pytest.raises(SettingsError, match="solver.fast.merge_at.*'step'"):
        FastNMPCOptions(merge_at='feedback')
    values = {'E0': [3.0, 7.0], 'c_tilde': [0.005, 0.04], 'v0': [5.0, 15.0]}
    shared = OCPDescription(model=KiteModel.create(), tree=ScenarioTree.build(
        12, values, robust_horizon=1, shared_inputs=3))
    with pytest.raises(SettingsError, match='shared_inputs.*solver.backend fast'):
        FastEconomicNMPC(shared, FastNMPCOptions(compile=False))


def test_collocation_shooting_map_solves_the_collocation_equations_with_exact_derivatives():
    """integrator='collocation': the end state is the design's Radau collocation step
    (checked against casadi's Newton rootfinder on the same equations, to 1e-10), A and
    B are its Jacobians and H the Hessian of c + pi' F (central differences, 1e-6)."""
    from kite_control.ocp.transcription import collocation_coefficients
    desc = nominal_desc(N=2)
    fast = FastEconomicNMPC(desc, FastNMPCOptions(integrator='collocation', compile=False))
    f = fast.functions.edge
    p = np.array([5.0, 0.028, 10.0])
    pi = np.array([0.3, -0.7, 0.2])

    def edge(z):
        inp = np.concatenate([z[1:4], z[:1], p, [1.0], pi])
        out = np.asarray(f(np.tile(inp[:, None], (1, f.size2_in(0)))))[:, 0]
        F, A, B = out[0:3], out[3:12].reshape(3, 3, order='F'), out[12:15]
        gc, H = out[16:20], out[20:36].reshape(4, 4, order='F')
        return F, np.column_stack([B, A]), gc, H

    z0 = np.array([0.4, 0.45, 0.3, -0.2])   # [u / u_max, theta, phi, psi]
    F, J, gc, H = edge(z0)
    # The same collocation equations solved by casadi's rootfinder.
    C, D, _ = collocation_coefficients(desc.degree, desc.scheme)
    d, h = desc.degree, desc.Ts
    Z = ca.SX.sym('Z', 3 * d)
    x0 = ca.DM(z0[1:4])
    pts = [x0] + [Z[3 * j:3 * j + 3] for j in range(d)]
    G = ca.vertcat(*[h * desc.model.ode(pts[j], desc.u_max * z0[0], p)
                     - sum(C[r, j] * pts[r] for r in range(d + 1)) for j in range(1, d + 1)])
    rf = ca.rootfinder('rf', 'newton', ca.Function('g', [Z], [G]), {'abstol': 1e-14})
    Zs = np.asarray(rf(np.tile(z0[1:4], d))).ravel()
    x_end = D[0] * z0[1:4] + sum(D[j + 1] * Zs[3 * j:3 * j + 3] for j in range(d))
    assert np.abs(F - x_end).max() < 1e-10
    eps = 1e-6
    for i in range(4):
        dz = np.zeros(4)
        dz[i] = eps
        Fp, Jp, gcp, _ = edge(z0 + dz)
        Fm, Jm, gcm, _ = edge(z0 - dz)
        np.testing.assert_allclose((Fp - Fm) / (2 * eps), J[:, i], atol=1e-6)
        grad_p, grad_m = gcp + Jp.T @ pi, gcm + Jm.T @ pi
        np.testing.assert_allclose((grad_p - grad_m) / (2 * eps), H[:, i], atol=1e-6)


def test_fast_fallback_on_a_soft_design_reports_an_unavoidable_violation_as_infeasible():
    """A soft design (the robust designs): the fallback IPOPT solve of a state no input
    can keep above h_min ends softened; the step is infeasible and flies that plan."""
    fast = FastEconomicNMPC(nominal_desc(), FastNMPCOptions(tol_height=0.0),
                            soft_weight=1.0, height='soft', retries=0)
    sim = sinusoid_plant()
    assert fast.step(sim.reset().y).success
    fast.prepare()
    r = fast.step(np.radians([15.0, 0.0, 180.0]))   # low and diving
    assert r.fallback and r.infeasible and not r.success
    assert 'softened by' in r.status
    assert r.predicted_min_height_m < H_MIN - 1e-3
    assert math.isfinite(r.u) and abs(r.u) <= 10.0


def test_realtime_background_solves_take_no_soft_retries_unless_configured():
    """In real time each soft retry is one more full IPOPT solve that the background plan
    waits for: capped at realtime_retries (0 by default); lock-step keeps the design's."""
    def reference_retries(realtime, **options):
        fast = FastEconomicNMPC(tree_desc(), FastNMPCOptions(compile=False, **options),
                                realtime=realtime, height='soft', soft_weight=1.0, retries=8)
        return fast.reference.retries

    assert reference_retries(False) == 8
    assert reference_retries(True) == 0
    assert reference_retries(True, realtime_retries=3) == 3
    assert reference_retries(True, realtime_retries=None) == 8


def test_the_slow_computer_emulation_spends_the_rescue_budget_factor_times_as_fast():
    """Under ``set_compute_slowdown(f)`` a real-time step's rescue iterations stop once f
    times their compute time has used up ``rescue_budget`` x Ts (on a computer f times
    slower the same iterations take that long); lock-step has no budget."""
    o = FastNMPCOptions(compile=False, rescue_iter=2, rescue_budget=0.25)
    lock = FastEconomicNMPC(nominal_desc(), o)
    rt = FastEconomicNMPC(nominal_desc(), o, realtime=True)
    assert lock._limits.rescue_budget_s is None
    assert rt._limits.rescue_budget_s == pytest.approx(0.25 * 0.3)
    rt.set_compute_slowdown(4.0)
    assert rt._limits.rescue_budget_s == pytest.approx(0.25 * 0.3 / 4.0)
    assert rt.background.slowdown == 4.0
    assert (rt._limits.max_iter, rt._limits.rescue_iter) == (o.max_iter, 2)


def test_realtime_background_ipopt_takes_the_realtime_options_on_top_of_the_design():
    """In real time the background IPOPT solve (polished by SQP iterations afterwards)
    takes ``realtime_ipopt`` on top of the design's settings (multistage_1_fast: tol
    1e-5, mu_init 1e-3, so it ends within a short lead); lock-step keeps the design's."""
    base = IpoptOptions(tol=1e-8, extra={'acceptable_iter': 5})
    fast = FastNMPCOptions(compile=False, ipopt=base,
                           realtime_ipopt={'tol': 1e-5, 'mu_init': 1e-3})
    lock = FastEconomicNMPC(nominal_desc(), fast)
    rt = FastEconomicNMPC(nominal_desc(), fast, realtime=True)
    assert lock.reference.ipopt == base
    assert rt.reference.ipopt.tol == 1e-5
    assert rt.reference.ipopt.extra == {'acceptable_iter': 5, 'mu_init': 1e-3}
    plain = FastEconomicNMPC(nominal_desc(), FastNMPCOptions(compile=False, ipopt=base),
                             realtime=True)
    assert plain.reference.ipopt == base
    shipped = load_controller_settings('multistage_1_fast').solver.options['fast']
    assert shipped['realtime_ipopt'] == {'tol': 1e-5, 'mu_init': 1e-3}
    with pytest.raises(SettingsError, match='solver.fast.realtime_ipopt.tol'):
        FastNMPCOptions(realtime_ipopt={'tol': 0.0})
    with pytest.raises(SettingsError, match='solver.fast.realtime_ipopt.*mapping'):
        FastNMPCOptions(realtime_ipopt=[1e-5])
    with pytest.raises(SettingsError, match=r'solver.fast.realtime_retries.*\[0, 8\]'):
        FastNMPCOptions(realtime_retries=9)

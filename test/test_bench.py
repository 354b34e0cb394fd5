"""kite-bench: short runs of our side, the JSON's shape, bad input, do-mpc optional.

The do-mpc tests run only where do-mpc is installed (``pip install .[bench]``); the
rest of the suite never imports it.
"""

import contextlib
import dataclasses
import io
import json
import sys
import time

import numpy as np
import pytest

from kite_control.design.factory import build_controller
from kite_control.design.settings import load_controller_settings
from kite_control.experiments import bench, bench_report
from kite_control.experiments.bench import benchmark, format_report, main
from kite_plant.params import SettingsError

STEPS = 3
SUMMARY_KEYS = {'median_s', 'p95_s', 'max_s', 'avg_thrust_kN', 'min_height_m',
                'time_below_h_min_s', 'failed_steps', 'infeasible_steps', 'fallback_steps',
                'steps', 'path', 'warmup', 'solver_median_s', 'iterations_median'}
X_INIT = np.radians([20.0, 30.0, 0.0])


@pytest.fixture(scope='module')
def report():
    """``kite-bench --json --steps 3`` on our IPOPT path, both designs, do-mpc made
    unimportable (so the report must say why it is missing, installed or not)."""
    out = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
        mp.setitem(sys.modules, 'do_mpc', None)          # import do_mpc -> ImportError
        mp.delitem(sys.modules, 'kite_control.experiments.dompc_peer', raising=False)
        main(['--json', '--steps', str(STEPS), '--no-fast', '--quiet'])
    return json.loads(out.getvalue())


def test_json_has_ours_for_both_designs_with_every_figure(report):
    assert set(report) >= {'ours', 'do_mpc', 'ratio_do_mpc_over_ours', 'ours_paths', 'notes',
                           'config'}
    assert set(report['ours']) == {'standard_1', 'multistage_1'}
    for name, s in report['ours'].items():
        assert SUMMARY_KEYS <= set(s), name
        assert s['steps'] == STEPS and s['path'] == 'ipopt'
        assert 0.0 < s['median_s'] <= s['p95_s'] <= s['max_s']
        # Five samples from x_init climbing for thrust: well above zero, below the
        # 1000 kN no kite of 300 m^2 reaches at these winds.
        assert 50.0 < s['avg_thrust_kN'] < 1000.0
        assert s['min_height_m'] == pytest.approx(400 * np.sin(X_INIT[0]) * np.cos(X_INIT[1]),
                                                  abs=1e-9)   # the start is the lowest point
        assert s['failed_steps'] == 0 and s['infeasible_steps'] == 0
        assert s['warmup']['success'] is True
        # Where the step's time went: IPOPT solves (at least one a step), iterations,
        # and the evaluations' share of the solve time (the rest is linear algebra).
        d = s['breakdown']
        assert d['solves_per_step_mean'] >= 1.0 and d['iterations_per_step_median'] >= 1
        assert d['retried_steps'] <= STEPS and 0.0 < d['evaluation_time_share'] < 1.0
    assert report['ours_paths']['ipopt'] == report['ours']
    # The estimator's cost per sample, timed beside the IPOPT step in the same loop.
    for name, e in report['estimator'].items():
        assert e['samples'] == STEPS and 0.0 < e['median_s'] <= e['max_s']
        assert e['median_over_ipopt_step'] == pytest.approx(
            e['median_s'] / report['ours'][name]['median_s'])
    assert report['config']['steps'] == STEPS
    assert report['config']['true'] == {'E0': 5.0, 'c_tilde': 0.028}


def test_without_dompc_the_ratio_is_null_and_the_note_gives_the_install_command(report):
    assert report['do_mpc'] is None
    assert report['ratio_do_mpc_over_ours'] == {'standard_1': None, 'multistage_1': None}
    note = report['notes']['do_mpc']
    assert 'not installed' in note
    assert 'pip install .[bench]' in note and 'requirements-bench.txt' in note
    assert report['notes']['fast'] == 'skipped (--no-fast)'


def test_text_report_lists_each_design_and_the_missing_peer(report):
    text = format_report(report)
    assert 'standard_1    ours (IPOPT)' in text and 'multistage_1  ours (IPOPT)' in text
    assert 'no do-mpc ratio' in text and 'pip install .[bench]' in text
    assert 'warm-up solve at t = 0' in text
    assert 'multistage_1 estimator (EKF, beside ours (IPOPT))' in text


def test_fast_path_is_timed_or_its_absence_explained():
    r = benchmark(['standard_1'], 1, use_fast=True, use_dompc=False)
    fast = r['ours_paths']['fast']
    if fast is None:
        assert any(k.startswith('fast') for k in r['notes']), r['notes']
    else:
        assert fast['standard_1']['steps'] == 1
        assert r['ours']['standard_1']['path'] in ('ipopt', 'fast')
    assert r['config']['fast_clock'] == 'realtime'


class FakeFastController:
    """A fast-path stand-in: ``step`` and ``prepare`` sleep the given times and report
    the given waits for the background solve; ``calls`` and ``took`` record them."""

    def __init__(self, step_s, step_wait_s, prep_s, prep_wait_s):
        self.step_s, self.step_wait_s = step_s, step_wait_s
        self.prep_s, self.prep_wait_s = prep_s, prep_wait_s
        self.last_wait_s = 0.0
        self.calls, self.took = [], []

    def _work(self, name, seconds, wait):
        t0 = time.perf_counter()
        self.calls.append(name)
        time.sleep(seconds)
        self.last_wait_s = wait
        self.took.append(time.perf_counter() - t0)

    def step(self, x):
        from kite_control.solvers.nmpc import StepResult
        self._work('step', self.step_s, self.step_wait_s)
        return StepResult(u=0.0, status='fake', success=True, infeasible=False,
                          fallback=False, iterations=1, solve_time_s=0.02,
                          predicted_min_height_m=110.0, predicted_avg_thrust_kN=250.0)

    def prepare(self):
        self._work('prepare', self.prep_s, self.prep_wait_s)


def test_fast_contender_prepares_after_its_step_and_waits_are_not_counted():
    """As in the controller node: step (command out), plant sample, then the
    preparation for the next sample; time spent waiting for the background solve in
    either is left out of the controller's work per sample."""
    ctrl = FakeFastController(step_s=0.02, step_wait_s=0.015, prep_s=0.03, prep_wait_s=0.02)
    calls, took = ctrl.calls, ctrl.took
    c = bench.Contender('ours_fast', 'fake', ctrl, bench.make_plant(0.3), 0.0,
                        lambda r: r.solve_time_s, prepare=ctrl.prepare)
    c.take_step()
    c.take_step()
    assert calls == ['step', 'prepare', 'step', 'prepare']
    assert len(c.thrust_N) == 2 and c.plant.current.k == 2
    for i, (fb, total, wait) in enumerate(zip(c.feedback_s, c.step_s, c.wait_s)):
        t_step, t_prep = took[2 * i], took[2 * i + 1]
        assert wait == pytest.approx(0.035)
        assert fb == pytest.approx(t_step - 0.015, abs=2e-3)
        assert total == pytest.approx(t_step - 0.015 + t_prep - 0.02, abs=4e-3)


def test_realtime_fast_steps_are_paced_at_Ts_and_the_sleep_is_not_work():
    """On the real clock a sample's step starts Ts after the previous one, so the
    background solve gets the wall time it would get there; the time slept before a
    step is reported apart and not counted as the controller's work."""
    from kite_control.solvers.nmpc import StepResult
    starts = []

    class Controller:
        def step(self, x):
            starts.append(time.perf_counter())
            return StepResult(u=0.0, status='fake', success=True, infeasible=False,
                              fallback=False, iterations=1, solve_time_s=0.001,
                              predicted_min_height_m=110.0, predicted_avg_thrust_kN=250.0)

    Ts = 0.05
    c = bench.Contender('ours_fast', 'fake', Controller(), bench.make_plant(0.3), 0.0,
                        lambda r: r.solve_time_s, pace_s=Ts)
    for _ in range(4):
        c.take_step()
    gaps = np.diff(starts)
    assert gaps.min() >= Ts - 1e-4, gaps          # never sooner than Ts
    assert c.paced_s[0] == 0.0 and min(c.paced_s[1:]) > 0.5 * Ts
    assert max(c.step_s) < 0.5 * Ts               # the sleep is not the controller's work
    s = bench_report.summarize(c, 100.0, 0.3)
    assert s['paced']['Ts_s'] == Ts and s['paced']['steps_past_Ts'] == 0
    assert s['paced']['slept_median_s'] > 0.5 * Ts
    # Without pacing (lock-step) the steps follow one another at once.
    starts.clear()
    free = bench.Contender('ours_fast', 'fake', Controller(), bench.make_plant(0.3), 0.0,
                           lambda r: r.solve_time_s)
    for _ in range(3):
        free.take_step()
    assert np.diff(starts).max() < Ts and 'paced' not in bench_report.summarize(free, 100.0, 0.3)


def test_bad_fast_clock_is_refused_by_name(capsys):
    with pytest.raises(SystemExit) as exc:
        main(['--fast-clock', 'wall'])
    assert exc.value.code == 2
    assert "'realtime', 'lockstep'" in capsys.readouterr().err


@pytest.mark.parametrize('steps', ['0', '-3', 'ten', '100001'])
def test_bad_step_count_is_refused_with_the_allowed_range(steps, capsys):
    with pytest.raises(SystemExit) as exc:
        main(['--steps', steps])
    assert exc.value.code == 2
    assert 'an integer in [1, 100000]' in capsys.readouterr().err


def test_unknown_design_is_refused_before_any_work(capsys):
    with pytest.raises(SystemExit) as exc:
        main(['--designs', 'standard_9', '--quiet'])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert 'standard_9' in err and 'multistage_1' in err


def test_help_names_the_install_command(capsys):
    with pytest.raises(SystemExit) as exc:
        main(['--help'])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert '--steps' in out and 'requirements-bench.txt' in out


def test_json_ready_replaces_nan_so_the_report_is_strict_json():
    cleaned = bench_report.json_ready({'a': float('nan'), 'b': [np.float64(1.5), np.inf],
                                       'c': np.int64(2)})
    assert json.dumps(cleaned, allow_nan=False) == '{"a": null, "b": [1.5, null], "c": 2}'


# ---------------------------------------------------------------------------- do-mpc
@pytest.fixture(scope='module')
def standard_pair():
    pytest.importorskip('do_mpc')
    from kite_control.experiments.dompc_peer import DompcNMPC
    settings = load_controller_settings('standard_1')
    return build_controller(settings), DompcNMPC.from_settings(settings)


def test_dompc_nlp_has_our_objective_and_is_feasible_at_our_solution(standard_pair):
    ours, peer = standard_pair
    ours.reset()
    r = ours.step(X_INIT)
    assert r.success
    opt_x = peer.opt_x_from(ours.nlp, ours._w)
    # The same objective to round-off (our objective is -avg thrust / 1e5).
    assert -peer.objective_at(opt_x, X_INIT) * 100.0 == pytest.approx(
        r.predicted_avg_thrust_kN, abs=1e-9)
    assert peer.max_violation_at(opt_x, X_INIT) < 1e-8


def test_dompc_height_rows_cover_samples_1_to_N_not_the_measured_state(standard_pair):
    _, peer = standard_pair
    mpc = peer.mpc
    tvp = np.asarray(mpc.tvp_fun(0.0)['_tvp', :, 'h_min'], dtype=float).ravel()
    assert tvp[0] == -1e4 and np.all(tvp[1:] == 100.0)     # set_nl_cons on samples 0..N-1
    lbg = np.asarray(mpc.nlp_cons_lb).ravel()
    assert np.count_nonzero(lbg == 100.0) == 1               # sample N, one scenario
    # Collocation of the design's degree (do-mpc's default is 2).
    assert mpc.settings.collocation_deg == 3 and mpc.settings.collocation_ni == 1


def test_dompc_after_warm_up_reaches_our_optimum_at_x_init(standard_pair):
    ours, peer = standard_pair
    ours.reset()
    ours.step(X_INIT)
    r_ours = ours.step(X_INIT)
    peer.reset()
    peer.step(X_INIT)                      # do-mpc's cold start (constant guess)
    r_peer = peer.step(X_INIT)
    assert r_ours.success and r_peer.success
    assert r_peer.u == pytest.approx(r_ours.u, abs=1e-4)
    assert r_peer.predicted_avg_thrust_kN == pytest.approx(r_ours.predicted_avg_thrust_kN,
                                                           abs=1e-3)
    assert r_peer.predicted_min_height_m >= 100.0 - 1e-5


@pytest.mark.parametrize('glide', [None, 2.0], ids=['u_max', 'min_glide_ratio'])
def test_dompc_multistage_tree_maps_onto_ours(glide):
    pytest.importorskip('do_mpc')
    from kite_control.experiments.dompc_peer import DompcNMPC
    settings = dataclasses.replace(load_controller_settings('multistage_1_weighted'),
                                   min_glide_ratio=glide)
    ours, peer = build_controller(settings), DompcNMPC.from_settings(settings)
    assert peer.weighted   # the variant weighs its v0 = 5 and v0 = 15 scenarios 9 : 1
    r = ours.step(X_INIT)
    assert r.success
    opt_x = peer.opt_x_from(ours.nlp, ours._w)
    assert -peer.objective_at(opt_x, X_INIT) * 100.0 == pytest.approx(
        r.predicted_avg_thrust_kN, abs=1e-9)
    # Our converged point in do-mpc's NLP: IPOPT's tol 1e-8 is on its scaled problem;
    # with every input held to 5 (min_glide_ratio 2) a height ends 6e-7 m below h_min.
    assert peer.max_violation_at(opt_x, X_INIT) < 1e-6
    lbg = np.asarray(peer.mpc.nlp_cons_lb).ravel()
    assert np.count_nonzero(lbg == settings.model.h_min) == 8  # sample N of each scenario
    if glide is not None:
        # Every input of every scenario within our bound sqrt((3 - 2) / 0.04) = 5 (the
        # smallest of the scenarios): a later input of the E0 = 7 scenarios at 6 is
        # outside do-mpc's input bounds by 1.
        assert abs(r.u) <= 5.0 + 1e-9
        w = np.array(ours._w, dtype=float)
        s7 = next(s for s in range(8) if ours.desc.tree.parameters(s, 5)[0] == 7.0)
        w[ours.nlp.layout.u[s7][5]] = 6.0
        beyond = peer.opt_x_from(ours.nlp, w)
        assert peer.max_violation_at(beyond, X_INIT) == pytest.approx(1.0, abs=1e-9)


def test_dompc_refuses_unequal_weights_beyond_robust_horizon_1():
    pytest.importorskip('do_mpc')
    from kite_control.experiments.dompc_peer import DompcNMPC, UnsupportedByDompc
    settings = dataclasses.replace(load_controller_settings('multistage_1'), horizon=4,
                                   robust_horizon=2, weights=list(range(1, 65)))
    with pytest.raises(UnsupportedByDompc, match='robust horizon 1'):
        DompcNMPC.from_settings(settings)


def test_bench_with_dompc_reports_its_figures_and_the_ratio():
    pytest.importorskip('do_mpc')
    r = benchmark(['standard_1'], 2, use_fast=False, use_dompc=True)
    d = r['do_mpc']['standard_1']
    assert SUMMARY_KEYS <= set(d) and d['steps'] == 2 and d['path'] == 'do-mpc'
    ratio = r['ratio_do_mpc_over_ours']['standard_1']
    assert ratio == pytest.approx(d['median_s'] / r['ours']['standard_1']['median_s'])
    # Same formulation, same plant, two steps from x_init: the same inputs to 1e-3,
    # so the same thrust to well under 0.1 kN.
    assert d['avg_thrust_kN'] == pytest.approx(r['ours']['standard_1']['avg_thrust_kN'], abs=0.1)


def test_the_slow_computer_emulation_stretches_steps_preparations_and_background_solves():
    """--compute-slowdown F: each step and preparation takes F times its compute time
    (waits for the background solve excluded), each background solve ends F times its
    compute time after it started."""
    from kite_control.solvers.fast.background import BackgroundSolve
    ctrl = FakeFastController(step_s=0.02, step_wait_s=0.01, prep_s=0.02, prep_wait_s=0.0)
    took = ctrl.took
    c = bench.Contender('ours_fast_slowed', 'fake', ctrl, bench.make_plant(0.3), 0.0,
                        lambda r: r.solve_time_s, prepare=ctrl.prepare, slowdown=3.0)
    t0 = time.perf_counter()
    c.take_step()
    wall = time.perf_counter() - t0
    work_step, work_prep = took[0] - 0.01, took[1]
    assert c.feedback_s[0] == pytest.approx(3 * work_step, abs=3e-3)
    assert c.step_s[0] == pytest.approx(3 * (work_step + work_prep), abs=6e-3)
    assert wall >= c.step_s[0] + 0.01 - 1e-3                          # it really slept
    job = BackgroundSolve(time.sleep, (0.05,), target=3, slowdown=3.0)
    assert not job.wait(0.1) and job.wait(1.0)
    assert job.elapsed_s == pytest.approx(0.15, abs=0.03)


def test_bench_flies_the_fast_path_slowed_beside_the_unslowed_one():
    r = benchmark(['standard_1'], 2, use_fast=True, use_dompc=False, slowdown=4.0)
    assert r['config']['compute_slowdown'] == 4.0
    fast, slow = r['ours_paths']['fast']['standard_1'], r['fast_slowed']['standard_1']
    assert fast['compute_slowdown'] == 1.0 and slow['compute_slowdown'] == 4.0
    assert slow['steps'] == fast['steps'] == 2 and slow['avg_thrust_kN'] > 0
    assert 'standard_1: fast path 4x slowed against unslowed' in format_report(r)
    with pytest.raises(SettingsError, match='compute_slowdown'):
        benchmark(['standard_1'], 2, use_fast=True, use_dompc=False, slowdown=0.5)

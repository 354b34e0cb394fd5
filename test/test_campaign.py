"""The campaign's draws (reproducible, in range, recoverable starts) and its intervals
(Wilson, paired bootstrap) against hand-computed values; the report from summaries."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from kite_control.experiments.campaign import (INSIDE, OUTSIDE, START_DEG, StartCheck,
                                               draw_campaign, grid_file, paired_bootstrap,
                                               wilson)
from kite_control.experiments.campaign_report import campaign_report, markdown, write_report
from kite_control.experiments.study import load_grid

H_MIN = 100.0


def test_draws_are_a_pure_function_of_the_seed_and_lie_in_their_ranges():
    a = draw_campaign(12, seed=7, outside=0.25)
    assert a == draw_campaign(12, seed=7, outside=0.25)
    assert a != draw_campaign(12, seed=8, outside=0.25)
    assert draw_campaign(6, seed=7)[:6] == list(draw_campaign(12, seed=7))[:6]
    assert sum(d.outside for d in a) == 3
    check = StartCheck(H_MIN)
    for d in a:
        box = OUTSIDE if d.outside else INSIDE
        assert box['E0'][0] <= d.E0 <= box['E0'][1]
        assert box['c_tilde'][0] <= d.c_tilde <= box['c_tilde'][1]
        inside = (INSIDE['E0'][0] <= d.E0 <= INSIDE['E0'][1]
                  and INSIDE['c_tilde'][0] <= d.c_tilde <= INSIDE['c_tilde'][1])
        assert inside != d.outside
        w = d.wind
        assert 7 <= w['mean'] <= 13 and 0 <= w['amplitude'] <= 5
        assert 0.05 <= w['frequency'] <= 0.2 and -math.pi <= w['phase'] <= math.pi
        assert 0 <= w.get('turbulence', {}).get('intensity', 0.0) <= 0.15
        for v, key in zip(d.x0_deg, ('theta', 'phi', 'psi')):
            assert START_DEG[key][0] <= v <= START_DEG[key][1]
        theta, phi = np.radians(d.x0_deg[:2])
        assert 400.0 * math.sin(theta) * math.cos(phi) >= H_MIN + 5.0
        assert check(d.x0_deg)


def test_a_start_heading_into_the_water_is_not_kept():
    # 107 m heading down (SPEC section 4): standard_1 was in the water within 13 s
    assert not StartCheck(H_MIN)((20.0, -38.0, 178.0))
    assert StartCheck(H_MIN)((30.0, 0.0, 0.0))


def test_the_draws_make_a_grid_file_that_kite_study_accepts(tmp_path):
    draws = draw_campaign(3, seed=1)
    path = tmp_path / 'draws.yaml'
    path.write_text(yaml.safe_dump(grid_file(draws, ['standard_1'], 15.0, 1), sort_keys=False))
    controllers, cases, duration, _ = load_grid(path)
    assert controllers == ['standard_1'] and duration == 15.0
    assert [c['id'] for c in cases] == ['draw0000', 'draw0001', 'draw0002']
    assert cases[1]['x0_deg'] == list(draws[1].x0_deg)


def test_wilson_interval_against_hand_computed_values():
    # 0 of 40: upper bound z^2 / (n + z^2) = 3.8415 / 43.8415
    p, lo, hi = wilson(0, 40)
    assert p == 0 and lo == 0 and hi == pytest.approx(0.087622, abs=1e-5)
    # 5 of 20: centre (0.25 + 1.9208/20) / (1 + 3.8415/20), half-width by hand
    z = 1.959963984540054
    centre = (0.25 + z * z / 40) / (1 + z * z / 20)
    half = z * math.sqrt(0.25 * 0.75 / 20 + z * z / 1600) / (1 + z * z / 20)
    assert wilson(5, 20) == pytest.approx((0.25, centre - half, centre + half))
    assert wilson(5, 20)[1] == pytest.approx(0.1119, abs=1e-4)
    assert wilson(5, 20)[2] == pytest.approx(0.4687, abs=1e-4)


def test_paired_bootstrap_against_hand_computed_values():
    assert paired_bootstrap([2.0] * 10) == (2.0, 2.0, 2.0)
    assert all(math.isnan(v) for v in paired_bootstrap([]))
    rng = np.random.default_rng(3)
    d = rng.normal(1.5, 4.0, size=400)
    mean, lo, hi = paired_bootstrap(d, seed=1)
    assert mean == pytest.approx(d.mean())
    se = d.std(ddof=1) / math.sqrt(len(d))   # the normal interval by hand
    assert lo == pytest.approx(mean - 1.96 * se, abs=0.1 * se * 1.96)
    assert hi == pytest.approx(mean + 1.96 * se, abs=0.1 * se * 1.96)


def test_the_report_counts_violations_and_pairs_thrust(tmp_path):
    draws = draw_campaign(4, seed=2, outside=0.25)
    results = {}
    for i, d in enumerate(draws):
        results[(d.id, 'standard_1')] = {'avg_thrust_kN': 300.0 + i, 'min_height_m': 99.0,
                                         'time_below_hmin_s': 1.2, 'infeasible_steps': 2,
                                         'steps': 50, 'solve_time_s': {'median': 0.02}}
        results[(d.id, 'multistage_1')] = {'avg_thrust_kN': 290.0 + i, 'min_height_m': 100.2,
                                           'time_below_hmin_s': 0.0, 'infeasible_steps': 0,
                                           'steps': 50, 'solve_time_s': {'median': 0.7}}
    # multistage_1_fast@realtime is listed but none of its runs has finished (a campaign
    # stopped before its real-time twins): the report says so instead of failing
    report = campaign_report(draws, results, ['standard_1', 'multistage_1',
                                              'multistage_1_fast@realtime'])
    s1, ms = (report['controllers'][c]['inside'] for c in ('standard_1', 'multistage_1'))
    assert report['draws'] == {'inside': 3, 'drifts_out': 0, 'outside': 1}
    assert s1['violations'] == 3 and ms['violations'] == 0
    assert ms['violation']['wilson_high'] == pytest.approx(wilson(0, 3)[2])
    assert ms['paired_diff_kN']['mean'] == pytest.approx(-10.0)
    assert ms['paired_diff_kN']['pairs'] == 3
    write_report(report, draws, results, tmp_path)
    assert json.loads((tmp_path / 'campaign.json').read_text())['draws']['outside'] == 1
    assert '| multistage_1_fast@realtime | 0 | no run finished yet |' in (
        tmp_path / 'campaign.md').read_text()
    for name in ('campaign.md', 'campaign.csv', 'campaign_min_height_cdf.png',
                 'campaign_scatter.png', 'campaign_paired.png'):
        assert (tmp_path / name).stat().st_size > 100


def test_variants_are_paired_with_their_base_and_the_estimator_is_scored(tmp_path):
    from kite_control.experiments.campaign_report import variant_base
    names = ['standard_1', 'multistage_1', 'multistage_1_fast', 'multistage_1_adaptive',
             'multistage_1_fast@realtime', 'multistage_2']
    assert [variant_base(c, names) for c in names] == [
        None, None, 'multistage_1', 'multistage_1', 'multistage_1_fast', None]
    draws = draw_campaign(5, seed=3)
    results = {}
    for i, d in enumerate(draws):
        results[(d.id, 'multistage_1')] = {'avg_thrust_kN': 200.0 + i, 'min_height_m': 100.1}
        if i < 4:   # the adaptive tree flew 4 of the 5 draws, one of them below 99.5 m
            results[(d.id, 'multistage_1_adaptive')] = {
                'avg_thrust_kN': 203.0 + i, 'min_height_m': 99.2 if i == 0 else 100.0,
                'estimator': {'estimates': 500,
                              'E0_abs_error': {'at_30s': 0.1 * (i + 1)},
                              'c_tilde_abs_error': {'at_30s': 0.001},
                              'v0_abs_error': {'at_30s': 1.0},
                              'confident_share_after_30s': 0.9}}
    report = campaign_report(draws, results, ['multistage_1', 'multistage_1_adaptive'],
                             reference='multistage_1')
    (pair,) = report['variants']
    assert (pair['variant'], pair['base'], pair['pairs']) == (
        'multistage_1_adaptive', 'multistage_1', 4)
    assert pair['diff_kN_mean'] == pytest.approx(3.0)
    assert pair['variant_violations']['count'] == 1 and pair['base_violations']['count'] == 0
    assert pair['variant_violations']['wilson_low'] == pytest.approx(wilson(1, 4)[1])
    acc = report['estimator']['multistage_1_adaptive']
    assert acc['runs'] == 4 and acc['E0_abs_error_at_30s']['median'] == pytest.approx(0.25)
    assert acc['E0_abs_error_at_30s']['p95'] == pytest.approx(np.percentile([.1, .2, .3, .4], 95))
    assert 'multistage_1' not in report['estimator']
    write_report(report, draws, results, tmp_path)
    md = (tmp_path / 'campaign.md').read_text()
    assert '| multistage_1_adaptive | multistage_1 | 4 | 3.00 [' in md
    assert '| multistage_1_adaptive | 4 | 0.250 / ' in md


def test_a_campaign_plan_flies_every_draw_paired_with_limits_and_realtime_twins():
    from kite_control.experiments.campaign_study import CampaignPlan
    draws = draw_campaign(3, seed=5, noise_std_deg=(0.2, 0.2, 0.5))
    plan = CampaignPlan(draws=draws, controllers=['standard_1', 'multistage_1_fast'],
                        realtime=['multistage_1_fast'], limits={'multistage_1_fast': 2},
                        duration=20.0, seed=5)
    lock, real = plan.runs()
    assert [(d, r.controller) for d, r in lock] == [   # draw by draw: complete pairs first
        ('draw0000', 'standard_1'), ('draw0000', 'multistage_1_fast'),
        ('draw0001', 'standard_1'), ('draw0001', 'multistage_1_fast'),
        ('draw0002', 'standard_1')]
    assert [r.run_id for _, r in real] == ['multistage_1_fast-realtime__draw0000',
                                           'multistage_1_fast-realtime__draw0001']
    tmp = Path('/nonexistent')
    argv = real[0][1].argv(tmp)
    assert argv[argv.index('--clock') + 1] == 'realtime'
    a = lock[2][1].argv(tmp)   # draw0001
    assert a[a.index('--wind-phase') + 1] == repr(draws[1].wind['phase'])
    assert a[a.index('--noise-std') + 1] == '0.2,0.2,0.5'
    assert int(a[a.index('--noise-seed') + 1]) == draws[1].noise_seed
    assert len({d.noise_seed for d in draws}) == 3
    # the noise is drawn apart: the rest of each draw is the same without it
    plain = draw_campaign(3, seed=5)
    assert [(d.E0, d.wind, d.x0_deg) for d in plain] == [(d.E0, d.wind, d.x0_deg) for d in draws]
    assert 'noise_std_deg' not in plain[0].case()
    plain_lock, _ = CampaignPlan(draws=plain, controllers=['standard_1']).runs()
    assert '--noise-std' not in plain_lock[0][1].argv(tmp)
    assert plan.labels == ['standard_1', 'multistage_1_fast', 'multistage_1_fast@realtime']
    # the estimator beside every run, on request; left out of a run's config when off
    est_lock, _ = CampaignPlan(draws=plain, controllers=['standard_1'], estimator='on').runs()
    b = est_lock[0][1].argv(tmp)
    assert b[b.index('--estimator') + 1] == 'on' and est_lock[0][1].config()['estimator'] == 'on'
    assert '--estimator' not in a and 'estimator' not in plain_lock[0][1].config()


def test_a_slowed_twin_flies_the_real_time_draws_again_beside_its_unslowed_twin():
    """``--slowed multistage_1_fast=4``: each real-time draw once more with the controller
    slowed 4x, right after its unslowed twin; its own label, paired with that twin."""
    import argparse

    from kite_control.experiments.campaign_report import variant_base
    from kite_control.experiments.campaign_study import plan_from_args
    from kite_plant.params import SettingsError

    def args(**kw):
        base = {'controllers': 'standard_1,multistage_1_fast',
                'realtime': 'multistage_1_fast', 'draws': 3, 'seed': 5, 'outside': 0.0,
                'noise_std': [0.0] * 3, 'drift_E0': 0.0, 'drift_c_tilde': 0.0,
                'duration': 20.0, 'monitor': 'gate', 'estimator': 'off', 'limit': [],
                'slowed': ['multistage_1_fast=4']}
        return argparse.Namespace(**{**base, **kw})

    plan, _ = plan_from_args(args(limit=['multistage_1_fast@realtime_4x=2']))
    lock, real = plan.runs()
    assert len(lock) == 6
    assert [(d, r.run_id) for d, r in real] == [
        ('draw0000', 'multistage_1_fast-realtime__draw0000'),
        ('draw0000', 'multistage_1_fast-realtime-4x__draw0000'),
        ('draw0001', 'multistage_1_fast-realtime__draw0001'),
        ('draw0001', 'multistage_1_fast-realtime-4x__draw0001'),
        ('draw0002', 'multistage_1_fast-realtime__draw0002')]
    tmp = Path('/nonexistent')
    slow, fast = real[1][1], real[0][1]
    a = slow.argv(tmp)
    assert a[a.index('--compute-slowdown') + 1] == '4.0'
    assert a[a.index('--clock') + 1] == 'realtime'
    assert '--compute-slowdown' not in fast.argv(tmp)
    assert slow.config()['compute_slowdown'] == 4.0 and 'compute_slowdown' not in fast.config()
    # the rest of the run is its unslowed twin's
    assert {k: v for k, v in slow.config().items() if k not in ('run_id', 'compute_slowdown')} \
        == {k: v for k, v in fast.config().items() if k != 'run_id'}
    assert plan.labels[-1] == 'multistage_1_fast@realtime_4x'
    assert variant_base(plan.labels[-1], plan.labels) == 'multistage_1_fast@realtime'
    # a real-time twin takes its design's limit; a slowed twin its real-time twin's
    plan, _ = plan_from_args(args(limit=['multistage_1_fast=1']))
    assert [r.run_id for _, r in plan.runs()[1]] == [
        'multistage_1_fast-realtime__draw0000', 'multistage_1_fast-realtime-4x__draw0000']
    for bad in (['standard_1=4'], ['multistage_1_fast=1'], ['multistage_1_fast=200'],
                ['multistage_1_fast=fast']):
        with pytest.raises(SettingsError, match='slowed.*--realtime'):
            plan_from_args(args(slowed=bad))
    with pytest.raises(SettingsError, match='limit'):
        plan_from_args(args(limit=['multistage_1_fast@realtime_2x=1']))


def test_a_drifting_campaign_flies_the_same_draws_with_the_drift_in_every_run(tmp_path):
    from kite_control.experiments.campaign_study import CampaignPlan
    from kite_plant.params import SettingsError
    drifting = draw_campaign(3, seed=5, drift={'E0_rate': -0.01, 'c_tilde_rate': 0.0})
    plain = draw_campaign(3, seed=5)
    assert [(d.E0, d.c_tilde, d.wind, d.x0_deg) for d in plain] == [
        (d.E0, d.c_tilde, d.wind, d.x0_deg) for d in drifting]
    assert drifting[1].case()['drift'] == {'E0_rate': -0.01} and 'drift' not in plain[1].case()
    (_, run), = CampaignPlan(draws=drifting[:1], controllers=['standard_1']).runs()[0]
    argv = run.argv(Path('/nonexistent'))
    assert argv[argv.index('--drift-E0') + 1] == '-0.01' and '--drift-c-tilde' not in argv
    assert run.config()['drift'] == {'E0_rate': -0.01}
    (_, still), = CampaignPlan(draws=plain[:1], controllers=['standard_1']).runs()[0]
    assert 'drift' not in still.config()        # the runs of earlier campaigns stay finished
    # The report keeps a draw apart whose drift takes its plant out of the box within
    # the flight: of seed 6's first six, E0 4.35, 4.22 and 4.19 end below 3 after 150 s.
    six = draw_campaign(6, seed=6, drift={'E0_rate': -0.01, 'c_tilde_rate': 0.0})
    results = {(d.id, 'standard_1'): {'avg_thrust_kN': 100.0, 'min_height_m': 98.0 if
                                      d.E0 + -0.01 * 150 < 3.0 else 100.0} for d in six}
    report = campaign_report(six, results, ['standard_1'], meta={'duration_s': 150.0})
    assert report['draws'] == {'inside': 3, 'drifts_out': 3, 'outside': 0}
    assert [d.id for d in six if d.drifts_out(150.0)] == ['draw0001', 'draw0002', 'draw0003']
    figures = report['controllers']['standard_1']
    assert figures['inside']['violations'] == 0 and figures['drifts_out']['violations'] == 3
    assert campaign_report(six, results, ['standard_1'], meta={'duration_s': 60.0})[
        'draws']['drifts_out'] == 0                       # E0 >= 3.59 after 60 s
    assert 'drifts out of the box within the flight' in markdown(report)
    assert not any(d.drifts_out(150.0) for d in draw_campaign(6, seed=6))   # no drift
    path = tmp_path / 'draws.yaml'
    path.write_text(yaml.safe_dump(grid_file(drifting, ['standard_1'], 15.0, 5)))
    assert load_grid(path)[1][0]['drift'] == {'E0_rate': -0.01}
    with pytest.raises(SettingsError, match='drift.E0_rate'):
        draw_campaign(3, seed=5, drift={'E0_rate': 2.0})
    bad = yaml.safe_load(path.read_text())
    bad['cases'][0]['drift'] = {'E0': 0.1}
    path.write_text(yaml.safe_dump(bad))
    with pytest.raises(SettingsError, match=r'cases\[0\]\.drift\.E0'):
        load_grid(path)


def _folder(path: Path, draws, runs: dict[str, tuple[float, float]], monitor: str) -> Path:
    """A campaign folder with the draws and complete runs ``run_id -> (thrust, min h)``."""
    path.mkdir()
    (path / 'draws.yaml').write_text(yaml.safe_dump(grid_file(draws, ['standard_1'], 15.0, 5)))
    for run_id, (thrust, low) in runs.items():
        (path / 'runs' / run_id).mkdir(parents=True)
        (path / 'runs' / run_id / 'summary.json').write_text(json.dumps(
            {'complete': True, 'avg_thrust_kN': thrust, 'min_height_m': low,
             'monitor': monitor}))
    return path


def test_kite_study_pair_pairs_designs_of_two_folders_of_the_same_draws(tmp_path, capsys):
    from kite_control.experiments.campaign_study import run_id_prefix
    from kite_control.experiments.study_cli import main
    draws = draw_campaign(3, seed=5)
    a = _folder(tmp_path / 'a', draws, {
        'multistage_1__draw0000': (300.0, 99.8), 'multistage_1__draw0001': (250.0, 99.2),
        'multistage_1__draw0002': (200.0, 100.4),
        'multistage_1_fast-realtime__draw0001': (240.0, 101.0)}, 'observe')
    b = _folder(tmp_path / 'b', draws, {
        'standard_1__draw0000': (290.0, 103.0), 'standard_1__draw0001': (260.0, 102.0)},
        'gate')
    (a / 'runs' / 'multistage_1__draw0002' / 'summary.json').write_text(json.dumps(
        {'complete': False, 'avg_thrust_kN': 1.0, 'min_height_m': 0.0}))   # not finished
    main(['pair', f'{a}:multistage_1', f'{b}:standard_1', '--json'])
    r = json.loads(capsys.readouterr().out)
    assert r['pairs'] == 2 and r['draws'] == ['draw0000', 'draw0001']
    assert r['thrust_diff_kN'] == pytest.approx(0.0)                   # +10 and -10
    assert r['thrust_diff_ci_kN'] == pytest.approx(list(paired_bootstrap([10.0, -10.0])[1:]))
    assert (r['a']['violations'], r['b']['violations']) == (1, 0)      # 99.2 < 99.5
    assert r['a']['violation_ci'] == pytest.approx(list(wilson(1, 2)[1:]))
    assert (r['a']['lowest_m'], r['b']['lowest_m'], r['b']['monitor']) == (99.2, 102.0, 'gate')
    main(['pair', f'{a}:multistage_1_fast@realtime', f'{b}:standard_1'])
    text = capsys.readouterr().out
    assert 'multistage_1_fast@realtime (a) - standard_1 (b): -20.00 kN' in text
    assert '1 paired draws' in text
    assert run_id_prefix('multistage_1_fast@realtime_4x') == 'multistage_1_fast-realtime-4x__'
    other = _folder(tmp_path / 'c', draw_campaign(3, seed=6), {
        'standard_1__draw0000': (290.0, 103.0)}, 'gate')
    for bad, match in (([f'{a}:multistage_1', f'{other}:standard_1'], 'same draws'),
                       ([f'{a}:standard_1', f'{b}:standard_1'], 'none in common'),
                       ([str(a), f'{b}:standard_1'], 'FOLDER:DESIGN'),
                       ([f'{tmp_path}:x', f'{b}:standard_1'], 'no draws.yaml')):
        with pytest.raises(SystemExit) as stop:
            main(['pair', *bad])
        assert stop.value.code == 2 and match in capsys.readouterr().err


def test_a_small_campaign_over_ros_writes_its_files_and_resumes(tmp_path):
    import subprocess
    import sys
    out = tmp_path / 'campaign'
    cmd = [sys.executable, '-m', 'kite_control.experiments.study_cli', 'campaign', '--draws',
           '2', '--seed', '11', '--controllers', 'standard_1', '--duration', '15',
           '--noise-std', '0.1,0.1,0.1', '--out', str(out), '--json', '--jobs', '2']
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    report = json.loads(first.stdout)
    assert report['draws'] == {'inside': 2, 'drifts_out': 0, 'outside': 0}
    assert report['meta']['runs_finished'] == 2 == report['meta']['runs_planned']
    fig = report['controllers']['standard_1']['inside']
    assert fig['runs'] == 2 and fig['steps']['steps'] == 100
    assert set(fig['violation']) == {'p', 'wilson_low', 'wilson_high'}
    assert fig['paired_diff_kN']['pairs'] == 2 and fig['paired_diff_kN']['mean'] == 0.0
    assert fig['thrust_kN']['mean'] > 0 and fig['solve_time_median_s'] > 0
    for name in ('draws.yaml', 'campaign.json', 'campaign.csv', 'campaign.md',
                 'campaign_min_height_cdf.png', 'campaign_scatter.png', 'campaign_paired.png'):
        assert (out / name).stat().st_size > 0, name
    draws = draw_campaign(2, seed=11, noise_std_deg=(0.1, 0.1, 0.1))
    for d in draws:
        run = json.loads((out / 'runs' / f'standard_1__{d.id}' / 'run.json').read_text())
        assert run['true'] == {'E0': d.E0, 'c_tilde': d.c_tilde}
        assert run['wind'] == d.wind and run['x0_deg'] == list(d.x0_deg)
        assert run['noise_std_deg'] == [0.1, 0.1, 0.1] and run['noise_seed'] == d.noise_seed
    rows = (out / 'campaign.csv').read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith('draw,controller')
    # Again: nothing is flown, the report is the same; another seed in this folder is refused.
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    assert again.stderr.count('(resumed') == 2   # (', made by other code' while edited)
    assert json.loads(again.stdout)['controllers'] == report['controllers']
    other = subprocess.run([('12' if a == '11' else a) for a in cmd], capture_output=True,
                           text=True, timeout=60)
    assert other.returncode == 2 and 'out' in other.stderr and 'seed 11' in other.stderr

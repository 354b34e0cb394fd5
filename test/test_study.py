"""kite-study as a user runs it: one kite-run per case, resumable, tables from the runs."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from kite_control.experiments import study
from kite_control.experiments.study import clean
from kite_control.tools.loop import RunConfig

STUDY = [sys.executable, '-m', 'kite_control.experiments.study_cli']


def test_grid_study_runs_each_case_once_writes_the_tables_and_resumes(tmp_path):
    design = tmp_path / 'my_design.yaml'
    design.write_text((Path(__file__).parents[1] / 'config' / 'standard_1.yaml').read_text())
    grid = tmp_path / 'grid.yaml'
    grid.write_text(f'controllers: [{design}]\nduration: 1.5\n'
                    'wind: {kind: sinusoid, mean: 10, amplitude: 5, frequency: 0.1}\n'
                    'cases:\n  - {E0: 5.0, c_tilde: 0.028}\n  - {E0: 7.0, c_tilde: 0.04}\n')
    out = tmp_path / 'study'
    first = subprocess.run(STUDY + ['grid', str(grid), '--out', str(out), '--jobs', '2'],
                           capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    table = json.loads((out / 'grid.json').read_text())
    assert len(table['runs']) == 2
    for row in table['runs']:
        assert row['complete'] and not row['pending'] and row['avg_thrust_kN'] > 0
        summary = json.loads((out / 'runs' / row['run_id'] / 'summary.json').read_text())
        assert summary['steps'] == 5 and summary['avg_thrust_kN'] == row['avg_thrust_kN']
    assert table['run_wall_time_sum_s'] > 0
    assert first.stdout.count('[kite-study]') >= 2
    # Run again: nothing is run, every run is reported as resumed with the same figures.
    again = subprocess.run(STUDY + ['grid', str(grid), '--out', str(out)],
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    assert again.stdout.count('(resumed)') == 2
    assert json.loads((out / 'grid.json').read_text())['runs'] == table['runs']
    # Each run records the code that made it; a run made by other code is reported as
    # such on resume, and run again with --rerun-other-code.
    from kite_control.tools.provenance import code_fingerprint
    first_run = out / 'runs' / table['runs'][0]['run_id'] / 'run.json'
    recorded = json.loads(first_run.read_text())
    assert recorded['code'] == code_fingerprint() and len(recorded['code']['sources_sha256']) == 64
    recorded['code']['sources_sha256'] = '0' * 64
    first_run.write_text(json.dumps(recorded))
    other = subprocess.run(STUDY + ['grid', str(grid), '--out', str(out)],
                           capture_output=True, text=True, timeout=120)
    assert other.returncode == 0, other.stderr
    assert other.stdout.count('(resumed, made by other code)') == 1
    assert other.stdout.count('(resumed)') == 1
    assert json.loads((out / 'grid.json').read_text())['runs_by_other_code'] == [
        table['runs'][0]['run_id']]
    assert '1 of the runs were made by other code' in (out / 'grid.md').read_text()
    rerun = subprocess.run(STUDY + ['grid', str(grid), '--out', str(out), '--rerun-other-code'],
                           capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert rerun.stdout.count('(resumed)') == 1 and rerun.stdout.count(' s)') == 1
    assert json.loads(first_run.read_text())['code'] == code_fingerprint()
    assert json.loads((out / 'grid.json').read_text())['runs_by_other_code'] == []
    # A changed design file makes its finished runs stale: they are run again.
    design.write_text(design.read_text().replace('horizon: 40', 'horizon: 30'))
    changed = subprocess.run(STUDY + ['grid', str(grid), '--out', str(out), '--jobs', '2'],
                             capture_output=True, text=True, timeout=300)
    assert changed.returncode == 0, changed.stderr
    assert changed.stdout.count('(resumed)') == 0 and changed.stdout.count(' s)') == 2


def test_table4_report_only_tabulates_what_exists_and_runs_nothing(tmp_path):
    out = tmp_path / 'empty'
    proc = subprocess.run(STUDY + ['table4', '--out', str(out), '--report-only'],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert '0 of 45 runs finished, 45 pending' in proc.stdout
    result = json.loads((out / 'table4.json').read_text())
    assert result['pending_runs'] == 45 and all(v is None for v in result['average_row'].values())
    assert not (out / 'runs').exists()
    assert (out / 'table4.md').read_text().count('pending') >= 45
    # No figure from runs that have no bag (a figure drawn before is left as it is).
    assert 'table4_trajectories not drawn' in proc.stdout
    assert 'table4_timeseries not drawn' in proc.stdout
    assert not list(out.glob('*.png'))


def test_a_run_with_a_command_timeout_is_not_kept():
    """A lock-step run whose sample 0 was flown without the controller's command (its
    cold start outlasted the plant's start-up timeout) is run again on resume."""
    assert clean({'complete': True, 'command_timeouts': 0})
    assert not clean({'complete': True, 'command_timeouts': 1})
    assert not clean({'complete': False})
    # kite-run gives the first answer at least the command timeout (the study's 900 s).
    assert RunConfig(command_timeout=900.0).plant_parameters()['startup_timeout'] == 900.0
    assert RunConfig().plant_parameters()['startup_timeout'] >= 120.0


def test_table4_average_rows_follow_the_rule_and_the_published_cases(tmp_path):
    """The average-performance row is over the cases where no controller went
    infeasible; the second row over the published study's seven cases, inf. or not."""
    from kite_control.experiments.study import TABLE4_CASES, StudyRun
    from kite_control.experiments.study_tables import TABLE4_PUBLISHED_EXCLUDED, tabulate
    runs, summaries = [], []
    for E0, c in TABLE4_CASES:
        for ctrl, base in (('a', 100.0), ('b', 200.0)):
            runs.append(StudyRun(run_id=f'{ctrl}_{E0}_{c}', controller=ctrl,
                                 true={'E0': E0, 'c_tilde': c}))
            # b goes infeasible on E0 = 3 only; a is never infeasible.
            inf = int(ctrl == 'b' and E0 == 3.0)
            summaries.append({'complete': True, 'avg_thrust_kN': base + E0 + 100 * c,
                              'min_height_m': 100.0, 'time_below_hmin_s': 0.0,
                              'infeasible_steps': inf, 'solve_time_s': {}})
    result = tabulate(tmp_path, 't4', runs, summaries, TABLE4_PUBLISHED_EXCLUDED)
    mean_c = (0.005 + 0.028 + 0.04) / 3
    assert len(result['average_over_cases']) == 6     # E0 = 5 and 7
    assert abs(result['average_row']['a'] - (100 + 6 + 100 * mean_c)) < 1e-9
    assert abs(result['average_row']['b'] - (200 + 6 + 100 * mean_c)) < 1e-9
    published = result['average_row_published_cases']
    assert len(result['published_cases']) == 7
    kept = [(E0, c) for E0, c in TABLE4_CASES if (E0, c) not in TABLE4_PUBLISHED_EXCLUDED]
    assert abs(published['a'] - sum(100 + E0 + 100 * c for E0, c in kept) / 7) < 1e-9
    md = (tmp_path / 't4.md').read_text()
    assert 'average over the published 7 cases' in md


def test_runs_start_with_the_most_expensive_designs_and_report_in_grid_order(
        tmp_path, monkeypatch):
    """Longest first: the 8-scenario N = 60 design, then N = 40 multi-stage, then the
    nominal N = 60, then the nominal N = 40 ones; summaries keep the grid's order."""
    started = []

    def execute(self, run, total):
        started.append(run.controller)
        return {'run_id': run.run_id}

    monkeypatch.setattr(study.Study, '_execute', execute)
    names = ['standard_1', 'standard_2', 'standard_3', 'multistage_1', 'multistage_2']
    runs = study.grid_runs(names, [{'E0': 5.0, 'c_tilde': 0.028}], 150.0, dict(study.SINUSOID),
                           'observe')
    out = study.Study(tmp_path, jobs=1).run_all(runs)
    assert [o['run_id'] for o in out] == [r.run_id for r in runs]
    assert started == ['multistage_2', 'multistage_1', 'standard_3', 'standard_1', 'standard_2']


def test_the_run_files_kept_in_docs_are_not_ignored_by_git():
    """docs/results/<study>/runs/<id>/ holds each finished run's summary (what a resumed
    study reuses); a '.gitignore' pattern 'runs/' once kept it out of the repository."""
    root = Path(__file__).parents[1]
    if not (root / '.git').exists():
        pytest.skip('not a git checkout')
    kept = 'docs/results/table4/runs/multistage_1__E0-3_c_tilde-0.04/summary.json'
    scratch = 'runs/table4/runs/multistage_1__E0-3_c_tilde-0.04/summary.json'
    check = subprocess.run(['git', 'check-ignore', '--no-index', kept, scratch], cwd=root,
                           capture_output=True, text=True)
    assert check.stdout.split() == [scratch]


def test_grid_cases_that_differ_in_the_initial_state_alone_get_their_own_runs_and_rows(tmp_path):
    """An ensemble over initial states: two cases with the same plant need their own
    ids (else they would share run folders), and each keeps its own row in the table."""
    from kite_control.experiments.study import StudyRun, load_grid
    from kite_control.experiments.study_tables import tabulate
    from kite_plant.params import SettingsError
    grid = tmp_path / 'grid.yaml'
    cases = ('  - {E0: 5.0, c_tilde: 0.028, x0_deg: [19.95, 30, 0]}\n'
             '  - {E0: 5.0, c_tilde: 0.028, x0_deg: [20.05, 30, 0]}\n')
    grid.write_text('controllers: [standard_1]\ncases:\n' + cases)
    with pytest.raises(SettingsError, match=r"cases\[1\]\.id .*cases\[0\] would share"):
        load_grid(grid)
    grid.write_text('controllers: [standard_1]\ncases:\n  - {E0: 5.0, c_tilde: 0.028, '
                    'x0_deg: [95, 30, 0]}\n')
    with pytest.raises(SettingsError, match=r'cases\[0\]\.x0_deg\.theta'):
        load_grid(grid)
    grid.write_text('controllers: [standard_1]\ncases:\n  - {E0: 5.0, c_tilde: 0.028, '
                    'id: a/b}\n')
    with pytest.raises(SettingsError, match=r'cases\[0\]\.id'):
        load_grid(grid)
    grid.write_text('controllers: [standard_1, standard_2]\ncases:\n'
                    + cases.replace('0]}', '0], id: low}', 1).replace('0]}\n', '0], id: high}\n'))
    controllers, cases, duration, wind = load_grid(grid)
    runs = study.grid_runs(controllers, cases, duration, wind, 'observe')
    assert [r.run_id for r in runs] == ['standard_1__low', 'standard_2__low',
                                        'standard_1__high', 'standard_2__high']
    summaries = [{'complete': True, 'avg_thrust_kN': v, 'min_height_m': 100.0,
                  'time_below_hmin_s': 0.0, 'infeasible_steps': 0, 'solve_time_s': {}}
                 for v in (270.0, 220.0, 260.0, 230.0)]
    result = tabulate(tmp_path, 'grid', runs, summaries)
    assert [r['case'] for r in result['runs']] == ['low', 'low', 'high', 'high']
    assert result['average_row'] == {'standard_1': 265.0, 'standard_2': 225.0}
    md = (tmp_path / 'grid.md').read_text()
    assert '| low | 270.00 | 220.00 |' in md and '| high | 260.00 | 230.00 |' in md
    csv_rows = (tmp_path / 'grid.csv').read_text().splitlines()
    assert (csv_rows[0].startswith('case,controller,')
            and csv_rows[3].startswith('high,standard_1,'))
    # Cases given by their parameters alone keep the parameters as their label.
    plain = [StudyRun(run_id='standard_1__E0-7_c_tilde-0.04', controller='standard_1',
                      true={'E0': 7.0, 'c_tilde': 0.04})]
    tabulate(tmp_path, 'plain', plain, summaries[:1])
    assert '| 7, 0.04 | 270.00 |' in (tmp_path / 'plain.md').read_text()

"""Every bad input is refused before anything starts: exit 2 (1 for a recovery that
cannot be written), one line on stderr naming the field and what is allowed, no
traceback, no bag or logs folder, no node process."""

from __future__ import annotations

import errno
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from kite_control.bags import writer as recording
from kite_control.design.factory import check_design
from kite_control.design.ipopt_options import check_ipopt_options, ipopt_option_list
from kite_control.design.settings import (ControllerSettings, design_mapping,
                                          load_controller_settings)
from kite_control.tools.bag_cli import main as bag_main
from kite_plant.params import SettingsError
from test_recording import write_run


def call(module: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', module, *args], capture_output=True,
                          text=True, timeout=60, cwd=cwd)


def assert_refused(proc: subprocess.CompletedProcess, *texts: str, code: int = 2) -> str:
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == code, proc.stderr
    assert len(lines) == 1, proc.stderr
    assert 'Traceback' not in proc.stderr
    for text in texts:
        assert text in lines[0], (text, lines[0])
    return lines[0]


def assert_nothing_started(out: Path) -> None:
    assert not (out / 'bag').exists() and not (out / 'logs').exists()
    assert not (out / 'params').exists()


def design_file(tmp_path: Path, base: str, **changes) -> Path:
    data = {'extends': base, **changes}
    path = tmp_path / 'design.yaml'
    path.write_text(yaml.safe_dump(data), encoding='utf-8')
    return path


# ----------------------------------------------------------------------------- kite-run

RUN_CASES = [
    (['--turbulence', 'nan'], ['wind.turbulence.intensity', '--turbulence', '[0, 2]']),
    (['--turbulence', '-5'], ['wind.turbulence.intensity', '[0, 2]']),
    (['--turbulence-length', 'nan'], ['wind.turbulence.length_scale', '[1, 100000]']),
    (['--seed', '-1'], ['wind.turbulence.seed', 'an integer in [0, 2147483647]']),
    (['--noise-std', 'nan,0,0'], ['noise_std_deg.theta', '--noise-std', '[0, 57.2958]']),
    (['--noise-std', '0,-1,0'], ['noise_std_deg.phi', '[0, 57.2958]']),
    (['--noise-seed', '-3'], ['noise_seed', 'an integer in [0, 2147483647]']),
    (['--drift-E0', 'nan'], ['drift.E0_rate', '--drift-E0', '[-1, 1]']),
    (['--drift-c-tilde', '0.5'], ['drift.c_tilde_rate', '[-0.01, 0.01]']),
    (['--command-timeout', 'nan'], ['command_timeout', '--command-timeout', '[0.001, 3600]']),
    (['--command-timeout', '-1'], ['command_timeout', '[0.001, 3600]']),
    (['--wind-mean', 'nan'], ['wind.mean', '(0, 60]']),
    (['--wind', 'constant', '--wind-amplitude', 'nan'], ['wind.amplitude', '[0, 60]']),
    (['--wind-frequency', '-1'], ['wind.frequency', '[0, 100]']),
    (['--duration', 'nan'], ['duration', '(0, 1e+06]']),
    (['--duration', '-3'], ['duration', '(0, 1e+06]']),
    (['--E0', 'nan'], ['E0', '[0.5, 30]']),
    (['--x0', '1,2'], ['--x0', 'three numbers']),
    (['--x0', 'a,b,c'], ['--x0', 'three numbers']),
    (['--x0', '20,nan,0'], ['x0_deg.phi', '[-90, 90]']),
]


@pytest.mark.parametrize('args,texts', RUN_CASES, ids=[' '.join(a) for a, _ in RUN_CASES])
def test_kite_run_refuses_bad_numbers_before_starting(tmp_path, args, texts):
    out = tmp_path / 'run'
    assert_refused(call('kite_control.tools.run', '--out', str(out), *args, cwd=tmp_path), *texts)
    assert not out.exists()


@pytest.mark.parametrize('module,args', [
    ('kite_control.tools.run', []), ('kite_control.experiments.chaos', []),
    ('kite_control.experiments.study_cli', ['table2']), ('kite_control.tools.periodic_cli', [])])
def test_an_out_that_is_an_existing_file_is_refused(tmp_path, module, args):
    (tmp_path / 'afile').write_text('x')
    for out in ('afile', 'afile/sub'):
        proc = call(module, *args, '--out', out, cwd=tmp_path)
        assert_refused(proc, 'out', 'a folder path')
    assert (tmp_path / 'afile').read_text() == 'x'


def test_kite_bench_out_that_is_a_folder_is_refused(tmp_path):
    (tmp_path / 'adir').mkdir()
    assert_refused(call('kite_control.experiments.bench', '--out', 'adir', cwd=tmp_path),
                   'out', 'a file path')


def test_kite_run_domain_id_out_of_range(tmp_path):
    out = tmp_path / 'run'
    line = assert_refused(call('kite_control.tools.run', '--out', str(out), '--domain-id', '300',
                               cwd=tmp_path), 'domain_id')
    assert '232' in line
    assert not out.exists()


STUDY = 'kite_control.experiments.study_cli'


@pytest.mark.parametrize('changes,texts', [
    ({'collocation': {'degre': 5, 'elemnts': 7}}, ['collocation.degre', "'degree'"]),
    ({'weights': [1, 2, 3]}, ['weights', '8 non-negative finite numbers']),
    ({'solver': {'ipopt': {'mu_strateg': 'adaptive'}}},
     ['solver.ipopt.mu_strateg', 'mu_strategy']),
    ({'solver': {'ipopt': {'max_cpu_time': 'fast'}}},
     ['solver.ipopt.max_cpu_time', 'a real number in (0, +inf)']),
    # a design sampling at 0.25 s on the plant's 0.3 s: its plan would not be the plant's
    ({'Ts': 0.25}, ['Ts = 0.25', "the plant's sample time 0.3 s"]),
])
def test_kite_run_refuses_a_bad_design_file_before_starting(tmp_path, changes, texts):
    path = design_file(tmp_path, 'multistage_1', **changes)
    out = tmp_path / 'run'
    assert_refused(call('kite_control.tools.run', '--controller', str(path), '--out', str(out),
                        cwd=tmp_path), *texts)
    assert not out.exists()


def test_the_other_commands_refuse_bad_numbers(tmp_path):
    cases = [
        (STUDY, ['table2', '--out', 'o', '--horizons', '20,x'], 'horizons'),
        (STUDY, ['table4', '--out', 'o', '--duration', 'nan'], 'duration'),
        (STUDY, ['table2', '--out', 'o', '--jobs', '0'], 'jobs'),
        ('kite_control.tools.periodic_cli', ['--Ts', 'nan'], 'Ts'),
        ('kite_control.tools.periodic_cli', ['--samples', 'x'], '--samples'),
        ('kite_control.experiments.bench', ['--steps', '0'], '--steps'),
    ]
    for module, args, field in cases:
        assert_refused(call(module, *args, cwd=tmp_path), field)
    assert not (tmp_path / 'o').exists()


# ----------------------------------------------------------------------------- design files

def with_changes(base: str, **changes) -> dict:
    data = design_mapping(base)
    data.update(changes)
    return data


@pytest.mark.parametrize('base,changes,field', [
    ('standard_1', {'collocation': {'scheme': 'radau', 'degre': 5}}, 'collocation.degre'),
    ('standard_1', {'model': {'E1': 3.0}}, 'model.E1'),
    ('multistage_1', {'uncertainty': {'E0': [3.0, 7.0], 'c': [0.1]}}, 'uncertainty.c'),
    ('standard_1', {'solver': {'tol': 1e-8, 'fancy': {}}}, 'solver.fancy'),
    ('standard_1_fast', {'solver': {'backend': 'fast', 'fast': {'max_itr': 2}}},
     'solver.fast.max_itr'),
    ('standard_1_fast', {'solver': {'backend': 'fast', 'fast': {'qp': {'mod': 'speed'}}}},
     'solver.fast.qp.mod'),
    ('multistage_1_fast',
     {'solver': {'backend': 'fast', 'fast': {'realtime_ipopt': {'mu_int': 1e-3}}}},
     'solver.fast.realtime_ipopt.mu_int'),
    ('standard_1', {'colocation': {}}, 'colocation'),
])
def test_unknown_keys_are_refused_at_every_level(base, changes, field):
    with pytest.raises(SettingsError) as err:
        check_design(ControllerSettings.from_mapping(with_changes(base, **changes)))
    assert err.value.field == field


def test_unknown_keys_in_an_extended_design_are_refused(tmp_path):
    path = design_file(tmp_path, 'standard_1', collocation={'elemnts': 2})
    with pytest.raises(SettingsError) as err:
        load_controller_settings(str(path))
    assert err.value.field == 'collocation.elemnts' and 'elements' in err.value.allowed


@pytest.mark.parametrize('weights', [[1, 2, 3], [0] * 8, [1] * 7 + [float('nan')],
                                     [1] * 7 + [-1], 'equal'])
def test_multistage_weights_one_per_scenario(weights):
    with pytest.raises(SettingsError) as err:
        ControllerSettings.from_mapping(with_changes('multistage_1', weights=weights))
    assert err.value.field.startswith('weights')


def test_nominal_design_takes_one_weight_and_shipped_designs_load():
    assert ControllerSettings.from_mapping(with_changes('standard_1', weights=[2])).weights == [2]
    for name in ('standard_1', 'multistage_1', 'multistage_1_fast', 'standard_1_fast'):
        load_controller_settings(name)


# ----------------------------------------------------------------------------- IPOPT options

def test_ipopt_option_list_comes_from_ipopt_with_types_and_ranges():
    options = ipopt_option_list()
    assert len(options) > 200
    assert options['tol'].kind == 'real' and options['tol'].low == 0 and options['tol'].low_strict
    assert options['max_iter'].kind == 'integer'
    assert options['print_level'].high == 12
    assert set(options['mu_strategy'].values or ()) == {'monotone', 'adaptive'}
    assert ipopt_option_list() is options   # built once per process


def test_known_ipopt_options_are_accepted_as_ipopt_takes_them():
    checked = check_ipopt_options('solver.ipopt', {
        'mu_strategy': 'adaptive', 'max_iter': 10.0, 'tol': 1e-6,
        'warm_start_init_point': True, 'sb': 'yes'})
    assert checked == {'mu_strategy': 'adaptive', 'max_iter': 10, 'tol': 1e-6,
                       'warm_start_init_point': 'yes', 'sb': 'yes'}


@pytest.mark.parametrize('options,field,allowed', [
    ({'mu_strateg': 'adaptive'}, 'solver.ipopt.mu_strateg', 'closest: mu_strategy'),
    ({'max_cpu_time': 'fast'}, 'solver.ipopt.max_cpu_time', 'a real number in (0, +inf)'),
    ({'tol': '1e-8'}, 'solver.ipopt.tol', 'write 1.0e-8'),
    ({'max_iter': 2.5}, 'solver.ipopt.max_iter', 'an integer in [0, +inf)'),
    ({'print_level': 13}, 'solver.ipopt.print_level', 'an integer in [0, 12]'),
    ({'tol': float('nan')}, 'solver.ipopt.tol', 'a real number'),
    ({'mu_superlinear_decrease_power': 2.0}, 'solver.ipopt.mu_superlinear_decrease_power',
     'in (1, 2)'),
    ({'mu_strategy': 'fast'}, 'solver.ipopt.mu_strategy', "['monotone', 'adaptive']"),
])
def test_bad_ipopt_options_are_refused(options, field, allowed):
    with pytest.raises(SettingsError) as err:
        check_ipopt_options('solver.ipopt', options)
    assert err.value.field == field and allowed in err.value.allowed


def test_design_ipopt_options_are_checked_and_kept():
    data = with_changes('standard_1', solver={'ipopt': {'mu_strategy': 'adaptive'}})
    assert ControllerSettings.from_mapping(data).solver.options['ipopt'] == {
        'mu_strategy': 'adaptive'}
    data = with_changes('standard_1', solver={'ipopt': {'max_cpu_time': 'fast'}})
    with pytest.raises(SettingsError, match='solver.ipopt.max_cpu_time'):
        ControllerSettings.from_mapping(data)


# ----------------------------------------------------------------------------- kite-bag

def run_bag(capsys, *argv: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        bag_main(list(argv))
    out, err = capsys.readouterr()
    return exit_info.value.code, out, err


@pytest.mark.parametrize('metadata', ['{{{ not yaml: [', 'hello: world\n', '- 1\n- 2\n',
                                      'rosbag2_bagfile_information: {version: 9}\n'])
def test_recover_tells_an_unreadable_metadata_from_an_intact_bag(tmp_path, capsys, metadata):
    bag = tmp_path / 'run'
    write_run(bag, 8)
    code, out, _ = run_bag(capsys, 'recover', str(bag), '--json')
    assert code == 0 and json.loads(out)['intact']
    (bag / 'metadata.yaml').write_text(metadata)
    code, out, err = run_bag(capsys, 'recover', str(bag), '--json')
    report = json.loads(out)
    assert code == 0 and not report['intact'] and 'metadata.yaml' in report['damage']
    assert report['messages'] == 8 * 7 and report['truncated_bytes'] == 0
    assert (bag / 'metadata.yaml.orig').read_text() == metadata
    code, out, _ = run_bag(capsys, 'recover', str(bag))
    assert code == 0 and 'intact' in out


def test_recover_reads_the_whole_mcap_to_call_it_intact(tmp_path, capsys):
    from mcap.reader import make_reader
    bag = tmp_path / 'run'
    write_run(bag, 20)
    mcap = bag / 'run.mcap'
    with open(mcap, 'rb') as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    data = bytearray(mcap.read_bytes())
    start = chunks[2].chunk_start_offset
    data[start + 1:start + 9] = b'\xff' * 8   # the chunk's length: unreadable from here
    mcap.write_bytes(bytes(data))
    code, out, _ = run_bag(capsys, 'recover', str(bag))
    assert code == 0 and 'damaged' in out and 'run.mcap is unreadable' in out
    assert 'recovered 56 messages' in out


def test_recover_on_a_full_disk_gives_one_line_and_leaves_the_bag(tmp_path, capsys,
                                                                  monkeypatch):
    bag = tmp_path / 'run'
    write_run(bag, 8)
    (bag / 'metadata.yaml').unlink()
    before = {p.name: p.read_bytes() for p in bag.iterdir()}

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, 'No space left on device')

    monkeypatch.setattr(recording.BagWriter, 'write', full)
    code, out, err = run_bag(capsys, 'recover', str(bag))
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and 'No space left on device' in lines[0]
    assert 'left as it was' in lines[0] and out == ''
    assert {p.name: p.read_bytes() for p in bag.iterdir()} == before

"""Controller designs: the shipped YAML files load, bad values are refused by name."""

import pytest

from kite_control.design.factory import build_controller, fast_options
from kite_control.design.settings import ControllerSettings, load_controller_settings
from kite_plant.params import SettingsError

SPEC_DESIGNS = {
    # name: (E0, c_tilde, v0, N, multistage)
    'standard_1': (5.0, 0.028, 10.0, 40, False),
    'standard_2': (3.0, 0.005, 10.0, 40, False),
    'standard_3': (5.0, 0.028, 10.0, 60, False),
    'multistage_1': (5.0, 0.028, 10.0, 40, True),
    'multistage_2': (5.0, 0.028, 10.0, 60, True),
}


@pytest.mark.parametrize('name', sorted(SPEC_DESIGNS))
def test_shipped_designs_match_spec_section_3(name):
    s = load_controller_settings(name)
    E0, c, v0, N, ms = SPEC_DESIGNS[name]
    assert (s.model.E0, s.model.c_tilde, s.model.v0, s.horizon, s.multistage) == (E0, c, v0, N, ms)
    assert s.Ts == 0.3 and s.scheme == 'radau' and s.degree == 3
    if ms:
        assert s.uncertainty == {'E0': [3.0, 7.0], 'c_tilde': [0.005, 0.04], 'v0': [5.0, 15.0]}
        assert s.robust_horizon == 1
        assert s.height_constraint == 'soft' and s.soft_height_weight == 1.0
        assert s.weights is None        # published: equal weights
        assert s.min_glide_ratio == 1.0  # E0 - c_tilde u^2 >= 1 in every scenario
    else:
        assert s.height_constraint == 'hard'
        assert s.min_glide_ratio is None
    assert s.model.h_min == 100.0   # the plant's: no design backs off


@pytest.mark.parametrize('change,field,allowed', [
    ({'horizon': 0}, 'horizon', '[1, 1000]'),
    ({'horizon': 2.5}, 'horizon', 'integer'),
    ({'Ts': -0.3}, 'Ts', '[0.01, 10]'),
    ({'collocation': {'degree': 12}}, 'collocation.degree', '[1, 9]'),
    ({'collocation': {'scheme': 'chebyshev'}}, 'collocation.scheme', 'radau'),
    ({'model': {'E0': 100.0}}, 'model.E0', '[0.5, 30]'),
    ({'uncertainty': {'E0': [3.0, 70.0]}}, 'uncertainty.E0[1]', '[0.5, 30]'),
    ({'uncertainty': {'wind': [1.0]}}, 'uncertainty.wind', 'E0'),
    ({'uncertainty': {'E0': [3.0]}, 'robust_horizon': 0}, 'robust_horizon', '[1, 40]'),
    ({'uncertainty': {'E0': [3.0]}, 'shared_inputs': 0}, 'shared_inputs', '[1, 40]'),
    ({'shared_inputs': 3}, 'shared_inputs', 'no uncertainty'),
    ({'min_glide_ratio': 5.0}, 'min_glide_ratio', '[0, 5)'),
    ({'uncertainty': {'E0': [3.0, 7.0]}, 'min_glide_ratio': 3.5}, 'min_glide_ratio', '[0, 3)'),
    ({'min_glide_ratio': -1.0}, 'min_glide_ratio', '[0, 5)'),
    ({'solver': {'backend': 'snopt'}}, 'solver.backend', 'ipopt'),
    ({'solver': {'tol': 0.0}}, 'solver.tol', '(0, 1]'),
    ({'fallback': 'pray'}, 'fallback', 'shifted_plan'),
    ({'height_constraint': 'elastic'}, 'height_constraint', 'soften_on_failure'),
    ({'soft_height_weight': 0.0}, 'soft_height_weight', '(0, 1e+06]'),
    ({'soft_retries': 9}, 'soft_retries', '[0, 8]'),
    ({'soft_retry_above_m': -1.0}, 'soft_retry_above_m', '[0, 1000]'),
    ({'soft_retry_cooldown': -1}, 'soft_retry_cooldown', '[0, 1000]'),
    ({'horizn': 40}, 'horizn', 'one of the keys'),
    ({'solver': {'max_itr': 5}}, 'solver.max_itr', 'first_max_iter'),
    ({'solver': {'ipopt': 'mumps'}}, 'solver.ipopt', 'a mapping'),
    ({'solver': {'fast': {'max_iter': 1}}}, 'solver.fast', 'backend: fast'),
])
def test_bad_design_values_are_refused_naming_field_and_range(change, field, allowed):
    data = {'name': 'x', 'horizon': 40}
    data.update(change)
    with pytest.raises(SettingsError) as err:
        ControllerSettings.from_mapping(data)
    assert err.value.field == field
    assert allowed in str(err.value)


def test_unknown_design_name_lists_the_shipped_ones():
    with pytest.raises(SettingsError, match='standard_1'):
        load_controller_settings('standard_9')


@pytest.mark.parametrize('name,base', [('multistage_1_fast', 'multistage_1'),
                                       ('standard_1_fast', 'standard_1')])
def test_fast_designs_are_their_base_design_on_the_fast_path(name, base):
    fast, ref = load_controller_settings(name), load_controller_settings(base)
    assert fast.solver.backend == 'fast'
    assert fast.solver.options['fast']['prepare_solver'] == 'ipopt_background'
    a, b = fast.as_dict(), ref.as_dict()
    for d in (a, b):
        d.pop('name'), d.pop('solver')
    assert a == b
    # IPOPT keeps the base design's settings (solver.max_iter is IPOPT's).
    assert (fast.solver.tol, fast.solver.max_iter) == (ref.solver.tol, ref.solver.max_iter)


def test_extends_merges_mappings_and_refuses_cycles(tmp_path):
    child = tmp_path / 'child.yaml'
    child.write_text('extends: multistage_1\nname: child\nhorizon: 20\n'
                     'uncertainty: {v0: [8.0, 12.0]}\nsolver: {tol: 1.0e-6}\n')
    s = load_controller_settings(str(child))
    assert (s.name, s.horizon, s.solver.tol, s.solver.max_iter) == ('child', 20, 1e-6, 1000)
    assert s.uncertainty == {'E0': [3.0, 7.0], 'c_tilde': [0.005, 0.04], 'v0': [8.0, 12.0]}
    (tmp_path / 'a.yaml').write_text('extends: b.yaml\nname: a\n')
    (tmp_path / 'b.yaml').write_text('extends: a.yaml\nname: b\n')
    with pytest.raises(SettingsError, match='does not extend itself') as err:
        load_controller_settings(str(tmp_path / 'a.yaml'))
    assert err.value.field == 'extends'
    (tmp_path / 'c.yaml').write_text('extends: standard_9\n')
    with pytest.raises(SettingsError, match='standard_1'):
        load_controller_settings(str(tmp_path / 'c.yaml'))


def test_unknown_fast_option_is_refused_by_its_yaml_name(tmp_path):
    f = tmp_path / 'x.yaml'
    f.write_text('extends: standard_1_fast\nsolver: {fast: {prepare: ipopt}}\n')
    with pytest.raises(SettingsError, match='prepare_solver') as err:
        build_controller(load_controller_settings(str(f)))
    assert err.value.field == 'solver.fast.prepare'
    f.write_text('extends: standard_1_fast\nsolver: {fast: {background_lead: 0}}\n')
    with pytest.raises(SettingsError, match=r'\[1, 50\]') as err:
        build_controller(load_controller_settings(str(f)))
    assert err.value.field == 'solver.fast.background_lead'


def test_fast_qp_settings_replace_the_defaults_one_by_one_and_are_checked_by_name(tmp_path):
    f = tmp_path / 'x.yaml'
    f.write_text('extends: standard_1_fast\n'
                 'solver: {fast: {qp: {mode: balance, tol_comp: 1.0e-9}}}\n')
    qp = fast_options(load_controller_settings(str(f))).qp
    default = fast_options(load_controller_settings('standard_1_fast')).qp
    assert (default.mode, default.tol_comp) == ('speed', 1e-8)
    assert (qp.mode, qp.tol_comp) == ('balance', 1e-9)
    assert (qp.mu0, qp.iter_max, qp.tol_stat) == (default.mu0, default.iter_max,
                                                  default.tol_stat) == (100.0, 60, 1e-8)
    for yaml_qp, field, allowed in (
            ('{mode: fastest}', 'solver.fast.qp.mode', "'speed_abs'"),
            ('{tol_comp: 0.0}', 'solver.fast.qp.tol_comp', r'\(0, 1\]'),
            ('{iter_max: 0}', 'solver.fast.qp.iter_max', r'\[1, 1000\]'),
            ('{warm_start: 2}', 'solver.fast.qp.warm_start', r'\[0, 1\]'),
            ('{tolerance: 1.0e-6}', 'solver.fast.qp.tolerance', 'tol_comp'),
            ('speed_abs', 'solver.fast.qp', 'mapping')):
        f.write_text(f'extends: multistage_1_fast\nsolver: {{fast: {{qp: {yaml_qp}}}}}\n')
        with pytest.raises(SettingsError, match=allowed) as err:
            build_controller(load_controller_settings(str(f)))
        assert err.value.field == field

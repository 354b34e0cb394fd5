"""The periodic OCP reproduces the published best orbit."""

import json
import subprocess
import sys

import numpy as np
import pytest

from kite_control.solvers.periodic import solve_periodic

REFERENCE_KN = 256.18


def test_periodic_orbit_of_80_samples_gives_256_18_kN_within_0_2_percent():
    orbit = solve_periodic(80)
    assert orbit.success
    assert orbit.avg_thrust_kN == pytest.approx(REFERENCE_KN, rel=2e-3)
    # The orbit closes and keeps the height constraint at every sample.
    np.testing.assert_allclose(orbit.x[-1], orbit.x[0], atol=1e-8)
    h = 400.0 * np.sin(orbit.x[:, 0]) * np.cos(orbit.x[:, 1])
    assert h.min() >= 100.0 - 1e-6
    assert np.abs(orbit.u).max() <= 10.0 + 1e-9


def test_kite_periodic_cli_prints_json_and_writes_orbit_and_plot(tmp_path):
    out = subprocess.run([sys.executable, '-m', 'kite_control.tools.periodic_cli', '--samples',
                          '80', '--json', '--out', str(tmp_path)], capture_output=True, text=True,
                         check=True, timeout=300)
    result = json.loads(out.stdout)
    assert set(result) >= {'avg_thrust_kN', 'samples', 'Ts_s', 'status'}
    assert result['samples'] == 80 and result['Ts_s'] == 0.3
    assert abs(result['avg_thrust_kN'] - REFERENCE_KN) / REFERENCE_KN < 2e-3
    assert (tmp_path / 'periodic_orbit.png').stat().st_size > 10_000
    orbit = json.loads((tmp_path / 'periodic_orbit.json').read_text())
    assert len(orbit['theta_deg']) == 81


def test_kite_periodic_refuses_a_bad_sample_count_by_name():
    out = subprocess.run([sys.executable, '-m', 'kite_control.tools.periodic_cli', '--samples',
                          '1'], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert 'samples = 1' in out.stderr and '[4, 2000]' in out.stderr

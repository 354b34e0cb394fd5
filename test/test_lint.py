"""The lint checks of ros2/examples' packages: ament_flake8 (pycodestyle, pyflakes, the
builtins, comprehensions and docstring plugins) and ament_pep257, over every Python file
of the package, with the few rules this project's style differs from switched off and
named in test/ament_flake8.ini. ament_copyright has no wheel here; its rule (each file
opens with a copyright and license notice) is left out: the files carry none, the
license is package.xml's."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
PATHS = ['kite_control', 'kite_plant', 'launch', 'test', 'setup.py']
#: ament_pep257's convention 'ament' plus the docstring rules of test/ament_flake8.ini
#: and D213 (the summary starts on the opening line).
PEP257_EXTRA_IGNORES = ['D205', 'D209', 'D213', 'D400', 'D401', 'D402', 'D403', 'D415']


def _tool(name: str) -> str:
    path = Path(sys.executable).parent / name
    found = str(path) if path.is_file() else shutil.which(name)
    if not found:
        pytest.fail(f'{name} is missing: it is pinned in requirements-dev.txt')
    return found


def test_ament_flake8():
    proc = subprocess.run([_tool('ament_flake8'), '--config', str(ROOT / 'test' /
                                                                  'ament_flake8.ini'), *PATHS],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert '* kite_control/solvers/nmpc.py' in proc.stdout   # it did look


def test_ament_pep257():
    proc = subprocess.run([_tool('ament_pep257'), '--add-ignore', *PEP257_EXTRA_IGNORES,
                           '--', *PATHS], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert 'checking kite_plant/model.py' in proc.stdout

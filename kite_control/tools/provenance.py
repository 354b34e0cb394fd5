"""Which code made a run: a fingerprint of this package's sources.

``kite-run`` writes it into ``run.json``; ``kite-study`` compares it on resume, so a
run made before a code change is not silently counted as a run of the current code.
"""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

import casadi
import numpy as np

import kite_control
import kite_plant


@lru_cache(maxsize=1)
def code_fingerprint() -> dict:
    """``sources_sha256``: SHA-256 over the Python sources of ``kite_plant`` and
    ``kite_control`` (path and content, in path order), the same for an installed copy
    and the checkout it came from; the numerical libraries' versions beside it."""
    digest = hashlib.sha256()
    for package in (kite_plant, kite_control):
        root = Path(package.__file__).parent
        for path in sorted(root.rglob('*.py')):
            digest.update(f'{package.__name__}/{path.relative_to(root).as_posix()}\n'.encode())
            digest.update(path.read_bytes())
    return {'sources_sha256': digest.hexdigest(), 'casadi': casadi.__version__,
            'numpy': np.__version__}


def same_code(recorded: dict | None) -> bool:
    """Whether a run's recorded ``code`` entry is this code (False if it has none)."""
    return bool(recorded) and (recorded.get('sources_sha256')
                               == code_fingerprint()['sources_sha256'])

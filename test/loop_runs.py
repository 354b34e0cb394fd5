"""kite-run loops started as separate processes, several at once, for the tests that
compare whole runs (lock-step figures do not depend on the load the runs share)."""

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def start_run(out: Path, *args: str, controller: str = 'standard_1',
              duration: str = '6') -> subprocess.Popen:
    """``kite-run --controller controller --duration duration --out out *args`` (no plot,
    quiet), started and not waited for."""
    argv = [sys.executable, '-m', 'kite_control.tools.run', '--controller', controller,
            '--duration', duration, '--no-plot', '--quiet', '--out', str(out), *args]
    return subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            stdin=subprocess.DEVNULL, text=True)


def finish_run(proc: subprocess.Popen, out: Path, timeout: float) -> dict:
    """Wait for a run of :func:`start_run`; its summary.json, which must say complete."""
    _, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-3000:]
    summary = json.loads((Path(out) / 'summary.json').read_text())
    assert summary['complete'], summary.get('errors')
    return summary

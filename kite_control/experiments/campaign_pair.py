"""``kite-study pair``: one design of one campaign folder paired with one of another
folder over the draws both flew (ROS-free): for example the designs observing in
``runs/campaign`` against standard_1 gated in ``runs/campaign_gated``, which a single
campaign's report cannot pair. The two folders must hold the same draws (the same
seed gives the same cases: each shared draw id must be the same case in both
``draws.yaml``). Reported: the paired thrust difference (A - B) with its 95 % bootstrap
interval (seed 0, as the campaign report), and each side's violations (minimum height
below h_min - 0.5 m) over those draws with their Wilson interval and lowest height.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import yaml

from kite_control.experiments.campaign import VIOLATION_MARGIN_M, paired_bootstrap, wilson
from kite_control.experiments.campaign_study import run_id_prefix
from kite_plant.params import DEFAULTS, SettingsError


@dataclass(frozen=True)
class Side:
    """``folder:label`` of one side of a pair, e.g. ``runs/campaign:multistage_1`` or
    ``runs/campaign:multistage_1_fast@realtime``."""

    folder: Path
    label: str

    @classmethod
    def parse(cls, field: str, text: str) -> 'Side':
        folder, sep, label = text.rpartition(':')
        if not sep or not folder or not label:
            raise SettingsError(field, text, 'FOLDER:DESIGN (a campaign folder and a '
                                             'design label of it)')
        path = Path(folder)
        if not (path / 'draws.yaml').is_file():
            raise SettingsError(field, text, 'FOLDER:DESIGN with FOLDER a campaign folder '
                                             '(it has no draws.yaml)')
        return cls(path, label)

    @property
    def name(self) -> str:
        return f'{self.label} ({self.folder.name})'


def _cases(folder: Path) -> dict[str, dict]:
    grid = yaml.safe_load((folder / 'draws.yaml').read_text()) or {}
    return {str(c['id']): c for c in grid.get('cases') or []}


def finished_runs(side: Side) -> dict[str, dict]:
    """Draw id -> the summary of each complete run of ``side``'s design."""
    prefix = run_id_prefix(side.label)
    out = {}
    for d in sorted((side.folder / 'runs').glob(f'{prefix}draw*')):
        path = d / 'summary.json'
        if not path.is_file():
            continue
        summary = json.loads(path.read_text())
        if summary.get('complete'):
            out[d.name[len(prefix):]] = summary
    return out


def pair(a: Side, b: Side, h_min: float = DEFAULTS.h_min) -> dict:
    """The pair's figures (see the module docstring); a SettingsError names a side whose
    folder holds other draws, or a pair with no draw flown by both."""
    cases_a, cases_b = _cases(a.folder), _cases(b.folder)
    runs_a, runs_b = finished_runs(a), finished_runs(b)
    both = sorted(set(runs_a) & set(runs_b))
    other = [d for d in both if cases_a.get(d) != cases_b.get(d)]
    if other:
        raise SettingsError('b', f'{b.folder}:{b.label}',
                            f'a folder of the same draws as {a.folder} (draw {other[0]} '
                            'is another case there)')
    if not both:
        raise SettingsError('b', f'{b.folder}:{b.label}',
                            f'a design with draws finished in both folders ({len(runs_a)} '
                            f'finished in A, {len(runs_b)} in B, none in common)')
    diffs = [runs_a[d]['avg_thrust_kN'] - runs_b[d]['avg_thrust_kN'] for d in both]
    mean, low, high = paired_bootstrap(diffs, seed=0)
    sides = {}
    for key, side, runs in (('a', a, runs_a), ('b', b, runs_b)):
        lows = [runs[d].get('min_height_m') for d in both]
        k = sum(1 for h in lows if h is None or h < h_min - VIOLATION_MARGIN_M)
        p, lo, hi = wilson(k, len(both))
        sides[key] = {'folder': str(side.folder), 'label': side.label,
                      'monitor': runs[both[0]].get('monitor'),
                      'violations': k, 'violation_ci': [lo, hi],
                      'lowest_m': min((h for h in lows if h is not None), default=None),
                      'thrust_mean_kN': sum(runs[d]['avg_thrust_kN'] for d in both)
                      / len(both)}
    return {'pairs': len(both), 'draws': both, 'thrust_diff_kN': mean,
            'thrust_diff_ci_kN': [low, high], 'violation_margin_m': VIOLATION_MARGIN_M,
            **sides}


def describe(result: dict, a: Side, b: Side) -> str:
    lines = [f"{a.name} - {b.name}: {result['thrust_diff_kN']:+.2f} kN "
             f"[{result['thrust_diff_ci_kN'][0]:.2f}, {result['thrust_diff_ci_kN'][1]:.2f}] "
             f"over {result['pairs']} paired draws"]
    for key, side in (('a', a), ('b', b)):
        s = result[key]
        lowest = 'none' if s['lowest_m'] is None else f"{s['lowest_m']:.2f} m"
        lines.append(f"  {side.name}, monitor {s['monitor']}: mean "
                     f"{s['thrust_mean_kN']:.2f} kN, below h_min - {VIOLATION_MARGIN_M:g} m "
                     f"{s['violations']} of {result['pairs']} "
                     f"[{s['violation_ci'][0]:.3f}, {s['violation_ci'][1]:.3f}], lowest "
                     f"{lowest}")
    return '\n'.join(lines)

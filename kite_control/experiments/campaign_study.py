"""``kite-study campaign``: the Monte Carlo campaign flown through the real nodes.

The draws (:func:`~kite_control.experiments.campaign.draw_campaign`) go to
``DIR/draws.yaml``, a grid file that ``kite-study grid`` accepts; every listed controller
flies every draw in lock-step (``--limit NAME=K``: that controller only the first K
draws), and each controller listed under ``--realtime`` flies them once more on the wall
clock, one run at a time, after the lock-step runs (a real-time run measures the
machine, so it gets the machine alone); ``--slowed NAME=F`` flies a real-time
design's runs once more with its controller slowed F times (``kite-run
--compute-slowdown``, as on an F times slower computer), each beside its unslowed twin.
The runs live in ``DIR/runs`` and are resumed like every study's; ``campaign.json``,
``.csv``, ``.md`` and the figures are written from the runs finished so far at the end of
every invocation (also after Ctrl-C).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import yaml

from kite_control.experiments.campaign import Draw, draw_campaign, grid_file
from kite_control.experiments.campaign_report import campaign_report, write_report
from kite_control.experiments.engines import LocalEngine
from kite_control.experiments.study import Study, StudyRun, grid_runs
from kite_plant.params import SettingsError

#: How a real-time run is named beside its lock-step twin (``multistage_1_fast@realtime``).
REALTIME_SUFFIX = '@realtime'
#: The allowed slowdown factors of ``--slowed`` (kite-run's ``--compute-slowdown``).
SLOWDOWN_RANGE = (1.0, 100.0)


def slowed_suffix(factor: float) -> str:
    """How a slowed real-time run is named after its design: ``@realtime_4x``, so that
    ``multistage_1_fast@realtime_4x`` is a variant of ``multistage_1_fast@realtime``
    and the report pairs the two."""
    return f'{REALTIME_SUFFIX}_{factor:g}x'


def slowed_label(controller: str, factor: float) -> str:
    return controller + slowed_suffix(factor)


def run_id_prefix(label: str) -> str:
    """The run ids of a label's runs start with this: ``multistage_1__``,
    ``multistage_1_fast-realtime__``, ``multistage_1_fast-realtime-4x__``."""
    design, at, clock = label.partition('@')
    return design + ('-' + clock.replace('_', '-') if at else '') + '__'


@dataclass(frozen=True)
class CampaignPlan:
    """What a campaign flies: ``draws`` by ``controllers`` (lock-step), the ``realtime``
    ones again on the wall clock, the ``slowed`` ones (design -> slowdown factor) once
    more on the wall clock with their controller slowed, ``limits`` (label -> first K
    draws only; a real-time twin takes its design's limit unless it has its own, a
    slowed twin its real-time twin's)."""

    draws: list[Draw]
    controllers: list[str]
    realtime: list[str] = field(default_factory=list)
    limits: dict[str, int] = field(default_factory=dict)
    duration: float = 150.0
    monitor: str = 'observe'
    seed: int = 0
    estimator: str = 'off'
    slowed: dict[str, float] = field(default_factory=dict)

    @property
    def labels(self) -> list[str]:
        """Every controller of the report: the lock-step ones, then the real-time ones,
        then the slowed real-time ones."""
        return (list(self.controllers) + [c + REALTIME_SUFFIX for c in self.realtime]
                + [slowed_label(c, f) for c, f in self.slowed.items()])

    def _limit(self, *labels: str) -> int:
        """The first of ``labels`` with a limit gives it (all draws without one)."""
        for label in labels:
            if label in self.limits:
                return self.limits[label]
        return len(self.draws)

    def runs(self) -> tuple[list[tuple[str, StudyRun]], list[tuple[str, StudyRun]]]:
        """(lock-step runs, real-time runs), each as (draw id, run), draw by draw: every
        controller's run of a draw before the next draw's."""
        lock, real = [], []
        for i, draw in enumerate(self.draws):
            case = draw.case()
            for c in self.controllers:
                if i < self._limit(c):
                    lock.append((draw.id, self._run(c, case)))
            for c in self.realtime:
                if i < self._limit(c + REALTIME_SUFFIX, c):
                    real.append((draw.id, self._run(c, case, REALTIME_SUFFIX)))
            for c, factor in self.slowed.items():
                if i < self._limit(slowed_label(c, factor), c + REALTIME_SUFFIX, c):
                    real.append((draw.id, dataclasses.replace(
                        self._run(c, case, slowed_suffix(factor)),
                        compute_slowdown=float(factor))))
        return lock, real

    def _run(self, controller: str, case: dict, suffix: str = '') -> StudyRun:
        """``controller``'s run of ``case``; with a suffix (``@realtime``...) on the wall
        clock, its run id ``controller-realtime...__draw...``."""
        (r,) = grid_runs([controller], [case], self.duration, {}, self.monitor,
                         self.estimator)
        if not suffix:
            return r
        return dataclasses.replace(r, clock='realtime', run_id=r.run_id.replace(
            controller + '__', run_id_prefix(controller + suffix), 1))


def parse_slowed(items: Sequence[str], realtime: Sequence[str]) -> dict[str, float]:
    """``--slowed multistage_1_fast=4``: a ``--realtime`` design flies its real-time runs
    once more with its controller slowed F times."""
    slowed = {}
    low, high = SLOWDOWN_RANGE
    allowed = f'NAME=F with NAME one of --realtime {list(realtime)} and {low:g} < F <= {high:g}'
    for item in items:
        name, _, f = item.partition('=')
        if name not in realtime:
            raise SettingsError('slowed', item, allowed)
        try:
            factor = float(f)
        except ValueError:
            raise SettingsError('slowed', item, allowed) from None
        if not low < factor <= high:
            raise SettingsError('slowed', item, allowed)
        slowed[name] = factor
    return slowed


def parse_limits(items: Sequence[str], controllers: Sequence[str]) -> dict[str, int]:
    """``--limit multistage_2=20``: a listed controller (or a real-time or slowed twin's
    label, ``multistage_1_fast@realtime_4x``) flies only the first K draws."""
    limits = {}
    for item in items:
        name, _, k = item.partition('=')
        if name not in controllers:
            raise SettingsError('limit', item, f"NAME=K with NAME one of {list(controllers)}")
        try:
            limits[name] = int(k)
        except ValueError:
            raise SettingsError('limit', item, 'NAME=K with K an integer >= 1') from None
        if limits[name] < 1:
            raise SettingsError('limit', item, 'NAME=K with K an integer >= 1')
    return limits


def _check_same_draws(path: Path, planned: dict) -> None:
    """A folder holds one campaign: its draws.yaml, if any, must be the same draws."""
    if not path.is_file():
        return
    old = yaml.safe_load(path.read_text()) or {}
    n_old, n_new = len(old.get('cases') or []), len(planned['cases'])
    same_seed = (old.get('campaign') or {}).get('seed') == planned['campaign']['seed']
    common = min(n_old, n_new)
    if not same_seed or old.get('cases', [])[:common] != planned['cases'][:common]:
        raise SettingsError('out', str(path.parent),
                            'a new folder, or this folder\'s own campaign (its draws.yaml '
                            f"holds {n_old} other draws of seed "
                            f"{(old.get('campaign') or {}).get('seed')})")


def run_campaign(out: Path, plan: CampaignPlan, jobs: int, reference: str = 'standard_1',
                 report_only: bool = False, rerun_other_code: bool = False,
                 outside: float = 0.0) -> dict:
    """Fly what is not finished (unless ``report_only``), then write the report from
    every finished run; returns the report."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    grid = grid_file(plan.draws, plan.controllers, plan.duration, plan.seed)
    grid['campaign'].update(outside_share=outside, limits=plan.limits,
                            realtime=list(plan.realtime))
    if plan.slowed:
        grid['campaign']['slowed'] = dict(plan.slowed)
    _check_same_draws(out / 'draws.yaml', grid)
    (out / 'draws.yaml').write_text(yaml.safe_dump(grid, sort_keys=False))
    lock, real = plan.runs()
    t0 = time.monotonic()
    try:
        if not report_only:
            Study(out, jobs, rerun_other_code).run_all([r for _, r in lock],
                                                       costliest_first=False)
            if real:
                # On the wall clock a run measures the machine: one at a time, alone.
                engine = LocalEngine(1) if jobs > 1 else None
                Study(out, 1, rerun_other_code, engine=engine).run_all(
                    [r for _, r in real], costliest_first=False)
    finally:
        report = _report(out, plan, lock, real, reference, outside,
                         time.monotonic() - t0, rerun_other_code)
    return report


def _report(out: Path, plan: CampaignPlan, lock, real, reference: str, outside: float,
            wall_s: float, rerun_other_code: bool) -> dict:
    pairs = lock + real
    summaries = Study(out, 1, rerun_other_code, engine=LocalEngine(1)).collect(
        [run for _, run in pairs])
    results: dict[tuple[str, str], dict] = {}
    run_wall = 0.0
    for (draw_id, run), summary in zip(pairs, summaries):
        if summary.get('pending'):
            continue
        label = run.controller
        if run.compute_slowdown != 1.0:
            label = slowed_label(run.controller, run.compute_slowdown)
        elif run.clock == 'realtime':
            label += REALTIME_SUFFIX
        results[(draw_id, label)] = summary
        run_wall += float(summary.get('wall_time_s') or 0.0)
    planned = len(pairs)
    meta = {'seed': plan.seed, 'draws': len(plan.draws), 'duration_s': plan.duration,
            'outside_share': outside, 'monitor': plan.monitor, 'estimator': plan.estimator,
            'limits': plan.limits, **({'slowed': plan.slowed} if plan.slowed else {}),
            'runs_planned': planned, 'runs_finished': len(results),
            'wall_time_this_invocation_s': round(wall_s, 1),
            'run_wall_time_sum_s': round(run_wall, 1)}
    report = campaign_report(plan.draws, results, plan.labels, reference=reference, meta=meta)
    write_report(report, plan.draws, results, out)
    print(f"[kite-study] campaign: {len(results)}/{planned} runs finished; report in "
          f"{out / 'campaign.md'}", flush=True)
    return report


def plan_from_args(args) -> tuple[CampaignPlan, float]:
    """The plan a parsed ``kite-study campaign`` command line asks for."""
    controllers = [c for c in args.controllers.split(',') if c]
    realtime = [c for c in (args.realtime or '').split(',') if c]
    for c in realtime:
        if c not in controllers:
            raise SettingsError('realtime', c, f'one of --controllers {controllers}')
    draws = draw_campaign(args.draws, args.seed, outside=args.outside,
                          noise_std_deg=args.noise_std,
                          drift={'E0_rate': args.drift_E0, 'c_tilde_rate': args.drift_c_tilde})
    plan = CampaignPlan(draws=draws, controllers=controllers, realtime=realtime,
                        duration=args.duration, monitor=args.monitor, seed=args.seed,
                        estimator=args.estimator,
                        slowed=parse_slowed(args.slowed or [], realtime))
    plan = dataclasses.replace(plan, limits=parse_limits(args.limit or [], plan.labels))
    return plan, args.outside


def report_json(report: dict) -> str:
    return json.dumps(report, indent=2, default=float)

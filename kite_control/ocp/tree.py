"""Scenario trees for multi-stage NMPC (SPEC section 2).

Each parameter of ``p = [E0, c_tilde, v0]`` has a set of values; one *branch* is one
combination of them. The tree branches into every combination at each of the first
``R`` stages (the robust horizon) and keeps the parameters of the last branch
afterwards, so there are ``s**R`` scenarios for ``s`` combinations.

Non-anticipativity: the input at stage ``k`` is shared by all scenarios with the same
branch history over stages ``0 .. min(k, R) - 1``; the first input is common to all.
``shared_inputs = M`` (default 1) delays what the controller learns by ``M - 1``
samples: the input at stage ``k`` is shared by the scenarios with the same history over
stages ``0 .. min(k - M + 1, R) - 1``, so the first ``M`` inputs are common to all. The
parameters of each scenario are unchanged; only its freedom to react to them comes later.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from kite_plant.model import UNCERTAIN_NAMES
from kite_plant.params import SettingsError, check_int


@dataclass(frozen=True)
class ScenarioTree:
    """A scenario tree over a horizon of ``N`` stages.

    ``branch_values``: (s, 3) array, one row ``[E0, c_tilde, v0]`` per branch.
    ``histories``: (S, R) int array, the branch taken at each robust stage per scenario.
    ``weights``: (S,) scenario weights summing to 1.
    ``shared_inputs``: how many first inputs all scenarios share (1: only the first).
    """

    N: int
    robust_horizon: int
    branch_values: np.ndarray
    histories: np.ndarray
    weights: np.ndarray
    shared_inputs: int = 1

    @classmethod
    def build(cls, N: int, values: dict[str, Sequence[float]], robust_horizon: int = 1,
              weights: Sequence[float] | None = None,
              shared_inputs: int = 1) -> 'ScenarioTree':
        """Build the tree from per-parameter value sets.

        ``values`` maps each of ``E0``, ``c_tilde``, ``v0`` to a non-empty list of values.
        With one value each the tree has a single scenario (the nominal problem).
        ``shared_inputs``: the number of first inputs common to all scenarios, in [1, N].
        """
        shared_inputs = check_int('shared_inputs', shared_inputs, 1, N)
        for name in values:
            if name not in UNCERTAIN_NAMES:
                raise SettingsError(f"uncertainty.{name}", values[name],
                                    f"one of the parameters {list(UNCERTAIN_NAMES)}")
        sets = []
        for name in UNCERTAIN_NAMES:
            vals = values.get(name)
            if vals is None or len(vals) == 0:
                raise SettingsError(f"uncertainty.{name}", vals, "a non-empty list of values")
            sets.append([float(v) for v in vals])
        branch_values = np.array(list(itertools.product(*sets)), dtype=float)
        s = len(branch_values)
        if s == 1:
            robust_horizon = 0
        if robust_horizon < 0 or robust_horizon > N:
            raise SettingsError('robust_horizon', robust_horizon, f"an integer in [0, {N}]")
        R = robust_horizon
        if R == 0:
            histories = np.zeros((1, 0), dtype=int)
        else:
            histories = np.array(list(itertools.product(range(s), repeat=R)), dtype=int)
        n_scen = max(1, len(histories))
        if weights is None:
            w = np.full(n_scen, 1.0 / n_scen)
        else:
            w = np.asarray(weights, dtype=float)
            if w.shape != (n_scen,) or np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
                raise SettingsError('weights', list(weights),
                                    f"{n_scen} non-negative finite numbers, not all zero")
            w = w / w.sum()
        if n_scen > 4096:
            raise SettingsError('robust_horizon', robust_horizon,
                                f"values giving at most 4096 scenarios (here {n_scen})")
        return cls(N=N, robust_horizon=R, branch_values=branch_values,
                   histories=histories, weights=w,
                   shared_inputs=shared_inputs if R else 1)

    @classmethod
    def nominal(cls, N: int, p: Sequence[float]) -> 'ScenarioTree':
        return cls.build(N, {n: [v] for n, v in zip(UNCERTAIN_NAMES, p)})

    @property
    def n_scenarios(self) -> int:
        return len(self.weights)

    def parameters(self, scenario: int, stage: int) -> np.ndarray:
        """``[E0, c_tilde, v0]`` that scenario uses over stage ``stage``."""
        return self.branch_values[self.branch_index(scenario, stage)]

    def branch_index(self, scenario: int, stage: int) -> int:
        """The row of ``branch_values`` that scenario uses over stage ``stage``."""
        if self.robust_horizon == 0:
            return 0
        return int(self.histories[scenario, min(stage, self.robust_horizon - 1)])

    def input_node(self, scenario: int, stage: int) -> tuple:
        """Key of the input shared at ``stage``: the branch history that precedes it.

        Scenarios with equal keys share the input (non-anticipativity). For stages at
        or after the robust horizon the key is the whole history plus the stage, so
        each scenario has its own input there. With ``shared_inputs = M`` the history is
        the one ``M - 1`` samples earlier.
        """
        known = min(max(stage - self.shared_inputs + 1, 0), self.robust_horizon)
        prefix = tuple(int(b) for b in self.histories[scenario, :known])
        return (stage,) + prefix

    def input_nodes(self) -> list[tuple]:
        """All distinct input nodes, ordered by stage then history."""
        keys = {self.input_node(s, k) for s in range(self.n_scenarios) for k in range(self.N)}
        return sorted(keys)

"""Leaderboard row columns read from a run's ``extra``: the evaluation start-set gap
(issue 43) and a model-based reference's compute (issue 42)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from switched_marl.bench.stats import iqm_ci

if TYPE_CHECKING:
    from switched_marl.bench.leaderboard import Row
    from switched_marl.bench.store import RunRecord

__all__ = ["fill_compute", "fill_start_gap"]


def fill_start_gap(row: Row, ok: list[RunRecord], reps: int) -> None:
    """Fill the row's start-set columns when every ok run has a pooled start-set gap.

    The column is each run's pooled gap ``sum_s J_s / sum_s J*_s - 1`` (states weighed by
    their cost), not the mean of per-state relative gaps: a state whose J* is tiny would
    dominate that mean and rank nothing (FO-v0's state with J* = 0.0152)."""
    sets = [r.extra.get("start_set") for r in ok]
    if not sets or not all(isinstance(s, dict) and "pooled_gap" in s for s in sets):
        return
    gaps = np.array([s["pooled_gap"] for s in sets], dtype=np.float64)
    row.start_upper_bounds = max(int(s.get("upper_bounds", 0)) for s in sets)
    if np.isfinite(gaps).all():
        row.start_gap, row.start_gap_ci = iqm_ci(gaps, reps, seed=0)
    else:  # a policy that diverged from a start state
        row.start_gap = math.inf


def fill_compute(row: Row, runs: list[RunRecord]) -> None:
    """Fill the row's mean compute per episode and per step from the runs' ``compute``."""
    compute = [r.extra.get("compute") or {} for r in runs]
    for name, key in (
        ("compute_s_per_episode", "seconds_per_episode"),
        ("compute_s_per_step", "seconds_per_step"),
    ):
        values = [float(c[key]) for c in compute if c.get(key) is not None]
        setattr(row, name, float(np.mean(values)) if values else None)

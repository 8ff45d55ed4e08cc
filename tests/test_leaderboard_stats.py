"""The leaderboard's IQM and probability of improvement equal rliable's metrics bit for bit
(they are computed without scipy's per-call overhead, since the bootstrap calls them once
per resample), on ties, odd sizes and the 0.5 of identical samples, and so do the CIs."""

from __future__ import annotations

import numpy as np
import pytest
from rliable import library, metrics

from switched_marl.bench.stats import (
    aggregate_iqm,
    bootstrap_seed,
    probability_of_improvement,
)


def _samples(rng: np.random.Generator, n: int, tasks: int, ties: bool) -> np.ndarray:
    if ties:
        return rng.integers(0, 4, size=(n, tasks)).astype(np.float64)
    return rng.normal(size=(n, tasks)) * 10.0 ** rng.integers(-3, 4)


@pytest.mark.parametrize("ties", [False, True])
def test_iqm_equals_rliable_bit_for_bit(ties: bool) -> None:
    rng = np.random.default_rng(0)
    for n in range(1, 41):
        for tasks in (1, 2, 3):
            x = _samples(rng, n, tasks, ties)
            assert aggregate_iqm(x) == metrics.aggregate_iqm(x), (n, tasks)


@pytest.mark.parametrize("ties", [False, True])
def test_probability_of_improvement_equals_rliable_bit_for_bit(ties: bool) -> None:
    rng = np.random.default_rng(1)
    for nx in range(1, 13):
        for ny in (1, 2, 5, nx):
            for tasks in (1, 2, 3):
                x, y = _samples(rng, nx, tasks, ties), _samples(rng, ny, tasks, ties)
                ours = probability_of_improvement(x, y)
                assert ours == metrics.probability_of_improvement(x, y), (nx, ny, tasks)
    x = _samples(rng, 7, 2, ties)
    assert (
        probability_of_improvement(x, x.copy())
        == 0.5
        == metrics.probability_of_improvement(x, x.copy())
    )


def test_a_better_sample_has_probability_one() -> None:
    x = np.arange(5.0).reshape(-1, 1)
    assert probability_of_improvement(x + 10.0, x) == 1.0
    assert probability_of_improvement(x, x + 10.0) == 0.0


def test_non_finite_input_is_rliable_own_answer() -> None:
    x = np.array([[1.0], [np.nan], [3.0], [2.0]])
    y = np.array([[0.5], [2.5], [4.0], [1.0]])
    assert np.isnan(aggregate_iqm(x)) and np.isnan(metrics.aggregate_iqm(x))
    assert np.isnan(probability_of_improvement(x, y)) == np.isnan(
        metrics.probability_of_improvement(x, y)
    )


def test_bootstrap_intervals_are_unchanged() -> None:
    rng = np.random.default_rng(2)
    x, y = rng.normal(size=(10, 2)), rng.normal(size=(10, 2)) + 0.3

    def ci(iqm, poi):
        with bootstrap_seed(5) as rs:
            a = library.get_interval_estimates(
                {"x": x}, lambda s: np.array([iqm(s)]), reps=300, random_state=rs
            )
        with bootstrap_seed(6) as rs:
            b = library.get_interval_estimates({"p": (x, y)}, poi, reps=300, random_state=rs)
        return [np.ravel(v).tolist() for d in (*a, *b) for v in d.values()]

    ours = ci(aggregate_iqm, probability_of_improvement)
    assert ours == ci(metrics.aggregate_iqm, metrics.probability_of_improvement)

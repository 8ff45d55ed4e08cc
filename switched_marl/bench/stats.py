"""The leaderboard's statistics: rliable's IQM and probability of improvement (computed
without scipy's per-call overhead, equal to rliable's bit for bit) and their 95%
stratified-bootstrap CIs by rliable, with a fixed random state."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

__all__ = ["aggregate_iqm", "bootstrap_seed", "iqm_ci", "poi_ci", "probability_of_improvement"]


@contextmanager
def bootstrap_seed(seed: int) -> Iterator[np.random.RandomState]:
    """A fixed random state for one rliable bootstrap.

    rliable 1.2's ``StratifiedBootstrap.update_indices`` draws its resamples from numpy's
    global generator (``np.random.choice``), not from the ``random_state`` it is given, so
    that argument alone left the CIs random from one call to the next. This seeds the global
    generator as well, and restores its state afterwards, so nothing else is disturbed.
    """
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        yield np.random.RandomState(seed)
    finally:
        np.random.set_state(saved)


def aggregate_iqm(scores: np.ndarray) -> float:
    """rliable's ``metrics.aggregate_iqm`` (scipy's 25 % ``trim_mean`` over all entries),
    by the same operations without scipy's per-call overhead (the bootstrap calls it once
    per resample; with the function below, the ``paper`` leaderboard builds 7x faster:
    ``benchmarks/perf/leaderboard_stats.py``). Equal to rliable's value bit for bit
    (``tests/test_leaderboard_stats.py``); rliable's own for empty or non-finite input."""
    a = np.ravel(np.asarray(scores, dtype=np.float64))
    if a.size == 0 or not np.isfinite(a).all():
        from rliable import metrics

        return metrics.aggregate_iqm(scores)
    low = int(0.25 * a.shape[0])
    high = a.shape[0] - low
    return np.mean(np.partition(a, (low, high - 1))[low:high])


def probability_of_improvement(scores_x: np.ndarray, scores_y: np.ndarray) -> float:
    """rliable's ``metrics.probability_of_improvement``: per task (column) the Mann-Whitney
    U of x over y divided by the number of pairs, i.e. P(x > y) + P(x = y) / 2, averaged
    over tasks; counted over all pairs at once instead of one scipy ``mannwhitneyu`` call
    per task and resample (about 5 ms each). Equal to rliable's value bit for bit (the
    counts are exact); rliable's own for empty or non-finite input."""
    x = np.asarray(scores_x, dtype=np.float64)
    y = np.asarray(scores_y, dtype=np.float64)
    if x.size == 0 or y.size == 0 or not (np.isfinite(x).all() and np.isfinite(y).all()):
        from rliable import metrics

        return metrics.probability_of_improvement(scores_x, scores_y)
    greater = (x[:, None, :] > y[None, :, :]).sum(axis=(0, 1))
    ties = (x[:, None, :] == y[None, :, :]).sum(axis=(0, 1))
    per_task = (greater + 0.5 * ties) / (x.shape[0] * y.shape[0])
    return np.mean(per_task)


def iqm_ci(
    values: np.ndarray, reps: int, seed: int, stat: str = "iqm"
) -> tuple[float, tuple[float, float]]:
    """The IQM (or the mean) of ``values`` with its 95% stratified-bootstrap CI (rliable)."""
    from rliable import library, metrics

    aggregate = aggregate_iqm if stat == "iqm" else metrics.aggregate_mean
    with bootstrap_seed(seed) as random_state:
        point, interval = library.get_interval_estimates(
            {"x": values.reshape(-1, 1) if values.ndim == 1 else values},
            lambda s: np.array([aggregate(s)]),
            reps=reps,
            random_state=random_state,
        )
    return float(point["x"][0]), (float(interval["x"][0][0]), float(interval["x"][1][0]))


def poi_ci(x: np.ndarray, y: np.ndarray, reps: int, seed: int) -> tuple[float, tuple[float, float]]:
    """P(X > Y) of the runs x tasks matrices ``x`` and ``y`` with its 95%
    stratified-bootstrap CI (rliable)."""
    from rliable import library

    with bootstrap_seed(seed) as random_state:
        point, interval = library.get_interval_estimates(
            {"p": (x, y)},
            probability_of_improvement,
            reps=reps,
            random_state=random_state,
        )
    low, high = np.ravel(interval["p"])
    return float(point["p"]), (float(low), float(high))

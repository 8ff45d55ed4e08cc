"""The size limits that make bad input fail fast, each raisable by an environment variable.

| limit | default | environment variable | where |
|---|---|---|---|
| steps of a card's horizon (tf / dt) | 1 000 000 | ``SWITCHED_MARL_MAX_HORIZON_STEPS`` | cards |
| state dimension of the exact partition check | 6 | ``SWITCHED_MARL_EXACT_PARTITION_MAX_DIM`` | cards |
| seeds of a suite | 1000 | ``SWITCHED_MARL_MAX_SEEDS`` | suites |
| runs of a suite (envs x algorithms x seeds) | 20 000 | ``SWITCHED_MARL_MAX_RUNS`` | suites |
| episodes of a run | 1 000 000 | ``SWITCHED_MARL_MAX_EPISODES`` | suites, ``train`` |
| env steps of a run (episodes x horizon) | 10^9 | ``SWITCHED_MARL_MAX_RUN_STEPS`` | suites |
| env steps of a suite (all its runs) | 10^10 | ``SWITCHED_MARL_MAX_SUITE_STEPS`` | suites |
| default timeout of a run, seconds | 604 800 (7 days) | ``SWITCHED_MARL_MAX_TIMEOUT_S`` | ``bench`` |

Above the exact partition check's dimension, cards get a sampled coverage check instead
(:mod:`switched_marl.systems.geometry`); the default timeout is capped at its limit (a
budget cannot make it grow without bound); the other limits refuse with an error that
names the value, the limit and its variable.
"""

from __future__ import annotations

import os

__all__ = ["LIMITS", "budget_problem", "hint", "limit"]

#: name -> (default, environment variable)
LIMITS: dict[str, tuple[int, str]] = {
    "MAX_HORIZON_STEPS": (1_000_000, "SWITCHED_MARL_MAX_HORIZON_STEPS"),
    "EXACT_PARTITION_MAX_DIM": (6, "SWITCHED_MARL_EXACT_PARTITION_MAX_DIM"),
    "MAX_SEEDS": (1000, "SWITCHED_MARL_MAX_SEEDS"),
    "MAX_RUNS": (20_000, "SWITCHED_MARL_MAX_RUNS"),
    "MAX_EPISODES": (1_000_000, "SWITCHED_MARL_MAX_EPISODES"),
    "MAX_RUN_STEPS": (10**9, "SWITCHED_MARL_MAX_RUN_STEPS"),
    "MAX_SUITE_STEPS": (10**10, "SWITCHED_MARL_MAX_SUITE_STEPS"),
    "MAX_TIMEOUT_S": (7 * 24 * 3600, "SWITCHED_MARL_MAX_TIMEOUT_S"),
}


def limit(name: str) -> int:
    """The value of limit ``name`` (:data:`LIMITS`): its environment variable, else its
    default. Raises ``ValueError`` for a variable that is not an integer."""
    default, var = LIMITS[name]
    raw = os.environ.get(var)
    if raw is None:
        return default
    try:
        return int(raw)
    except ValueError:
        raise ValueError(f"environment variable {var}={raw!r} must be an integer") from None


def hint(name: str) -> str:
    """``"(NAME; raise it with the environment variable VAR)"`` for an error message."""
    return f"({name}; raise it with the environment variable {LIMITS[name][1]})"


def budget_problem(episodes: int, horizon: int) -> str | None:
    """Why a run of ``episodes`` episodes of ``horizon`` steps is over the limits, or None."""
    most = limit("MAX_EPISODES")
    if episodes > most:
        return f"more than the {most} episodes a run may have " + hint("MAX_EPISODES")
    most = limit("MAX_RUN_STEPS")
    if episodes * horizon > most:
        return (
            f"{episodes} episodes x {horizon} steps = {episodes * horizon} env steps, more "
            f"than the {most} a run may have " + hint("MAX_RUN_STEPS")
        )
    return None

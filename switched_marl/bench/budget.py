"""A suite's budget within the limits: episodes and env steps per run and per suite.

Checked when the suite loads (``bench --dry-run`` included), so a typo such as
``episodes = 1000000000000`` fails at once with the limit and its variable
(:mod:`switched_marl.limits`) instead of scheduling runs that never end.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from switched_marl.catalogue import load_system
from switched_marl.limits import budget_problem, hint, limit

__all__ = ["check_budgets"]


def check_budgets(
    path: Path,
    envs: list[str],
    algos: list[str],
    n_seeds: int,
    data: dict[str, Any],
    per_algorithm: dict[str, dict[str, Any]],
    per_env: dict[str, dict[str, Any]],
) -> None:
    """Episodes and env steps of each run and of the whole suite within :mod:`limits`."""
    from switched_marl.bench.suite import _err, _int

    total = 0
    for env_id in envs:
        horizon = load_system(env_id).horizon
        for algo in algos:
            where, episodes = "episodes", data["episodes"]
            if "episodes" in per_env.get(env_id, {}):
                where, episodes = f'env."{env_id}".episodes', per_env[env_id]["episodes"]
            elif "episodes" in per_algorithm.get(algo, {}):
                where, episodes = f"algorithm.{algo}.episodes", per_algorithm[algo]["episodes"]
            episodes = _int(path, where, episodes, 1)
            why = budget_problem(episodes, horizon)
            if why is not None:
                raise _err(path, where, episodes, f"{env_id}: {why}")
            total += episodes * horizon * n_seeds
    most = limit("MAX_SUITE_STEPS")
    if total > most:
        raise _err(
            path,
            "episodes",
            data["episodes"],
            f"the suite's runs take {total} env steps in all, more than the {most} a suite "
            "may have " + hint("MAX_SUITE_STEPS"),
        )

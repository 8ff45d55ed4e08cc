"""The one place where a tuning study trains: :func:`train_trials`.

Today it trains each configuration's seeds side by side with the existing lockstep trainer
(:func:`~switched_marl.algorithms.lockstep.train_lockstep`, one process, S seeds), or one
by one with :func:`~switched_marl.algorithms.runner.train` where lockstep does not apply
(plug-ins). When the per-row-hyperparameter lockstep engine lands (issue 20: K configs x S
seeds in one process), this function is the only one to switch to it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["TrialConfig", "TrialRun", "train_trials"]


@dataclass(frozen=True)
class TrialConfig:
    """One configuration to train: algorithm-config and TrainConfig overrides."""

    overrides: dict[str, Any]
    train: dict[str, Any] = field(default_factory=dict)


@dataclass
class TrialRun:
    """One (configuration, seed) run: its final deterministic policy's score and curve."""

    seed: int
    status: str
    J: float | None
    score: float | None
    curve: list[tuple[int, float | None]]
    wall_s: float


def _finite(x: Any) -> float | None:
    return float(x) if isinstance(x, int | float) and math.isfinite(x) else None


def _run_of(seed: int, result: Any, wall_s: float) -> TrialRun:
    final = result.summary["final"]
    curve = [(int(row["episode"]), _finite(row.get("normalized_score"))) for row in result.curve]
    return TrialRun(
        seed=seed,
        status=str(result.summary["status"]),
        J=_finite(final.get("J")),
        score=_finite(final.get("normalized_score")),
        curve=curve,
        wall_s=wall_s,
    )


def train_trials(
    env_id: str,
    algo: str | type,
    configs: Sequence[TrialConfig],
    seeds: Sequence[int],
    episodes: int,
    *,
    eval_every: int = 0,
) -> list[list[TrialRun]]:
    """Train every configuration of ``configs`` on every seed of ``seeds`` for ``episodes``
    episodes (from the config dataclass's defaults, no preset); one list of runs per
    configuration, in seed order."""
    from switched_marl.algorithms.lockstep import supports_lockstep, train_lockstep
    from switched_marl.algorithms.runner import train

    out: list[list[TrialRun]] = []
    for config in configs:
        train_overrides = {**config.train, "episodes": int(episodes), "eval_every": eval_every}
        kw = {"preset": None, "overrides": config.overrides, "train_overrides": train_overrides}
        start = time.perf_counter()
        if supports_lockstep(algo, env_id, **kw):
            results = train_lockstep(env_id, algo, seeds=list(seeds), **kw)
            share = (time.perf_counter() - start) / len(results)
            out.append([_run_of(s, r, share) for s, r in zip(seeds, results, strict=True)])
            continue
        runs = []
        for seed in seeds:
            t0 = time.perf_counter()
            result = train(env_id, algo, seed=int(seed), logger=None, **kw)
            runs.append(_run_of(int(seed), result, time.perf_counter() - t0))
        out.append(runs)
    return out

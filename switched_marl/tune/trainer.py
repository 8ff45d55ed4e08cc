"""The one place where a tuning study trains: :func:`train_trials`.

Configurations that differ only in per-row hyperparameters
(:data:`~switched_marl.training.lockstep.ROW_FIELDS`: learning rates, noise, their schedules,
tau, gamma, value scale) train as one per-row lockstep group, K configs x S seeds in one process
(:func:`~switched_marl.training.train_rows`); the rest (and plug-ins that lockstep does not
support) train one run at a time with :func:`~switched_marl.training.train`.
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


def _groups(configs: Sequence[TrialConfig]) -> dict[str, list[int]]:
    """Indices of ``configs`` by what a lockstep group must share (train settings and every
    override that is not a per-row field)."""
    from switched_marl.bench.spec import canonical_json
    from switched_marl.training.lockstep import ROW_FIELDS

    groups: dict[str, list[int]] = {}
    for i, c in enumerate(configs):
        shared = {k: v for k, v in c.overrides.items() if k not in ROW_FIELDS}
        groups.setdefault(canonical_json([shared, c.train]), []).append(i)
    return groups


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
    from switched_marl.training import Row, supports_lockstep, train, train_rows
    from switched_marl.training.lockstep import ROW_FIELDS

    out: list[list[TrialRun] | None] = [None] * len(configs)
    for members in _groups(configs).values():
        first = configs[members[0]]
        shared = {k: v for k, v in first.overrides.items() if k not in ROW_FIELDS}
        train_overrides = {**first.train, "episodes": int(episodes), "eval_every": eval_every}
        kw = {"preset": None, "train_overrides": train_overrides}
        if supports_lockstep(algo, env_id, overrides=first.overrides, **kw):
            rows = [
                Row(int(seed), {k: v for k, v in configs[i].overrides.items() if k in ROW_FIELDS})
                for i in members
                for seed in seeds
            ]
            start = time.perf_counter()
            results = train_rows(env_id, algo, rows, overrides=shared, **kw)
            share = (time.perf_counter() - start) / len(results)
            for j, i in enumerate(members):
                chunk = results[j * len(seeds) : (j + 1) * len(seeds)]
                out[i] = [_run_of(int(s), r, share) for s, r in zip(seeds, chunk, strict=True)]
            continue
        for i in members:
            runs = []
            for seed in seeds:
                t0 = time.perf_counter()
                result = train(
                    env_id, algo, seed=int(seed), logger=None, overrides=configs[i].overrides, **kw
                )
                runs.append(_run_of(int(seed), result, time.perf_counter() - t0))
            out[i] = runs
    return [runs for runs in out if runs is not None]

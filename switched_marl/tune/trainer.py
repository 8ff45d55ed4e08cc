"""The one place where a tuning study trains: :func:`train_trials`.

Configurations that differ only in per-row hyperparameters (the algorithm class's
``row_fields``; for the row-native actor-critics learning rates, noise, their schedules, tau,
value scale, TD3's smoothing) train as one stacked group, K configs x S seeds in one process
(:func:`~switched_marl.training.train_rows`); the rest (and plug-ins that are not row-native)
train one run at a time with :func:`~switched_marl.training.train`. A callback
(a tuner's pruner) sees every run as one slot, numbered config-major (config i, seed k:
slot ``i * len(seeds) + k``), whichever way it trains.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from switched_marl.tune.score import tuning_score

__all__ = ["TrialConfig", "TrialRun", "row_fields", "train_trials"]

if TYPE_CHECKING:
    from switched_marl.training import Callbacks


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
    j_zero = float(final["J_zero"])
    curve = [(int(row["episode"]), tuning_score(row.get("J"), j_zero)) for row in result.curve]
    return TrialRun(
        seed=seed,
        status=str(result.summary["status"]),
        J=_finite(final.get("J")),
        score=tuning_score(final.get("J"), j_zero),
        curve=curve,
        wall_s=wall_s,
    )


def _slots_as(callbacks: Callbacks | None, slots: Sequence[int]) -> Callbacks | None:
    """``callbacks`` seen through a group's slot numbers: local slot j is global ``slots[j]``."""
    if callbacks is None:
        return None
    from switched_marl.training import Callbacks

    class Renumbered(Callbacks):
        def on_batch(self, batch: Any) -> None:
            callbacks.on_batch(batch)

        def on_observed(self, metrics: dict[str, float]) -> None:
            callbacks.on_observed(metrics)

        def on_evaluated(self, slot: int, row: dict[str, Any]) -> None:
            callbacks.on_evaluated(slots[slot], row)

        def stop_slot(self, slot: int, row: dict[str, Any]) -> bool:
            return callbacks.stop_slot(slots[slot], row)

        def state(self) -> Any:
            return callbacks.state()

        def load_state(self, state: Any) -> None:
            callbacks.load_state(state)

    return Renumbered()


def row_fields(algo: str | type) -> tuple[str, ...]:
    """The config fields in which the rows of one stacked group of ``algo`` may differ: its
    class's ``row_fields`` (none for an algorithm that is not row-native)."""
    from switched_marl.algorithms.base import is_row_native
    from switched_marl.training.api import resolve_algorithm

    cls = resolve_algorithm(algo, None)[0]
    return tuple(getattr(cls, "row_fields", ())) if is_row_native(cls) else ()


def _groups(configs: Sequence[TrialConfig], fields: Sequence[str]) -> dict[str, list[int]]:
    """Indices of ``configs`` by what a stacked group must share (train settings and every
    override that is not one of the per-row ``fields``)."""
    from switched_marl.bench.spec import canonical_json

    groups: dict[str, list[int]] = {}
    for i, c in enumerate(configs):
        shared = {k: v for k, v in c.overrides.items() if k not in fields}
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
    callbacks: Callbacks | None = None,
    checkpoint: Path | None = None,
    seal_key: str | None = None,
) -> list[list[TrialRun]]:
    """Train every configuration of ``configs`` on every seed of ``seeds`` for ``episodes``
    episodes (from the config dataclass's defaults, no preset); one list of runs per
    configuration, in seed order. ``callbacks``: the loop's hooks over every run (slots
    numbered config-major); once a configuration's run is pruned, its seeds not yet
    started are not trained (its list is shorter). ``checkpoint``: a file for the training
    state of the lockstep groups (``<stem>-<group>.pt`` beside it for the second group on),
    which a killed trial resumes from (:mod:`~switched_marl.training.checkpoint`); with
    ``seal_key`` only if the study sealed it (:mod:`switched_marl.bench.seal`)."""
    from switched_marl.training import Row, supports_lockstep, train, train_rows

    fields = row_fields(algo)
    out: list[list[TrialRun] | None] = [None] * len(configs)
    for g, members in enumerate(_groups(configs, fields).values()):
        first = configs[members[0]]
        shared = {k: v for k, v in first.overrides.items() if k not in fields}
        train_overrides = {**first.train, "episodes": int(episodes), "eval_every": eval_every}
        kw = {"preset": None, "train_overrides": train_overrides}
        if supports_lockstep(algo, env_id, overrides=first.overrides, **kw):
            rows = [
                Row(int(seed), {k: v for k, v in configs[i].overrides.items() if k in fields})
                for i in members
                for seed in seeds
            ]
            slots = [i * len(seeds) + k for i in members for k in range(len(seeds))]
            start = time.perf_counter()
            hooks = _slots_as(callbacks, slots)
            ckpt = None
            if checkpoint is not None:
                ckpt = checkpoint if g == 0 else checkpoint.with_stem(f"{checkpoint.stem}-{g}")
                if seal_key is not None:
                    from switched_marl.bench.seal import SealingCallbacks, admit

                    admit(ckpt, ckpt.name, seal_key)
                    hooks = SealingCallbacks(hooks, ckpt, ckpt.name, seal_key)
            results = train_rows(
                env_id, algo, rows, overrides=shared, callbacks=hooks, checkpoint=ckpt, **kw
            )
            if seal_key is not None and ckpt is not None and not ckpt.exists():
                from switched_marl.bench.seal import seal_path

                seal_path(ckpt).unlink(missing_ok=True)
            # the group's wall time, with the part before a checkpoint it resumed from
            wall = max(float(r.summary.get("wall_time_s", 0.0)) for r in results)
            share = max(time.perf_counter() - start, wall) / len(results)
            for j, i in enumerate(members):
                chunk = results[j * len(seeds) : (j + 1) * len(seeds)]
                out[i] = [_run_of(int(s), r, share) for s, r in zip(seeds, chunk, strict=True)]
            continue
        for i in members:
            runs = []
            for k, seed in enumerate(seeds):
                t0 = time.perf_counter()
                hooks = _slots_as(callbacks, [i * len(seeds) + k])
                over = configs[i].overrides
                result = train(
                    env_id, algo, seed=int(seed), logger=None, overrides=over, callbacks=hooks, **kw
                )
                runs.append(_run_of(int(seed), result, time.perf_counter() - t0))
                if runs[-1].status == "pruned":
                    break
            out[i] = runs
    return [runs for runs in out if runs is not None]

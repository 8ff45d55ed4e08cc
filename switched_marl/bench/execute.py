"""The one module of the benchmarks that knows the algorithms package.

:func:`execute_run` turns a :class:`~switched_marl.bench.spec.RunSpec` into a
:class:`~switched_marl.bench.spec.RunOutcome` by calling
:func:`switched_marl.training.train` (the same entry point as
``switched-marl train``), so every algorithm, built-in or plug-in, is trained and evaluated
by the same protocol. :func:`check_algorithm` and :func:`check_config` validate a suite's
algorithm names and overrides against the registry and the presets before anything runs.

Mapping of the spec onto ``train``::

    train(spec.env_id, spec.algo, seed=spec.seed,
          preset=spec.preset or "auto",                      # "auto": algorithms/<algo>.toml
          overrides=spec.overrides,                          # algorithm config fields
          train_overrides={**spec.train, "episodes": spec.episodes,
                           "eval_every": spec.eval_every},  # run settings
          out=None, logger=None, progress=False, threads=1)

:func:`execute_runs` trains several seeds of one (env, algorithm, config) side by side in
one process (``train_lockstep``, the same results per seed to floating-point tolerance);
the local runner groups the seeds of each configuration that supports it
(:func:`lockstep_group_key`) into one such task. Each seed's result maps onto its own
outcome exactly as a plain run's; its ``wall_time_s`` is its share of the group's.

The mapping of a result onto the outcome: ``summary["status"] == "completed"`` with a finite
final J is ``ok``, any other status is ``failed`` with that status as the reason and no
final J (the J it reached goes to ``extra["J_at_failure"]``); the curve
is ``[(row["episode"], row["J"])]``; ``summary["agents"]`` are the per-agent counts; the
final evaluation's modes, switching times, visits and controls u(t) go to ``extra``, and
so does the score over the card's evaluation start states (``extra["start_set"]``,
:func:`switched_marl.optimal.eval_starts.score_run_starts`; None for a card without them).
"""

from __future__ import annotations

import hashlib
import math
import time
from pathlib import Path
from typing import Any

from switched_marl.bench.spec import RunOutcome, RunSpec, canonical_json

__all__ = [
    "available_algorithms",
    "check_algorithm",
    "check_config",
    "execute_run",
    "execute_runs",
    "lockstep_group_key",
]

_INSTALL_HINT = "the algorithms package (switched_marl.algorithms) is not importable"


def available_algorithms() -> list[str]:
    """Names the registry knows (built-ins and installed plug-ins)."""
    try:
        from switched_marl.algorithms.registry import algorithm_names
    except ImportError as exc:
        raise ImportError(f"{_INSTALL_HINT}: {exc}") from exc
    return algorithm_names()


def check_algorithm(name: str) -> None:
    """Raise ``KeyError`` / ``ValueError`` / ``ImportError`` unless ``name`` resolves to an
    algorithm class (registry name, entry point or ``module:Class``)."""
    try:
        from switched_marl.algorithms.registry import get_algorithm
    except ImportError as exc:
        raise ImportError(f"{_INSTALL_HINT}: {exc}") from exc
    try:
        get_algorithm(name)
    except TypeError as exc:
        raise ValueError(str(exc)) from exc


def check_config(
    algo: str,
    env_id: str,
    preset: str | None,
    overrides: dict[str, Any] | None,
    train: dict[str, Any] | None = None,
) -> None:
    """Raise ``ValueError`` (the presets' ``PresetError``) unless the preset, overrides and
    run settings build a valid config of ``algo`` for ``env_id``."""
    from switched_marl.algorithms.presets import default_preset_path, resolve
    from switched_marl.algorithms.registry import get_config_class

    config_class = get_config_class(algo)
    if preset is None and ":" not in algo:
        path: str | Path | None = default_preset_path(algo)
    else:
        path = preset
    resolve(config_class, env_id, path, overrides or {}, train or None)


def _finite_or_none(value: Any) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _train_overrides(spec: RunSpec) -> dict[str, Any]:
    return {**spec.train, "episodes": spec.episodes, "eval_every": spec.eval_every}


def execute_run(spec: RunSpec) -> RunOutcome:
    """Train and evaluate one run (see the module docstring for the mapping).

    Exceptions propagate: the runner records them as failed runs with a traceback.
    """
    from switched_marl.algorithms.baselines.run import is_model_based, run_model_based
    from switched_marl.training.api import train

    start = time.perf_counter()
    if is_model_based(spec.algo):  # one evaluation episode, no training (its compute timed)
        result = run_model_based(
            spec.env_id,
            spec.algo,
            seed=spec.seed,
            preset=spec.preset if spec.preset is not None else "auto",
            overrides=dict(spec.overrides),
            train_overrides=_train_overrides(spec),
        )
        return _outcome(spec, result, time.perf_counter() - start)
    result = train(
        spec.env_id,
        spec.algo,
        seed=spec.seed,
        preset=spec.preset if spec.preset is not None else "auto",
        overrides=dict(spec.overrides),
        train_overrides=_train_overrides(spec),
        out=None,
        logger=None,
        progress=False,
        threads=1,
    )
    return _outcome(spec, result, time.perf_counter() - start)


def lockstep_group_key(spec: RunSpec) -> tuple[Any, ...] | None:
    """The key grouping ``spec`` with the other seeds of its (env, algorithm, config) for
    one lockstep task (:func:`execute_runs`), or None if its configuration trains only on
    the plain engine (it is not row-native: :func:`switched_marl.training.api.supports_lockstep`)."""
    from switched_marl.algorithms.baselines.run import is_model_based
    from switched_marl.training.api import supports_lockstep

    try:
        if is_model_based(spec.algo):  # nothing to train side by side
            return None
        ok = supports_lockstep(
            spec.algo,
            spec.env_id,
            preset=spec.preset if spec.preset is not None else "auto",
            overrides=dict(spec.overrides),
            train_overrides=_train_overrides(spec),
        )
    except Exception:  # an invalid config fails in its own (plain) run, with its message
        return None
    return _group_key(spec) if ok else None


def _group_key(spec: RunSpec) -> tuple[Any, ...]:
    """Everything of ``spec`` that determines its run, except the seed."""
    return (
        spec.suite,
        spec.env_id,
        spec.algo,
        spec.preset,
        canonical_json(spec.overrides),
        canonical_json(spec.train),
        spec.episodes,
        spec.eval_every,
        spec.config_hash,
    )


def execute_runs(
    specs: list[RunSpec], checkpoints: Path | None = None, seal_key: str | None = None
) -> list[RunOutcome]:
    """Train the seeds of ``specs`` (one env, algorithm and config) in lockstep, in one
    process (:func:`switched_marl.training.train_lockstep`); one outcome per
    spec, in order, as :func:`execute_run` maps a plain run. ``wall_time_s`` of each is
    its share of the group's wall time (the group's wall time over its seeds).

    ``checkpoints``: a folder for the group's training checkpoint (named by its runs'
    keys), so a group killed mid-run resumes from its last evaluation when the same
    runs are grouped again (:mod:`switched_marl.training.checkpoint`).

    Raises ``ValueError`` if the specs differ in anything but the seed. Exceptions
    propagate: the runner records them as failed runs of the whole group.
    """
    from switched_marl.training.api import train_lockstep

    if not specs:
        return []
    first = specs[0]
    for spec in specs:
        if _group_key(spec) != _group_key(first):
            raise ValueError(f"execute_runs: {spec.label} is not a seed of {first.label}'s group")
    checkpoint, callbacks = None, None
    if checkpoints is not None:
        keys = canonical_json([list(map(str, spec.key)) for spec in specs])
        checkpoint = checkpoints / f"{hashlib.sha256(keys.encode()).hexdigest()[:16]}.pt"
        if seal_key is not None:
            from switched_marl.bench.seal import SealingCallbacks, admit

            admit(checkpoint, keys, seal_key)
            callbacks = SealingCallbacks(None, checkpoint, keys, seal_key)
    start = time.perf_counter()
    results = train_lockstep(
        first.env_id,
        first.algo,
        seeds=[spec.seed for spec in specs],
        preset=first.preset if first.preset is not None else "auto",
        overrides=dict(first.overrides),
        train_overrides=_train_overrides(first),
        threads=1,
        checkpoint=checkpoint,
        callbacks=callbacks,
    )
    if callbacks is not None and not checkpoint.exists():
        from switched_marl.bench.seal import seal_path

        seal_path(checkpoint).unlink(missing_ok=True)
    # the group's wall time, with the part before a checkpoint it resumed from
    wall = max(float(r.summary.get("wall_time_s", 0.0)) for r in results)
    share = max(time.perf_counter() - start, wall) / len(specs)
    outcomes = [_outcome(spec, res, share) for spec, res in zip(specs, results, strict=True)]
    cpu = max(float(r.summary.get("cpu_time_s", 0.0)) for r in results)
    for outcome in outcomes:  # the run's share of the group process's CPU seconds
        outcome.extra["cpu_time_s"] = round(cpu / len(specs), 3)
    return outcomes


def _outcome(spec: RunSpec, result: Any, wall_time_s: float) -> RunOutcome:
    """The outcome of a finished ``train`` result (module docstring)."""
    summary = result.summary
    final = summary.get("final", {})
    status = summary.get("status", "completed")
    final_J = _finite_or_none(final.get("J"))
    ok = status == "completed" and final_J is not None and not final.get("diverged", False)
    # the final policy's controls u(t) (closed loop, float64; the trainer's summary keeps
    # them): with the card's x0 they reproduce the trajectory, for the u(t) and partition plots
    controls = [[float(v) for v in row] for row in final.get("controls") or []] if ok else []
    extra = {
        key: summary.get(key)
        for key in (
            "episodes",
            "env_steps",
            "updates",
            "updates_per_s",
            "env_steps_per_s",
            "algorithm_class",
            "preset",
            "versions",
            "lockstep",
            "cpu_time_s",
        )
    }
    # a model-based reference's kind and compute per episode and per step (issue 42)
    extra.update({key: summary[key] for key in ("kind", "compute") if key in summary})
    extra.update(
        {
            "modes": final.get("modes"),
            "switching_times": final.get("switching_times"),
            "visits": final.get("visits"),
            "J_zero_at_run": final.get("J_zero"),
            "J_star_at_run": final.get("J_star"),
            "controls": controls,
        }
    )
    if ok and getattr(result, "algorithm", None) is not None:  # issue 43: the second score
        from switched_marl.optimal.eval_starts import score_run_starts

        extra["start_set"] = score_run_starts(spec.env_id, result.algorithm)
    if not ok:  # a failed row keeps the J it reached in the message, never as final_J
        extra["J_at_failure"] = final.get("J")
    return RunOutcome(
        status="ok" if ok else "failed",
        final_J=final_J if ok else None,
        curve=[(int(row["episode"]), float(row["J"])) for row in result.curve],
        wall_time_s=wall_time_s,
        reason="" if ok else (status if status != "completed" else "diverged"),
        message="" if ok else str(summary.get("message") or f"final J = {final.get('J')!r}"),
        agent_stats={k: dict(v) for k, v in summary.get("agents", {}).items()},
        extra=extra,
    )

"""The training entry points: :func:`train` (one run, any algorithm; a model-based one runs
its evaluation episode), :func:`train_lockstep` (the seeds of one configuration of a
row-native algorithm side by side) and :func:`train_rows` (rows of seeds x per-row
hyperparameters side by side, for tuning). All three run the one loop
(:func:`~switched_marl.training.loop.run_slots`) through an engine: the plain engine (any
algorithm's ``observe``) or the row engine (a row-native algorithm's rows)."""

from __future__ import annotations

import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from switched_marl.algorithms.base import (
    MODEL_BASED,
    Algorithm,
    algorithm_kind,
    is_row_native,
    row_mismatch,
)
from switched_marl.algorithms.presets import default_preset_path, resolve
from switched_marl.algorithms.registry import get_algorithm
from switched_marl.catalogue import load_system
from switched_marl.training.loop import Callbacks, Slot, run_slots
from switched_marl.training.numerics import training_numerics
from switched_marl.training.outputs import TrainResult, make_logger
from switched_marl.training.plain import PlainEngine

__all__ = [
    "Row",
    "resolve_algorithm",
    "supports_lockstep",
    "train",
    "train_lockstep",
    "train_rows",
]


def resolve_algorithm(algo: str | type, preset: str | Path | None) -> tuple[type, str, Any]:
    """``(class, name, preset path)`` of ``algo`` as :func:`train` resolves them.

    ``preset="auto"`` becomes ``algorithms/<name>.toml`` for a registry name (None for a
    class or ``module:Class``).
    """
    cls = get_algorithm(algo) if isinstance(algo, str) else algo
    name = algo if isinstance(algo, str) else cls.__name__.lower()
    if preset == "auto":
        preset = default_preset_path(name) if isinstance(algo, str) and ":" not in algo else None
    return cls, name, preset


def train(
    env_id: str,
    algo: str | type = "smaddpg",
    *,
    seed: int = 0,
    preset: str | Path | None = "auto",
    overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
    backend: str = "native",
    out: str | Path | None = None,
    logger: str | None = "csv",
    progress: bool = False,
    threads: int | None = 1,
    algorithm: Algorithm | None = None,
    flush_denormal: bool = True,
    callbacks: Callbacks | None = None,
) -> TrainResult:
    """Train ``algo`` on ``env_id`` and evaluate it by the common protocol.

    Args:
        env_id: catalogue id, e.g. ``"FO-v0"``.
        algo: registry name, ``module:Class``, or an algorithm class.
        seed: seeds torch, Python and the env; the same seed gives the same run.
        preset: a preset file, ``"auto"`` (the algorithm's preset if any), or None.
        overrides: algorithm config fields overriding the preset.
        train_overrides: :class:`~switched_marl.algorithms.base.TrainConfig` overrides.
        backend: ``"native"`` or ``"pettingzoo"`` (see :func:`~switched_marl.training.env.make_env`).
        out: output folder (nothing is written when None).
        logger: TorchRL logger kind (used only with ``out``), or None.
        progress: show a rich progress bar with the latest J and gap.
        threads: torch intra-op threads during the run (1 is fastest for these small
            networks, especially on a shared machine); None leaves torch's setting.
        algorithm: an already built algorithm (its config is then taken as given).
        flush_denormal: flush denormal floats to zero during the run (see
            :func:`~switched_marl.training.numerics.training_numerics`).
        callbacks: hooks of the loop (:class:`~switched_marl.training.loop.Callbacks`).

    A model-based algorithm (kind ``"model-based"``) does not train: it runs its one
    evaluation episode (:func:`~switched_marl.algorithms.baselines.run_model_based`).
    """
    cls, name, preset = resolve_algorithm(algo, preset)
    if algorithm is None and algorithm_kind(cls) == MODEL_BASED:
        from switched_marl.algorithms.baselines import run_model_based

        kw = {"preset": preset, "overrides": overrides, "train_overrides": train_overrides}
        return run_model_based(env_id, algo, seed=seed, out=out, backend=backend, **kw)
    config, train_cfg = resolve(cls.config_class, env_id, preset, overrides, train_overrides)
    system = train_cfg.training_system(load_system(env_id))
    with training_numerics(threads, flush_denormal):
        random.seed(seed)
        torch.manual_seed(seed)
        if algorithm is None:
            algorithm = cls(system, config, seed=seed)
        else:
            config = algorithm.config  # type: ignore[attr-defined]
        out_dir = Path(out) if out is not None else None
        log = None
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            if logger:
                log = make_logger(logger, out_dir / "logs", f"{system.id}-{name}-s{seed}")
        engine = PlainEngine(system, algorithm, config, train_cfg, seed, backend)
        slot = Slot(seed=seed, algorithm=algorithm, config=config, out=out_dir, log=log)
        meta = {"name": name, "cls": cls, "backend": backend, "preset": preset}
        (result,) = run_slots(
            engine,
            [slot],
            system=system,
            train_cfg=train_cfg,
            meta=meta,
            progress=progress,
            callbacks=callbacks,
        )
    return result


@dataclass(frozen=True)
class Row:
    """One row of a stacked group: a seed and the config overrides of its own run (on top
    of the group's preset and overrides; only the algorithm class's ``row_fields`` may
    differ between rows)."""

    seed: int
    overrides: Mapping[str, Any] = field(default_factory=dict)


def supports_lockstep(
    algo: str | type,
    env_id: str,
    *,
    preset: str | Path | None = "auto",
    overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
    backend: str = "native",
) -> bool:
    """Whether :func:`train_lockstep` accepts this run configuration: a row-native
    algorithm on the native env (the preset and overrides must resolve)."""
    cls, _, preset = resolve_algorithm(algo, preset)
    resolve(cls.config_class, env_id, preset, overrides, train_overrides)
    return _rows_unsupported(cls, backend) is None


def train_rows(
    env_id: str,
    algo: str | type,
    rows: Sequence[Row],
    *,
    preset: str | Path | None = "auto",
    overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
    backend: str = "native",
    outs: Sequence[str | Path | None] | None = None,
    threads: int | None = 1,
    flush_denormal: bool = True,
    callbacks: Callbacks | None = None,
    checkpoint: str | Path | None = None,
) -> list[TrainResult]:
    """Train every row of ``rows`` (a seed and its own config overrides) side by side in one
    process; one :class:`TrainResult` per row, in order, each the run :func:`train` gives
    for that seed and config alone (to floating-point tolerance).

    ``algo`` must be row-native (:func:`~switched_marl.algorithms.base.is_row_native`),
    on the native env. For a tuning batch of K configs x S seeds, pass K x S rows. Rows
    may differ only in the class's ``row_fields``; anything else raises ``ValueError``
    naming the field, as does an unsupported configuration. Each summary also has
    ``"lockstep"``: the group's seeds and the row's share of the group's wall time.

    ``checkpoint``: a file the group's whole training state is written to at every
    evaluation on the cadence, and resumed from if it exists (a run killed in between
    ends as the uninterrupted one; :mod:`~switched_marl.training.checkpoint`). Deleted
    when the group ends.
    """
    rows = list(rows)
    if not rows:
        raise ValueError("rows must be non-empty")
    if outs is not None and len(outs) != len(rows):
        raise ValueError(f"outs must have one entry per row ({len(rows)}), got {len(outs)}")
    cls, name, preset = resolve_algorithm(algo, preset)
    configs, train_cfg = _row_configs(
        env_id, cls, name, preset, rows, overrides, train_overrides, backend
    )
    system = train_cfg.training_system(load_system(env_id))
    old_rng, old_py = torch.get_rng_state(), random.getstate()
    try:
        with training_numerics(threads, flush_denormal):
            seeds = [int(r.seed) for r in rows]
            engine, slots = _row_engine(system, cls, configs, train_cfg, seeds, outs)
            meta = {"name": name, "cls": cls, "backend": backend, "preset": preset}
            return run_slots(
                engine,
                slots,
                system=system,
                train_cfg=train_cfg,
                meta=meta,
                callbacks=callbacks,
                checkpoint=None if checkpoint is None else Path(checkpoint),
            )
    finally:
        torch.set_rng_state(old_rng)
        random.setstate(old_py)


def _row_engine(
    system: Any,
    cls: Any,
    configs: list[Any],
    train_cfg: Any,
    seeds: list[int],
    outs: Sequence[str | Path | None] | None,
) -> tuple[Any, list[Slot]]:
    """The row engine of a stacked group and one loop slot per row."""
    from switched_marl.training.rows import RowEngine

    engine = RowEngine(system, cls, configs, train_cfg, seeds)
    algorithms = engine.views()
    slots = [
        Slot(
            seed=seed,
            algorithm=algorithm,
            config=config,
            out=None if outs is None or outs[k] is None else Path(outs[k]),
        )
        for k, (seed, algorithm, config) in enumerate(zip(seeds, algorithms, configs, strict=True))
    ]
    for slot in slots:
        if slot.out is not None:
            slot.out.mkdir(parents=True, exist_ok=True)
    return engine, slots


def _row_configs(
    env_id: str,
    cls: Any,
    name: str,
    preset: Any,
    rows: Sequence[Row],
    overrides: dict[str, Any] | None,
    train_overrides: dict[str, Any] | None,
    backend: str,
) -> tuple[list[Any], Any]:
    """Each row's resolved config and the group's train config; ``ValueError`` naming the
    field when the rows cannot share a group."""
    reason = _rows_unsupported(cls, backend)
    if reason is not None:
        raise ValueError(f"lockstep training does not support this run: {reason}")
    configs, train_cfg = [], None
    for row in rows:
        row_overrides = {**(overrides or {}), **dict(row.overrides)}
        config, train_cfg = resolve(
            cls.config_class, env_id, preset, row_overrides, train_overrides
        )
        configs.append(config)
    reason = row_mismatch(configs, cls.row_fields)
    if reason is not None:
        raise ValueError(f"{env_id} {name}: {reason}")
    return configs, train_cfg


def _rows_unsupported(cls: Any, backend: str) -> str | None:
    """Why ``cls`` cannot train as stacked rows, or None if it can."""
    if not is_row_native(cls):
        name = getattr(cls, "__qualname__", repr(cls))
        return f"{name} is not row-native (it trains one run at a time with train())"
    return None if backend == "native" else f"backend={backend!r}: rows need the native env"


def train_lockstep(
    env_id: str, algo: str | type = "ddpg", *, seeds: Sequence[int], **kwargs: Any
) -> list[TrainResult]:
    """Train ``algo`` on ``env_id`` for every seed of ``seeds`` side by side: :func:`train_rows`
    with one row per seed and no per-row overrides (``seeds`` must be distinct; the other
    keyword arguments are :func:`train_rows`'s)."""
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct and non-empty, got {seeds!r}")
    return train_rows(env_id, algo, [Row(seed) for seed in seeds], **kwargs)

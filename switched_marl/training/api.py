"""The training entry points: :func:`train` (one run, any algorithm), :func:`train_lockstep`
(the seeds of one DDPG-family configuration side by side) and :func:`train_rows` (rows
of seeds x per-row hyperparameters side by side, for tuning). All three run the one loop
(:func:`~switched_marl.training.loop.run_slots`) through an engine."""

from __future__ import annotations

import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from switched_marl.algorithms.base import Algorithm, is_row_native
from switched_marl.algorithms.ddpg import adam_flags
from switched_marl.algorithms.presets import default_preset_path, resolve
from switched_marl.algorithms.registry import get_algorithm
from switched_marl.catalogue import load_system
from switched_marl.training.loop import Callbacks, Slot, run_slots
from switched_marl.training.numerics import training_numerics
from switched_marl.training.outputs import TrainResult, make_logger
from switched_marl.training.plain import PlainEngine
from switched_marl.training.rowwise import LOSS_IMPLS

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
    """
    cls, name, preset = resolve_algorithm(algo, preset)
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
    """One row of a lockstep group: a seed and the config overrides of its own run (on top
    of the group's preset and overrides; only :data:`~switched_marl.training.lockstep.ROW_FIELDS`
    may differ between rows)."""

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
    """Whether :func:`train_lockstep` accepts this run configuration."""
    from switched_marl.training.lockstep import lockstep_unsupported

    cls, _, preset = resolve_algorithm(algo, preset)
    config, train_cfg = resolve(cls.config_class, env_id, preset, overrides, train_overrides)
    if is_row_native(cls):
        return backend == "native"
    return lockstep_unsupported(cls, config, train_cfg, backend) is None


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
    adam: str = "fused",
    flush_denormal: bool = True,
    loss: str = "rowwise",
    callbacks: Callbacks | None = None,
    checkpoint: str | Path | None = None,
) -> list[TrainResult]:
    """Train every row of ``rows`` (a seed and its own config overrides) side by side in one
    process; one :class:`TrainResult` per row, in order, each the run :func:`train` gives
    for that seed and config alone (to floating-point tolerance).

    For a tuning batch of K configs x S seeds, pass K x S rows. Rows may differ only in
    :data:`~switched_marl.training.lockstep.ROW_FIELDS`; anything else raises ``ValueError``
    naming the field, as does an unsupported configuration
    (:func:`~switched_marl.training.lockstep.lockstep_unsupported`).

    ``adam``: torch's Adam for the stacked steps: ``"fused"`` (default, fastest on CPU),
    ``"foreach"``, ``"for_loop"`` or ``"config"`` (the run's ``adam_impl``). ``loss``:
    ``"rowwise"`` (default: batched products over the rows) or ``"vmap"``. Each summary
    also has ``"lockstep"``: the group's seeds and the row's share of the group's wall time.

    ``checkpoint``: a file the group's whole training state is written to at every
    evaluation on the cadence, and resumed from if it exists (a run killed in between
    ends as the uninterrupted one; :mod:`~switched_marl.training.checkpoint`). Deleted
    when the group ends.
    """
    if adam != "config":
        adam_flags(adam)
    if loss not in LOSS_IMPLS:
        raise ValueError(f"loss must be one of {LOSS_IMPLS}, got {loss!r}")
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
            engine, slots = _row_engine(system, cls, configs, train_cfg, seeds, outs, adam, loss)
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
    adam: str,
    loss: str,
) -> tuple[Any, list[Slot]]:
    """The engine of a stacked group (the row engine for a row-native class, else the
    lockstep engine) and one loop slot per row."""
    if is_row_native(cls):
        from switched_marl.training.rows import RowEngine

        engine: Any = RowEngine(system, cls, configs, train_cfg, seeds)
        algorithms = engine.views()
    else:
        from switched_marl.training.lockstep import engine_class

        engine = engine_class(configs[0])(system, cls, configs, train_cfg, seeds, adam, loss)
        algorithms = engine.cores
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
    from switched_marl.training.lockstep import row_mismatch

    configs, train_cfg = [], None
    for row in rows:
        row_overrides = {**(overrides or {}), **dict(row.overrides)}
        config, train_cfg = resolve(
            cls.config_class, env_id, preset, row_overrides, train_overrides
        )
        reason = _rows_unsupported(cls, config, train_cfg, backend)
        if reason is not None:
            raise ValueError(f"lockstep training does not support this run: {reason}")
        configs.append(config)
    reason = row_mismatch(configs, getattr(cls, "row_fields", None))
    if reason is not None:
        raise ValueError(f"{env_id} {name}: {reason}")
    return configs, train_cfg


def _rows_unsupported(cls: Any, config: Any, train_cfg: Any, backend: str) -> str | None:
    """Why ``cls`` with ``config`` cannot train as stacked rows, or None if it can."""
    if is_row_native(cls):
        return None if backend == "native" else f"backend={backend!r}: rows need the native env"
    from switched_marl.training.lockstep import lockstep_unsupported

    return lockstep_unsupported(cls, config, train_cfg, backend)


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

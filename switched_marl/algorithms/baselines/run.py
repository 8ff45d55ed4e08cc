"""Running a model-based reference: one evaluation episode, no training, its compute.

What ``switched-marl train`` and ``bench`` do for an algorithm of kind ``"model-based"``
(:func:`~switched_marl.algorithms.base.algorithm_kind`): build it, evaluate it once by the
common protocol (:func:`~switched_marl.algorithms.evaluation.evaluate`, from the card's x0)
and write the same summary as a training run, with ``episodes = 0`` (a requested training
budget is ignored and the message says so), a one-row curve at episode 0, and
``summary["compute"]``: the wall and CPU seconds spent in the controller (its setup and
every :meth:`act`) over the episode and per step.
"""

from __future__ import annotations

import random
import time
from pathlib import Path
from typing import Any

import torch

from switched_marl.algorithms.base import MODEL_BASED, algorithm_kind

__all__ = ["is_model_based", "run_model_based"]


def is_model_based(algo: str | type) -> bool:
    """Whether ``algo`` (a registry name, ``module:Class`` or a class) is model-based."""
    if isinstance(algo, str):
        from switched_marl.algorithms.registry import get_algorithm

        algo = get_algorithm(algo)
    return algorithm_kind(algo) == MODEL_BASED


def run_model_based(
    env_id: str,
    algo: str | type,
    *,
    seed: int = 0,
    preset: str | Path | None = "auto",
    overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
    out: str | Path | None = None,
    backend: str = "native",
) -> Any:
    """Evaluate the model-based reference ``algo`` on ``env_id`` once (module docstring).

    Returns a :class:`~switched_marl.training.outputs.TrainResult` (summary, one-row
    curve, the controller); with ``out`` writes ``summary.json``, ``curve.csv`` /
    ``curve.json`` and ``policy.pt`` there, as a training run does.
    """
    from switched_marl.algorithms.evaluation import evaluate
    from switched_marl.algorithms.presets import resolve
    from switched_marl.catalogue import load_system
    from switched_marl.training.api import resolve_algorithm
    from switched_marl.training.outputs import TrainResult, curve_row, run_summary, write_outputs

    cls, name, preset = resolve_algorithm(algo, preset)
    if algorithm_kind(cls) != MODEL_BASED:
        raise TypeError(f"algorithm {name!r} is a learner: train it with switched_marl.training")
    config, train_cfg = resolve(cls.config_class, env_id, preset, overrides, train_overrides)
    system = load_system(env_id)
    random.seed(seed)
    torch.manual_seed(seed)
    start, cpu_start = time.perf_counter(), time.process_time()
    controller = cls(system, config, seed=seed)
    setup_s, setup_cpu = time.perf_counter() - start, time.process_time() - cpu_start
    final = evaluate(system, controller, train_cfg.max_abs_state)
    wall = time.perf_counter() - start
    stats = controller.agent_stats()
    compute = {
        "seconds_per_episode": round(controller.compute_s + setup_s, 6),
        "seconds_per_step": round(controller.compute_s / max(controller.steps, 1), 6),
        "max_step_seconds": round(controller.max_step_s, 6),
        "setup_seconds": round(setup_s, 6),
        "cpu_seconds_per_episode": round(controller.cpu_s + setup_cpu, 6),
        "cpu_seconds_per_step": round(controller.cpu_s / max(controller.steps, 1), 6),
        "steps": controller.steps,
    }
    if hasattr(controller, "solver"):
        compute["solver"] = controller.solver
    status = "diverged" if final.diverged else "completed"
    requested = train_cfg.episodes
    message = f"model-based: no training (training episodes asked for: {requested}; none run)"
    summary = run_summary(
        system=system,
        name=name,
        cls=cls,
        seed=seed,
        backend=backend,
        preset=preset,
        config=config,
        train_cfg=train_cfg,
        status=status,
        message=message,
        episodes=0,
        steps=0,
        wall=wall,
        train_wall=0.0,
        final=final,
        stats=stats,
    )
    summary.update(kind=MODEL_BASED, compute=compute)
    curve = [curve_row(final, stats, 0, 0, wall, [])]
    result = TrainResult(summary=summary, curve=curve, algorithm=controller)
    if out is not None:
        out_dir = Path(out)
        out_dir.mkdir(parents=True, exist_ok=True)
        write_outputs(out_dir, summary, curve, controller)
    return result

"""What a training run writes and returns: curve rows, the summary, the output files, the
logger and the progress bar.

Outputs in a run's ``out`` folder:

- ``curve.csv`` / ``curve.json``: one row per evaluation (episode, env steps, updates,
  wall time, J, gap, normalised score, modes, switching times, mean training return);
- ``policy.pt``: ``algorithm.state_dicts()`` (load with ``torch.load(..., weights_only=True)``);
- ``summary.json``: configs, stop reason, final evaluation, per-agent counts, throughput;
- ``logs/``: TorchRL logger output (CSV by default).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from switched_marl.algorithms.evaluation import Evaluation

__all__ = [
    "LOGGERS",
    "ProgressBar",
    "TrainResult",
    "curve_row",
    "make_logger",
    "run_summary",
    "write_curve",
    "write_outputs",
]

LOGGERS = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}


def make_logger(kind: str, log_dir: Path, name: str) -> Any:
    """A TorchRL logger (``csv``, ``tensorboard``, ``wandb``, ``mlflow``).

    Raises ``ImportError`` with an install hint when the logger's package is missing.
    """
    if kind not in LOGGERS:
        raise ValueError(f"logger must be one of {', '.join(LOGGERS)}, got {kind!r}")
    package = LOGGERS[kind]
    if package is not None:
        import importlib.util

        if importlib.util.find_spec(package) is None:
            raise ImportError(
                f"--logger {kind} needs the {package!r} package: pip install {package}"
            )
    from torchrl.record.loggers import get_logger

    return get_logger(kind, logger_name=str(log_dir), experiment_name=name)


@dataclass
class TrainResult:
    """What :func:`train` returns: the summary dict, the evaluation curve, the algorithm."""

    summary: dict[str, Any]
    curve: list[dict[str, Any]]
    algorithm: Any


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    return obj


def curve_row(
    ev: Evaluation,
    stats: dict[str, dict[str, int]],
    episodes: int,
    steps: int,
    wall_s: float,
    returns: list[float],
    last: Evaluation | None = None,
) -> dict[str, Any]:
    """One ``curve.csv`` row: an evaluation ``ev`` after ``episodes`` episodes (and, for
    an algorithm that evaluates an averaged policy, ``J_last`` and ``gap_last`` of its
    last iterate ``last``)."""
    row = {
        "episode": episodes,
        "env_steps": steps,
        "updates": sum(s.get("updates", 0) for s in stats.values()),
        "wall_s": round(wall_s, 3),
        "J": ev.J,
        "gap": ev.gap,
        "normalized_score": ev.normalized_score,
        "modes": "-".join(ev.modes),
        "switching_times": " ".join(f"{t:g}" for t in ev.switching_times),
        "train_return": sum(returns) / len(returns) if returns else None,
    }
    if last is not None:
        row.update(J_last=last.J, gap_last=last.gap)
    return row


def run_summary(
    *,
    system: Any,
    name: str,
    cls: type,
    seed: int,
    backend: str,
    preset: Any,
    config: Any,
    train_cfg: Any,
    status: str,
    message: str,
    episodes: int,
    steps: int,
    wall: float,
    train_wall: float,
    final: Evaluation,
    stats: dict[str, dict[str, int]],
    final_last: Evaluation | None = None,
) -> dict[str, Any]:
    """The ``summary.json`` dict of one run (see the module docstring)."""
    updates = sum(s.get("updates", 0) for s in stats.values())
    train_wall = max(train_wall, 1e-9)
    out = {
        "env": system.id,
        "algorithm": name,
        "algorithm_class": f"{cls.__module__}:{cls.__qualname__}",
        "seed": seed,
        "backend": backend,
        "preset": str(preset) if preset else None,
        "config": dataclasses.asdict(config),
        "train": dataclasses.asdict(train_cfg),
        "status": status,
        "message": message,
        "episodes": episodes,
        "env_steps": steps,
        "updates": updates,
        "wall_time_s": round(wall, 3),
        "eval_wall_time_s": round(wall - train_wall, 3),
        "updates_per_s": round(updates / train_wall, 2),
        "env_steps_per_s": round(steps / train_wall, 2),
        # with the final policy's controls u(t) (closed loop, float64): with the card's x0
        # they reproduce its trajectory (the bench stores them for its plots)
        "final": {**final.to_dict(), "controls": final.controls},
        "agents": stats,
        "versions": _versions(),
    }
    if final_last is not None:  # the last iterate of an averaged policy (evaluation.py)
        out["final_last_iterate"] = final_last.to_dict()
    return out


def _versions() -> dict[str, str]:
    import torchrl

    import switched_marl

    return {
        "switched_marl": getattr(switched_marl, "__version__", "unknown"),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
    }


def write_curve(out_dir: Path, curve: list[dict]) -> None:
    """Write the evaluation curve as ``curve.json`` and ``curve.csv`` into ``out_dir``."""
    (out_dir / "curve.json").write_text(json.dumps(_jsonable(curve), indent=2) + "\n")
    with open(out_dir / "curve.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(curve[0]) if curve else ["episode"])
        writer.writeheader()
        writer.writerows(curve)


def write_outputs(out_dir: Path, summary: dict, curve: list[dict], algorithm: Any) -> None:
    """Write ``summary.json``, ``curve.csv``/``.json`` and ``policy.pt`` into ``out_dir``."""
    (out_dir / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2) + "\n")
    write_curve(out_dir, curve)
    torch.save(algorithm.state_dicts(), out_dir / "policy.pt")


class ProgressBar:
    """Training progress over episodes with the latest evaluation's J and gap: a rich bar in
    a terminal; elsewhere (a pipe, a log file) one flushed line per evaluation, since a
    rich bar off a terminal prints only when it stops."""

    def __init__(self, episodes: int, stream: Any = None) -> None:
        import sys

        self._stream = stream if stream is not None else sys.stdout
        self._episodes = episodes
        self._live = bool(self._stream.isatty())
        if not self._live:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._bar = Progress(
            TextColumn("[bold]train"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[score]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=Console(file=self._stream),
        )
        self._task = self._bar.add_task("train", total=episodes, score="J=?")
        self._bar.start()

    def advance(self, episodes: int) -> None:
        """Training reached ``episodes``."""
        if self._live:
            self._bar.update(self._task, completed=episodes)

    def show(self, episodes: int, ev: Evaluation) -> None:
        """An evaluation after ``episodes``."""
        gap = f" gap={100 * ev.gap:.2f}%" if ev.gap is not None else ""
        if not self._live:
            line = f"train {episodes}/{self._episodes} episodes: J={ev.J:.4f}{gap}"
            print(line, file=self._stream, flush=True)
            return
        self._bar.update(self._task, completed=episodes, score=f"J={ev.J:.4f}{gap}")

    def close(self) -> None:
        """Stop the bar."""
        if self._live:
            self._bar.stop()

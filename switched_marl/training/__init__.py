"""Training: one loop (:mod:`~switched_marl.training.loop`) driving 1..S seed slots through
an engine: the plain engine (any algorithm's ``observe``,
:mod:`~switched_marl.training.plain`) or the row engine (a row-native algorithm's S rows:
seeds and per-row hyperparameters side by side, :mod:`~switched_marl.training.rows`).
It knows the algorithm protocol (:mod:`switched_marl.algorithms.base`), never a family.

- :func:`train`: one run of any algorithm (what ``switched-marl train`` calls).
- :func:`train_lockstep`: the seeds of one configuration in one process.
- :func:`train_rows`: rows of (seed, per-row overrides) in one process, e.g. a tuning
  batch of K configs x S seeds.

Importing this package is cheap; torch and torchrl load with the submodules.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "Callbacks",
    "Row",
    "TrainResult",
    "make_env",
    "supports_lockstep",
    "train",
    "train_lockstep",
    "train_rows",
]

_WHERE = {
    "Callbacks": "loop",
    "Row": "api",
    "TrainResult": "outputs",
    "make_env": "env",
    "supports_lockstep": "api",
    "train": "api",
    "train_lockstep": "api",
    "train_rows": "api",
}


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'switched_marl.training' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f"switched_marl.training.{_WHERE[name]}"), name)

"""Training: one loop (:mod:`~switched_marl.training.loop`) driving 1..S seed slots through
an engine: the plain engine (any algorithm's ``observe``), the row engine (a row-native
algorithm's S rows, :mod:`~switched_marl.training.rows`) or the lockstep engine (S rows of
a DDPG-family configuration, seeds and per-row hyperparameters, side by side).

- :func:`train`: one run of any algorithm (what ``switched-marl train`` calls).
- :func:`train_lockstep`: the seeds of one configuration in one process.
- :func:`train_rows`: rows of (seed, per-row overrides) in one process, e.g. a tuning
  batch of K configs x S seeds.

Importing this package is cheap; torch and torchrl load with the submodules.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "ROW_FIELDS",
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
    "ROW_FIELDS": "lockstep",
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

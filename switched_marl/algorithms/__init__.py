"""Algorithms: the plug-in protocol, the registry, and the one row-native actor-critic behind
DDPG, SMADDPG, IDDPG, TD3, SMATD3, ITD3 and MADDPG.

- :mod:`~switched_marl.algorithms.base`: the :class:`Algorithm` protocol and configs.
- :mod:`~switched_marl.algorithms.registry`: ``get_algorithm(name)`` (built-ins, the
  ``switched_marl.algorithms`` entry-point group, ``module:Class``).
- :mod:`~switched_marl.algorithms.offpolicy`: the actor-critic over R stacked rows (a
  single run is R = 1) and the DDPG and TD3 families configured on it.
- :mod:`~switched_marl.algorithms.ddpg`: the DDPG family's import path (its configs
  importable without torch).
- :mod:`~switched_marl.algorithms.evaluation`: the evaluation protocol.

Training (the loop, ``train()``, ``train_lockstep()``, ``train_rows()``) lives in
:mod:`switched_marl.training`.

Importing this package is cheap; torchrl is imported by the submodules that need it.
"""

from switched_marl.algorithms.base import Algorithm, AlgorithmConfig, TrainConfig, TrainingStopped
from switched_marl.algorithms.registry import ENTRY_POINT_GROUP, algorithm_names, get_algorithm

__all__ = [
    "ENTRY_POINT_GROUP",
    "Algorithm",
    "AlgorithmConfig",
    "TrainConfig",
    "TrainingStopped",
    "algorithm_names",
    "get_algorithm",
]

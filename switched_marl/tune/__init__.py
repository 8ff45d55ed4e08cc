"""Tuning studies for the `tuned` track (docs/protocol.md): ``switched-marl tune``.

Optuna is an optional dependency: ``pip install "switched-marl[tune]"``.
"""

from switched_marl.tune.space import SearchSpace, SearchSpaceError, load_search_space
from switched_marl.tune.trainer import TrialConfig, TrialRun, train_trials

__all__ = [
    "SearchSpace",
    "SearchSpaceError",
    "TrialConfig",
    "TrialRun",
    "load_search_space",
    "train_trials",
]

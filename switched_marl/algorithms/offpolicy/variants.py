"""TD3, SMATD3 and ITD3: configurations of the row-native core (the package docstring)."""

from __future__ import annotations

from switched_marl.algorithms.offpolicy.config import ITD3Config, SMATD3Config, TD3Config
from switched_marl.algorithms.offpolicy.core import RowActorCritic

__all__ = ["ITD3", "SMATD3", "TD3"]


class TD3(RowActorCritic):
    """TD3 (Fujimoto et al. 2018): one learner over the whole state space."""

    config_class = TD3Config


class SMATD3(RowActorCritic):
    """SMATD3: one TD3 learner per region; only the active region's acts and learns."""

    config_class = SMATD3Config


class ITD3(RowActorCritic):
    """ITD3: independent per-region TD3 learners over their own turns."""

    config_class = ITD3Config

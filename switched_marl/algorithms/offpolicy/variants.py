"""DDPG, SMADDPG, IDDPG, TD3, SMATD3 and ITD3: configurations of the row-native core (the
package docstring); each class only names its config."""

from __future__ import annotations

from switched_marl.algorithms.offpolicy.config import (
    DDPGConfig,
    IDDPGConfig,
    ITD3Config,
    SMADDPGConfig,
    SMATD3Config,
    TD3Config,
)
from switched_marl.algorithms.offpolicy.core import RowActorCritic

__all__ = ["DDPG", "IDDPG", "ITD3", "SMADDPG", "SMATD3", "TD3"]


class DDPG(RowActorCritic):
    """DDPG: one learner over the whole state space (the paper's vanilla DDPG)."""

    config_class = DDPGConfig


class SMADDPG(RowActorCritic):
    """SMADDPG (paper Algorithm 1): one DDPG learner per region; only the active region's
    acts and learns."""

    config_class = SMADDPGConfig


class IDDPG(RowActorCritic):
    """IDDPG: independent per-region DDPG learners over their own turns."""

    config_class = IDDPGConfig


class TD3(RowActorCritic):
    """TD3 (Fujimoto et al. 2018): one learner over the whole state space."""

    config_class = TD3Config


class SMATD3(RowActorCritic):
    """SMATD3: one TD3 learner per region; only the active region's acts and learns."""

    config_class = SMATD3Config


class ITD3(RowActorCritic):
    """ITD3: independent per-region TD3 learners over their own turns."""

    config_class = ITD3Config

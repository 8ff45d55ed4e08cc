"""PPO and SMAPPO: configurations of the row-native PPO core (the package docstring)."""

from __future__ import annotations

from switched_marl.algorithms.onpolicy.config import PPOConfig, SMAPPOConfig
from switched_marl.algorithms.onpolicy.core import RowPPO

__all__ = ["PPO", "SMAPPO"]


class PPO(RowPPO):
    """PPO (Schulman et al. 2017): one actor and one critic over the whole state space."""

    config_class = PPOConfig


class SMAPPO(RowPPO):
    """SMAPPO: one PPO actor per region (only the active region's acts and learns from its
    own samples) and one critic shared by the regions."""

    config_class = SMAPPOConfig

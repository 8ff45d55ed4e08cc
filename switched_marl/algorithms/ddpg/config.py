"""The DDPG family's configurations (:class:`DDPGConfig`, :class:`SMADDPGConfig`,
:class:`IDDPGConfig`), importable without torch. They are configurations of the row-native
core, defined beside TD3's in :mod:`switched_marl.algorithms.offpolicy.config` (the one
source of defaults and their documentation); this module keeps the family's import path."""

from __future__ import annotations

from switched_marl.algorithms.offpolicy.config import (
    ACTIVATIONS as CRITIC_ACTIVATIONS,
)
from switched_marl.algorithms.offpolicy.config import (
    EXPLORATIONS,
    DDPGConfig,
    IDDPGConfig,
    SMADDPGConfig,
)
from switched_marl.algorithms.offpolicy.config import (
    SCHEDULES as LR_SCHEDULES,
)
from switched_marl.algorithms.offpolicy.config import (
    schedule_factor as lr_factor,
)

__all__ = [
    "CRITIC_ACTIVATIONS",
    "EXPLORATIONS",
    "LR_SCHEDULES",
    "DDPGConfig",
    "IDDPGConfig",
    "SMADDPGConfig",
    "lr_factor",
]

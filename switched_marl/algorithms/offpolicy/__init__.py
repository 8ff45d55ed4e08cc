"""The row-native off-policy actor-critic core and the DDPG and TD3 families configured on it.

=========  ============  ===========  ==========================================
algorithm  ``agents``    transitions  tricks
=========  ============  ===========  ==========================================
DDPG       single        step         none; both losses from pre-step parameters
SMADDPG    per_region    step         as DDPG, one learner per region (switched)
IDDPG      per_region    own_turn     as DDPG, independent learners (own turns)
TD3        single        step         twin critics, target smoothing, delay 2
SMATD3     per_region    step         as TD3, one learner per region (switched)
ITD3       per_region    own_turn     as TD3, independent learners (own turns)
=========  ============  ===========  ==========================================

:class:`~switched_marl.algorithms.offpolicy.core.RowActorCritic` with
:class:`ActorCriticConfig`'s defaults (one critic, no smoothing, no delay) is DDPG with
TD3's loss order (``loss_order = "critic_first"``); :class:`DDPGConfig` sets DDPG's.
Every class trains one run (the :class:`~switched_marl.algorithms.base.Algorithm`
protocol) or, through ``from_rows``, R runs stacked in one process.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from switched_marl.algorithms.offpolicy.config import (
    ROW_FIELDS,
    ActorCriticConfig,
    DDPGConfig,
    IDDPGConfig,
    ITD3Config,
    SMADDPGConfig,
    SMATD3Config,
    TD3Config,
)

if TYPE_CHECKING:
    from switched_marl.algorithms.offpolicy.core import RowActorCritic
    from switched_marl.algorithms.offpolicy.variants import (
        DDPG,
        IDDPG,
        ITD3,
        SMADDPG,
        SMATD3,
        TD3,
    )

_LAZY = {
    "RowActorCritic": "core",
    **dict.fromkeys(("DDPG", "SMADDPG", "IDDPG", "TD3", "SMATD3", "ITD3"), "variants"),
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


__all__ = [
    "DDPG",
    "IDDPG",
    "ITD3",
    "ROW_FIELDS",
    "SMADDPG",
    "SMATD3",
    "TD3",
    "ActorCriticConfig",
    "DDPGConfig",
    "IDDPGConfig",
    "ITD3Config",
    "RowActorCritic",
    "SMADDPGConfig",
    "SMATD3Config",
    "TD3Config",
]

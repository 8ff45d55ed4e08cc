"""The row-native on-policy core (PPO, Schulman et al. 2017) and its variants.

=========  ============  =========================================================
algorithm  ``agents``    learners
=========  ============  =========================================================
PPO        single        one actor, one value critic V(x, t)
SMAPPO     per_region    one actor per region (only the active one acts and learns),
                         one value critic V(x, t) shared by the regions
=========  ============  =========================================================

Both are :class:`~switched_marl.algorithms.onpolicy.core.RowPPO` (TorchRL's
``ClipPPOLoss`` and GAE over R stacked rows); every class trains one run (the
:class:`~switched_marl.algorithms.base.Algorithm` protocol) or, through ``from_rows``, R
runs stacked in one process.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from switched_marl.algorithms.onpolicy.config import ROW_FIELDS, PPOConfig, SMAPPOConfig

if TYPE_CHECKING:
    from switched_marl.algorithms.onpolicy.core import RowPPO
    from switched_marl.algorithms.onpolicy.variants import PPO, SMAPPO

_LAZY = {"RowPPO": "core", "PPO": "variants", "SMAPPO": "variants"}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


__all__ = ["PPO", "ROW_FIELDS", "SMAPPO", "PPOConfig", "RowPPO", "SMAPPOConfig"]

"""The row-native on-policy core (PPO, Schulman et al. 2017) and its variants.

=========  ============  =========================================================
algorithm  ``agents``    learners
=========  ============  =========================================================
PPO        single        one actor, one value critic V(x, t)
SMAPPO     per_region    one actor per region (only the active one acts and learns),
                         one value critic V(x, t) shared by the regions
=========  ============  =========================================================

Both (``onpolicy.variants``) are :class:`~switched_marl.algorithms.onpolicy.core.RowPPO` (TorchRL's
``ClipPPOLoss`` and GAE over R stacked rows); every class trains one run (the
:class:`~switched_marl.algorithms.base.Algorithm` protocol) or, through ``from_rows``, R
runs stacked in one process.
"""

from __future__ import annotations

from switched_marl.algorithms.onpolicy.config import ROW_FIELDS, PPOConfig, SMAPPOConfig

# the classes (torch) live in .core and .variants; this package imports without torch
__all__ = ["ROW_FIELDS", "PPOConfig", "SMAPPOConfig"]

"""DDPG, SMADDPG and IDDPG: configurations of the row-native actor-critic core
(:mod:`switched_marl.algorithms.offpolicy`), with TD3's tricks off and DDPG's loss order.

=========  ============  ===========  ===========
algorithm  ``agents``    transitions  bootstrap
=========  ============  ===========  ===========
DDPG       single        step         own
SMADDPG    per_region    step         own (paper; ``next_region`` optional)
IDDPG      per_region    own_turn     own
=========  ============  ===========  ===========

The paper's Algorithm 1 (SMADDPG): at each step only the agent of the active region acts,
stores the transition in its own buffer and updates. After each collected batch every
agent performs ``updates_per_step`` updates per step it acted in the batch, so
``frames_per_batch = 1, updates_per_step = 1`` (the defaults) is exactly the paper's
regime. Targets: ``y = r + discount * (1 - terminated) * Q'(x', mu'(x'))``, where the
horizon step is terminal (no future after tf), ``discount`` is gamma per step (gamma^k for
IDDPG's k-step turns), and ``Q', mu'`` are the learner's own targets (``bootstrap =
"own"``, the paper) or those of the region ``x'`` lies in (``"next_region"``). Each loss is
TorchRL's ``DDPGLoss`` on the same batch and parameters (``tests/test_offpolicy.py``).

This package keeps the family's import path; the classes live in
:mod:`switched_marl.algorithms.offpolicy.variants`, the configs in
:mod:`switched_marl.algorithms.offpolicy.config`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from switched_marl.algorithms.ddpg.config import (
    CRITIC_ACTIVATIONS,
    EXPLORATIONS,
    LR_SCHEDULES,
    DDPGConfig,
    IDDPGConfig,
    SMADDPGConfig,
    lr_factor,
)

if TYPE_CHECKING:
    from switched_marl.algorithms.offpolicy.variants import DDPG, IDDPG, SMADDPG

#: the torch-backed classes, imported on first use (PEP 562) so that reading a
#: configuration (presets, suites, leaderboards) does not load torch
_LAZY = ("DDPG", "IDDPG", "SMADDPG")


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from switched_marl.algorithms.offpolicy import variants

    value = getattr(variants, name)
    globals()[name] = value
    return value


__all__ = [
    "CRITIC_ACTIVATIONS",
    "DDPG",
    "EXPLORATIONS",
    "IDDPG",
    "LR_SCHEDULES",
    "SMADDPG",
    "DDPGConfig",
    "IDDPGConfig",
    "SMADDPGConfig",
    "lr_factor",
]

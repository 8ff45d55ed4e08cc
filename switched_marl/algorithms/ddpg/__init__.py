"""One DDPG core; DDPG, SMADDPG and IDDPG are configurations of it.

=========  ============  ===========  ===========
algorithm  ``agents``    transitions  bootstrap
=========  ============  ===========  ===========
DDPG       single        step         own
SMADDPG    per_region    step         own (paper; ``next_region`` optional)
IDDPG      per_region    own_turn     own
=========  ============  ===========  ===========

Each learner is TorchRL's ``DDPGLoss`` (actor, critic, target copies of both), its own
``TensorDictReplayBuffer`` over a ``LazyTensorStorage``, ``SoftUpdate`` target tracking and
two Adam optimisers. Exploration is TorchRL's ``AdditiveGaussianModule`` with a standard
deviation of ``noise`` times the control range, or (``exploration = "ou"``) TorchRL's
``OrnsteinUhlenbeckProcessModule``, the time-correlated noise of the original DDPG paper.

The paper's Algorithm 1 (SMADDPG): at each step only the agent of the active region acts,
stores the transition in its own buffer and updates. Here, after each collected batch
every agent performs ``updates_per_step`` updates per step it acted in the batch, so
``frames_per_batch = 1, updates_per_step = 1`` (the defaults) is exactly the paper's
regime and ``frames_per_batch = N`` a cheaper per-episode one (with the runner's
``num_envs`` copies, each batch holds N steps of every copy). An agent whose buffer holds
fewer than ``max(batch_size, warmup)`` transitions skips its updates (counted in
``skipped_updates``); an agent that never acts simply never updates.

Targets (:class:`FiniteHorizonTarget`, plugged into ``DDPGLoss`` as its value estimator):
``y = r + discount * (1 - terminated) * Q'(x', mu'(x'))``, where the horizon step is
terminal (no future after tf), ``discount`` is gamma per step (gamma^k for IDDPG's k-step
turns), and ``Q', mu'`` are the learner's own targets (``bootstrap = "own"``, the paper) or
those of the region ``x'`` lies in (``"next_region"``: the composite policy's Bellman
backup, which ``DDPGLoss`` cannot do by itself).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from switched_marl.algorithms.ddpg.config import (
    ADAM_IMPLS,
    CRITIC_ACTIVATIONS,
    EXPLORATIONS,
    LR_SCHEDULES,
    DDPGConfig,
    IDDPGConfig,
    SMADDPGConfig,
    adam_flags,
    lr_factor,
)

if TYPE_CHECKING:
    from switched_marl.algorithms.ddpg.core import (
        DDPG,
        IDDPG,
        SMADDPG,
        DDPGCore,
        input_maps,
        resolve_value_scale,
        warm_ema_multi_avg_fn,
    )
    from switched_marl.algorithms.ddpg.policies import (
        ActiveGroupPolicy,
        CollectionPolicy,
        StackedGroupPolicy,
        noise_scale,
    )
    from switched_marl.algorithms.ddpg.targets import FiniteHorizonTarget, ListSoftUpdate

#: The torch-backed names and their modules, imported on first use (PEP 562) so that
#: reading a configuration (presets, suites, leaderboards) does not load torch.
_LAZY = {
    **dict.fromkeys(
        (
            "DDPG",
            "IDDPG",
            "SMADDPG",
            "DDPGCore",
            "input_maps",
            "resolve_value_scale",
            "warm_ema_multi_avg_fn",
        ),
        "core",
    ),
    **dict.fromkeys(
        ("ActiveGroupPolicy", "CollectionPolicy", "StackedGroupPolicy", "noise_scale"),
        "policies",
    ),
    **dict.fromkeys(("FiniteHorizonTarget", "ListSoftUpdate"), "targets"),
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
    "ADAM_IMPLS",
    "CRITIC_ACTIVATIONS",
    "DDPG",
    "EXPLORATIONS",
    "IDDPG",
    "LR_SCHEDULES",
    "SMADDPG",
    "ActiveGroupPolicy",
    "CollectionPolicy",
    "DDPGConfig",
    "DDPGCore",
    "FiniteHorizonTarget",
    "IDDPGConfig",
    "ListSoftUpdate",
    "SMADDPGConfig",
    "StackedGroupPolicy",
    "adam_flags",
    "input_maps",
    "lr_factor",
    "noise_scale",
    "resolve_value_scale",
    "warm_ema_multi_avg_fn",
]

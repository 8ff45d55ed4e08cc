"""Configuration of the SAC family on the row-native core: :class:`SACConfig` (one docstring
entry per field) and its switched and independent variants (importable without torch, as
the registry's config classes are).

The knobs DDPG has keep DDPG's names and meanings (:class:`ActorCriticConfig`), so presets
and search spaces carry over; SAC's own knobs default to TorchRL's sota-implementations
``sac`` values, which are SAC v2's (Haarnoja et al. 2018, arXiv 1812.05905).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from switched_marl.algorithms.offpolicy.config import ROW_FIELDS, ActorCriticConfig

__all__ = ["SAC_ROW_FIELDS", "ISACConfig", "SACConfig", "SMASACConfig"]

#: Fields in which the rows of one SAC group may differ (the core's, plus the entropy
#: temperature's: each is a per-learner tensor).
SAC_ROW_FIELDS = (*ROW_FIELDS, "alpha_init", "alpha_lr", "target_entropy")


@dataclass
class SACConfig(ActorCriticConfig):
    """SAC (Haarnoja et al. 2018, v2: twin critics, no value network, automatic entropy
    temperature): one learner over the whole state space.

    Every field of :class:`ActorCriticConfig` keeps its meaning, except that SAC explores
    with its own stochastic policy: ``noise`` must be 0, TD3's ``target_noise`` and
    ``policy_delay`` stay off, ``loss_order`` is ``"joint"`` (the three losses are taken on
    the same parameters, then each is stepped, as TorchRL's sota ``sac.py``), and there is
    no target actor (the target samples the online
    actor at ``x'``, as TorchRL's ``SACLoss``). ``value_max`` caps the soft value
    ``min_c Q'_c(x', a') - alpha log pi(a'|x')`` that the target bootstraps.

    Attributes:
        alpha_init: the entropy temperature ``alpha`` at the start (TorchRL: 1.0).
        alpha_lr: Adam learning rate of ``log alpha`` (SAC v2: 3e-4).
        fixed_alpha: keep ``alpha = alpha_init`` (SAC v1's fixed temperature) instead of
            tuning it to the target entropy.
        target_entropy: the target entropy per control dimension; the target is this
            times ``dim(u)`` (SAC v2's ``-dim(u)`` for the default -1).
        policy_scale_init: the policy's pre-tanh standard deviation at a zero network
            output (TorchRL's ``biased_softplus_1.0`` scale mapping: ``default_policy_scale``).
        policy_scale_min: lower bound of that standard deviation (TorchRL's ``scale_lb``).
    """

    critics: int = 2
    noise: float = 0.0
    loss_order: str = "joint"
    alpha_init: float = 1.0
    alpha_lr: float = 3e-4
    fixed_alpha: bool = False
    target_entropy: float = -1.0
    policy_scale_init: float = 1.0
    policy_scale_min: float = 0.1

    def __post_init__(self) -> None:
        super().__post_init__()
        fixed = {"noise": 0.0, "target_noise": 0.0, "policy_delay": 1, "loss_order": "joint"}
        for name, value in fixed.items():
            if getattr(self, name) != value:
                raise ValueError(
                    f"SAC: {name} must be {value!r} (SAC explores with its stochastic policy "
                    f"and steps every loss, taken on the same parameters, at every update), "
                    f"got {getattr(self, name)!r}"
                )
        for name in ("alpha_init", "alpha_lr", "policy_scale_init"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not math.isfinite(self.target_entropy):
            raise ValueError(f"target_entropy must be a finite number, got {self.target_entropy!r}")
        if not isinstance(self.fixed_alpha, bool):
            raise ValueError(f"fixed_alpha must be true or false, got {self.fixed_alpha!r}")
        # the scale mapping softplus(x + b) + 0.01 needs policy_scale_init > 0.01 (TorchRL's)
        if self.policy_scale_init <= 0.01:
            raise ValueError(f"policy_scale_init must be > 0.01, got {self.policy_scale_init!r}")
        if not (math.isfinite(self.policy_scale_min) and self.policy_scale_min >= 0):
            raise ValueError(
                f"policy_scale_min must be a finite number >= 0, got {self.policy_scale_min!r}"
            )


@dataclass
class SMASACConfig(SACConfig):
    """SMASAC: SAC learners per region, switched as SMADDPG (only the active one acts and
    learns); the widths default to Table I's FO SMADDPG nets, as ``SMATD3Config``'s do."""

    agents: str = "per_region"
    actor_hidden: tuple[int, ...] = field(default=(32, 32, 32))
    critic_hidden: tuple[int, ...] = field(default=(32, 32))


@dataclass
class ISACConfig(SMASACConfig):
    """ISAC: independent per-region SAC learners over their own turns (as IDDPG)."""

    transitions: str = "own_turn"

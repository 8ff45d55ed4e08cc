"""Configuration of MADDPG on the row-native core (importable without torch, as the
registry's config classes are)."""

from __future__ import annotations

from dataclasses import dataclass, field

from switched_marl.algorithms.offpolicy.config import ActorCriticConfig

__all__ = ["MADDPGConfig"]


@dataclass
class MADDPGConfig(ActorCriticConfig):
    """MADDPG (Lowe et al. 2017) for a switched system: one actor per region (only the
    active region's acts, as in SMADDPG) and one centralised critic per run over
    ``(x, t, one-hot of the active region, u)``, learning from every step.

    Every field is :class:`ActorCriticConfig`'s with DDPG's meaning; ``agents``,
    ``transitions`` and ``bootstrap`` are fixed (per-region actors, one transition per
    step, the target action from the actor of the region ``x'`` lies in) and TD3's tricks
    stay off (``critics = 1``, ``policy_delay = 1``, ``target_noise = 0``), with Gaussian
    exploration, one-step transitions and TD3's loss order (its own actor step). The widths
    default to Table I's FO SMADDPG nets, as ``SMATD3Config``'s do.
    """

    agents: str = "per_region"
    bootstrap: str = "next_region"
    actor_hidden: tuple[int, ...] = field(default=(32, 32, 32))
    critic_hidden: tuple[int, ...] = field(default=(32, 32))

    def __post_init__(self) -> None:
        super().__post_init__()
        fixed = {
            "agents": "per_region",
            "transitions": "step",
            "bootstrap": "next_region",
            "critics": 1,
            "policy_delay": 1,
            "target_noise": 0.0,
            "exploration": "gaussian",
            "n_steps": 1,
            "loss_order": "critic_first",
        }
        for name, value in fixed.items():
            if getattr(self, name) != value:
                raise ValueError(
                    f"MADDPG: {name} must be {value!r} (fixed by the algorithm), "
                    f"got {getattr(self, name)!r}"
                )

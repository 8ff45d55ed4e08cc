"""Configuration of the row-native PPO core: :class:`PPOConfig` (one docstring entry per
field, the one source of defaults) and :class:`SMAPPOConfig`.

The knobs DDPG has keep DDPG's names and defaults (widths, learning rates, batch size,
``gamma``, the input and return normalisation, the learning-rate schedule), so presets
and the common search space carry over; PPO's own knobs take the values of its paper
(Schulman et al. 2017, arXiv 1707.06347, Table 3, the MuJoCo settings). Importable
without torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from switched_marl.algorithms.base import AlgorithmConfig
from switched_marl.algorithms.offpolicy.config import ACTIVATIONS, SCHEDULES

__all__ = ["ROW_FIELDS", "PPOConfig", "SMAPPOConfig"]

#: Fields in which the rows of one stacked group may differ (besides the seed): each is a
#: per-row number of the core, so rows differing in them still train in one process.
ROW_FIELDS = (
    "actor_lr",
    "critic_lr",
    "lr_schedule",
    "lr_final",
    "clip_epsilon",
    "gae_lambda",
    "gamma",
    "value_scale",
    "init_log_std",
)


@dataclass
class PPOConfig(AlgorithmConfig):
    """PPO with the clipped surrogate (TorchRL's ``ClipPPOLoss``) and GAE.

    Attributes:
        agents: ``"single"`` (one actor over the whole state space) or ``"per_region"``
            (one actor per region; only the active region's actor acts, and its own
            samples train it). The critic is one per run in both (docs/algorithms.md).
        actor_hidden: actor hidden layer widths; the output is the mean of a Gaussian
            whose sample goes through a tanh scaled to the control box (``TanhNormal``).
        critic_hidden: value critic ``V(x, t)`` hidden layer widths (linear output).
        activation: hidden activation of both networks (PPO's paper: ``"tanh"``).
        actor_lr: actor Adam learning rate.
        critic_lr: critic Adam learning rate.
        batch_size: minibatch size of a gradient step (PPO's paper: 64).
        frames_per_batch: env steps of each env copy per rollout, i.e. per update
            (PPO's paper: 2048); a rollout may end mid-episode (GAE then bootstraps
            with ``V`` of the last next state, a truncation, not the horizon).
        epochs: passes over each rollout, in minibatches drawn without replacement
            (PPO's paper: 10).
        clip_epsilon: the surrogate's clip range (PPO's paper: 0.2).
        gamma: discount factor; 1 = the undiscounted finite-horizon objective J (the
            project-wide value; PPO's paper: 0.99).
        gae_lambda: GAE's lambda (PPO's paper: 0.95).
        init_log_std: the initial log standard deviation of the (state-independent,
            learned) Gaussian before the tanh (0: std 1, as OpenAI baselines' PPO).
        normalize_advantage: standardise the advantages of each minibatch (TorchRL's
            ``ClipPPOLoss(normalize_advantage=True)``); off in TorchRL and in the paper.
        normalize_inputs: feed both networks the observation through DDPG's fixed affine
            map from the card (``x`` by its start box, ``t`` to ``[-1, 1]``).
        value_scale: the critic's linear output is multiplied by this constant; ``0`` =
            the card's zero-control cost ``J_zero`` (DDPG's return normalisation).
        lr_schedule: ``"constant"``, ``"linear"`` or ``"cosine"`` from the learning rates
            at progress 0 to ``lr_final`` times them at progress 1 (DDPG's shapes).
        lr_final: the end of a non-constant ``lr_schedule``, as a fraction.
    """

    agents: str = "single"
    actor_hidden: tuple[int, ...] = (256, 256)
    critic_hidden: tuple[int, ...] = (256, 256)
    activation: str = "tanh"
    actor_lr: float = 1e-4
    critic_lr: float = 2e-4
    batch_size: int = 64
    frames_per_batch: int = 2048
    epochs: int = 10
    clip_epsilon: float = 0.2
    gamma: float = 1.0
    gae_lambda: float = 0.95
    init_log_std: float = 0.0
    normalize_advantage: bool = False
    normalize_inputs: bool = True
    value_scale: float = 0.0
    lr_schedule: str = "constant"
    lr_final: float = 0.0

    def __post_init__(self) -> None:
        choices = {
            "agents": ("single", "per_region"),
            "activation": ACTIVATIONS,
            "lr_schedule": SCHEDULES,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("batch_size", "frames_per_batch", "epochs"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
            if int(value) != value:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
            setattr(self, name, int(value))
        for name, low, high in (("gamma", 0.0, 1.0), ("gae_lambda", 0.0, 1.0)):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and low < value <= high):
                raise ValueError(f"{name} must be in ({low:g}, {high:g}], got {value!r}")
        if not (isinstance(self.clip_epsilon, int | float) and 0.0 < self.clip_epsilon < 1.0):
            raise ValueError(f"clip_epsilon must be in (0, 1), got {self.clip_epsilon!r}")
        for name in ("actor_lr", "critic_lr"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not (isinstance(self.init_log_std, int | float) and -10 <= self.init_log_std <= 2):
            raise ValueError(f"init_log_std must be in [-10, 2], got {self.init_log_std!r}")
        if not (isinstance(self.value_scale, int | float) and self.value_scale >= 0):
            raise ValueError(f"value_scale must be >= 0 (0 = automatic), got {self.value_scale!r}")
        if not (isinstance(self.lr_final, int | float) and 0.0 <= self.lr_final <= 1.0):
            raise ValueError(f"lr_final must be in [0, 1], got {self.lr_final!r}")
        for name in ("actor_hidden", "critic_hidden"):
            widths = getattr(self, name)
            if (
                not isinstance(widths, list | tuple)
                or not widths
                or not all(
                    isinstance(w, int) and not isinstance(w, bool) and w >= 1 for w in widths
                )
            ):
                raise ValueError(f"{name} must be a list of integers >= 1, got {widths!r}")
            setattr(self, name, tuple(widths))


@dataclass
class SMAPPOConfig(PPOConfig):
    """SMAPPO: one PPO actor per region, switched as SMADDPG (only the active one acts
    and learns from its own samples), one critic ``V(x, t)`` shared by the regions."""

    agents: str = "per_region"

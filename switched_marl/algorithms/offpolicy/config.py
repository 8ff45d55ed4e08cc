"""Configuration of the row-native off-policy actor-critic core: :class:`ActorCriticConfig`
(one docstring entry per field, the one source of defaults) and its DDPG and TD3 variants.

DDPG, SMADDPG and IDDPG (:class:`DDPGConfig`, ...) and TD3, SMATD3 and ITD3
(:class:`TD3Config`, ...) are configurations of the one core: TD3's tricks are three
fields, all off for DDPG (as in Stable-Baselines3, where ``DDPG`` is ``TD3`` with the
tricks off), and ``loss_order`` says which parameters the actor loss sees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from switched_marl.algorithms.base import AlgorithmConfig

__all__ = [
    "EXPLORATIONS",
    "LOSS_ORDERS",
    "ROW_FIELDS",
    "SCHEDULES",
    "ActorCriticConfig",
    "DDPGConfig",
    "IDDPGConfig",
    "ITD3Config",
    "SMADDPGConfig",
    "SMATD3Config",
    "TD3Config",
    "schedule_factor",
]

#: Values of ``lr_schedule`` and ``noise_schedule`` (DDPG's shapes).
SCHEDULES = ("constant", "linear", "cosine")
#: Hidden activations a critic may use (``stacked.ACTIVATIONS`` maps each to its function).
ACTIVATIONS = ("relu", "elu", "silu", "tanh", "softplus")
#: Values of ``exploration``.
EXPLORATIONS = ("gaussian", "ou")
#: Values of ``loss_order``.
LOSS_ORDERS = ("critic_first", "joint")
#: Fields in which the rows of one stacked group may differ (besides the seed): each is a
#: per-row tensor of the core, so rows differing in them still train in one process.
#: (``gamma`` is not: the transitions, which carry the discount, are built once per batch.)
ROW_FIELDS = (
    "actor_lr",
    "critic_lr",
    "lr_schedule",
    "lr_final",
    "tau",
    "noise",
    "noise_schedule",
    "noise_final",
    "value_scale",
    "target_noise",
    "target_noise_clip",
)


def schedule_factor(schedule: str, progress: float, final: float) -> float:
    """The multiplier of ``schedule`` at training ``progress`` in ``[0, 1]``: 1 for
    ``"constant"``; from 1 to ``final`` linearly (``"linear"``) or along a half cosine
    (``"cosine"``); ``progress`` is clipped to ``[0, 1]`` (DDPG's ``lr_factor``)."""
    if schedule == "constant":
        return 1.0
    p = min(max(float(progress), 0.0), 1.0)
    if schedule == "linear":
        return 1.0 - (1.0 - final) * p
    if schedule == "cosine":
        return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * p))
    raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")


@dataclass
class ActorCriticConfig(AlgorithmConfig):
    """The row-native actor-critic (defaults: DDPG, with DDPG's defaults).

    Attributes:
        agents: ``"single"`` (one learner over the whole state space) or ``"per_region"``
            (one learner per region; only the active region's learner acts and learns).
        transitions: ``"step"`` (one transition per env step) or ``"own_turn"`` (from a
            learner's turn to its next turn or the horizon: the independent learners).
        bootstrap: ``"own"`` (the learner's own targets at x', the paper) or
            ``"next_region"`` (the targets of the region x' lies in).
        actor_hidden: actor hidden layer widths (ReLU; tanh output scaled to the bounds).
        critic_hidden: critic hidden layer widths (linear output, as DDPG's).
        actor_lr: actor Adam learning rate (0 freezes the actor).
        critic_lr: critic Adam learning rate (0 freezes the critics).
        batch_size: minibatch size of an update.
        buffer_size: capacity of each learner's replay buffer.
        gamma: discount factor; 1 = the undiscounted finite-horizon objective J.
        tau: soft target update coefficient (the paper: tau << 1, no value). 0.05 rather
            than the common 0.005: with gamma = 1 a TD(0) backup moves the cost-to-go one
            step per target refresh (docs/quality.md).
        noise: exploration noise scale, as a fraction of the control range: the standard
            deviation of the Gaussian noise, or the OU process's ``sigma``.
        exploration: ``"gaussian"`` (independent noise at every step, TorchRL's
            ``AdditiveGaussianModule``) or ``"ou"`` (the time-correlated
            Ornstein-Uhlenbeck noise of the original DDPG, TorchRL's
            ``OrnsteinUhlenbeckProcessModule``: ``n_k = n_{k-1} - theta n_{k-1} dt +
            sigma sqrt(dt) W_k`` with the card's ``dt``, ``theta = ou_theta``, ``sigma =
            noise`` times the control range, restarted from 0 at every episode start).
            Each learner of a row has its own process per env copy, which advances at
            every step; the active learner's is added to its action.
        ou_theta: the OU process's mean-reversion rate in 1/s (``exploration = "ou"``);
            its correlation time is ``1 / ou_theta`` seconds (TorchRL's and the DDPG
            paper's 0.15).
        n_steps: ``transitions = "step"`` only: 1 (the one-step TD target) or ``n > 1``:
            n-step transitions (TorchRL's ``MultiStepTransform`` on each env copy's step
            stream): the target sums the next ``n`` rewards and bootstraps ``gamma^n``
            from the critic at ``x_{k+n}`` (or stops at the horizon). The rewards come
            from the behaviour policy (no off-policy correction, as in D4PG). Not in the
            paper.
        updates_per_step: updates per env step a learner acted in (fractions accumulate).
        warmup: a learner updates only once its buffer holds ``max(batch_size, warmup)``.
        frames_per_batch: env steps per collected batch (1 = update after every step).
        normalize_inputs: feed both networks the observation through DDPG's fixed affine
            map from the card and the critic the action mapped to ``[-1, 1]``.
        value_scale: the critic's linear output is multiplied by this constant; ``0`` =
            the card's zero-control cost ``J_zero`` (DDPG's return normalisation).
        value_max: upper bound on the bootstrapped value in the target (DDPG's cap; every
            true value is <= 0 in the catalogue); ``inf`` disables it.
        lr_schedule: ``"constant"``, ``"linear"`` or ``"cosine"`` from the learning rates
            at progress 0 to ``lr_final`` times them at progress 1 (DDPG's).
        lr_final: the end of a non-constant ``lr_schedule``, as a fraction.
        noise_schedule: the exploration noise's schedule, the shapes of ``lr_schedule``.
        noise_final: the end of a non-constant ``noise_schedule``, as a fraction.
        critic_activation: the critics' hidden activation (``"relu"``, DDPG's default).
        critics: 1 (DDPG) or 2 (TD3's clipped double Q: twin critics, the target takes the
            smaller of the two target critics, each critic regresses on it).
        policy_delay: the actor and every target network update once per this many
            critic updates (TD3: 2; DDPG: 1).
        target_noise: TD3's target policy smoothing: the standard deviation of the
            Gaussian noise added to the target action, as a fraction of the control
            half-range (the TD3 paper's ``policy_noise`` times ``max_action``); 0 = off.
        target_noise_clip: the smoothing noise is clipped to this fraction of the control
            half-range (the TD3 paper's ``noise_clip``).
        loss_order: ``"critic_first"`` (TD3's order: the critic steps, then the actor
            loss is taken on the updated critic) or ``"joint"`` (TorchRL's ``DDPGLoss``
            and its sota ``ddpg.py``: both losses from the same pre-step parameters, then
            both steps). Either way the targets update after both steps.
    """

    agents: str = "single"
    transitions: str = "step"
    bootstrap: str = "own"
    actor_hidden: tuple[int, ...] = (256, 256)
    critic_hidden: tuple[int, ...] = (256, 256)
    actor_lr: float = 1e-4
    critic_lr: float = 2e-4
    batch_size: int = 64
    buffer_size: int = 1_000_000
    gamma: float = 1.0
    tau: float = 0.05
    noise: float = 0.05
    exploration: str = "gaussian"
    ou_theta: float = 0.15
    n_steps: int = 1
    updates_per_step: float = 1.0
    warmup: int = 0
    frames_per_batch: int = 1
    normalize_inputs: bool = True
    value_scale: float = 0.0
    value_max: float = 0.0
    lr_schedule: str = "constant"
    lr_final: float = 0.0
    noise_schedule: str = "constant"
    noise_final: float = 0.0
    critic_activation: str = "relu"
    critics: int = 1
    policy_delay: int = 1
    target_noise: float = 0.0
    target_noise_clip: float = 0.5
    loss_order: str = "critic_first"

    def __post_init__(self) -> None:
        choices = {
            "agents": ("single", "per_region"),
            "transitions": ("step", "own_turn"),
            "bootstrap": ("own", "next_region"),
            "lr_schedule": SCHEDULES,
            "noise_schedule": SCHEDULES,
            "critic_activation": ACTIVATIONS,
            "exploration": EXPLORATIONS,
            "loss_order": LOSS_ORDERS,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("batch_size", "buffer_size", "frames_per_batch", "policy_delay", "n_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.transitions == "own_turn" and self.n_steps != 1:
            raise ValueError(
                f"n_steps={self.n_steps!r} needs transitions='step' (own-turn transitions "
                "already span a learner's turn)"
            )
        if not (math.isfinite(self.ou_theta) and self.ou_theta > 0):
            raise ValueError(f"ou_theta must be a finite number > 0, got {self.ou_theta!r}")
        if self.critics not in (1, 2):
            raise ValueError(f"critics must be 1 or 2, got {self.critics!r}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma!r}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau!r}")
        for name in ("lr_final", "noise_final"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        # a learning rate of 0 freezes the network (a control run: the tests' "without learning")
        nonnegative = ("noise", "updates_per_step", "warmup", "target_noise", "target_noise_clip")
        for name in (*nonnegative, "actor_lr", "critic_lr"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.value_scale < 0:
            raise ValueError(f"value_scale must be >= 0 (0 = automatic), got {self.value_scale!r}")
        for name in ("actor_hidden", "critic_hidden"):
            widths = getattr(self, name)
            if not widths or not all(isinstance(w, int) and w >= 1 for w in widths):
                raise ValueError(f"{name} must be a list of integers >= 1, got {widths!r}")
            setattr(self, name, tuple(widths))
        if self.agents == "single" and self.bootstrap == "next_region":
            raise ValueError("bootstrap='next_region' needs agents='per_region'")


@dataclass
class DDPGConfig(ActorCriticConfig):
    """DDPG (the paper's vanilla DDPG, Table I's FO nets): one learner over the whole state
    space, TD3's tricks off, both losses from the same pre-step parameters (``DDPGLoss``)."""

    loss_order: str = "joint"


@dataclass
class SMADDPGConfig(DDPGConfig):
    """SMADDPG (paper Algorithm 1): one DDPG learner per region; only the active region's
    acts, stores and learns."""

    agents: str = "per_region"
    actor_hidden: tuple[int, ...] = field(default=(32, 32, 32))
    critic_hidden: tuple[int, ...] = field(default=(32, 32))


@dataclass
class IDDPGConfig(SMADDPGConfig):
    """IDDPG: independent per-region DDPG learners over their own turns only."""

    transitions: str = "own_turn"


@dataclass
class TD3Config(ActorCriticConfig):
    """TD3 (Fujimoto et al. 2018): twin critics, target policy smoothing and a delayed
    actor, the TD3 paper's values (0.2 and 0.5 of the control half-range, delay 2)."""

    critics: int = 2
    policy_delay: int = 2
    target_noise: float = 0.2
    target_noise_clip: float = 0.5


@dataclass
class SMATD3Config(TD3Config):
    """SMATD3: TD3 learners per region, switched as SMADDPG (only the active one acts)."""

    agents: str = "per_region"
    actor_hidden: tuple[int, ...] = field(default=(32, 32, 32))
    critic_hidden: tuple[int, ...] = field(default=(32, 32))


@dataclass
class ITD3Config(SMATD3Config):
    """ITD3: independent per-region TD3 learners over their own turns (as IDDPG)."""

    transitions: str = "own_turn"

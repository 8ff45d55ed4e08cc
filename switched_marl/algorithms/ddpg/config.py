"""The DDPG-family configuration: :class:`DDPGConfig` (one docstring entry per field, the one
source of defaults) and its SMADDPG / IDDPG variants; the schedules' shapes."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from switched_marl.algorithms.base import AlgorithmConfig

__all__ = [
    "ADAM_IMPLS",
    "CRITIC_ACTIVATIONS",
    "EXPLORATIONS",
    "LR_SCHEDULES",
    "DDPGConfig",
    "IDDPGConfig",
    "SMADDPGConfig",
    "adam_flags",
    "lr_factor",
]

#: Values of ``DDPGConfig.adam_impl``.
ADAM_IMPLS = ("for_loop", "foreach", "fused")
#: Values of ``DDPGConfig.lr_schedule`` and ``DDPGConfig.noise_schedule``.
LR_SCHEDULES = ("constant", "linear", "cosine")
#: Values of ``DDPGConfig.critic_activation`` (``networks.ACTIVATIONS`` maps each to its
#: module; named here so that reading a config needs no torch). ReLU is Table I.
CRITIC_ACTIVATIONS = ("relu", "elu", "silu", "tanh", "softplus")
#: Values of ``DDPGConfig.exploration``.
EXPLORATIONS = ("gaussian", "ou")


def adam_flags(impl: str) -> dict[str, bool | None]:
    """``torch.optim.Adam``'s ``foreach`` / ``fused`` flags for ``impl`` (one of
    :data:`ADAM_IMPLS`, as ``DDPGConfig.adam_impl``)."""
    if impl not in ADAM_IMPLS:
        raise ValueError(f"adam must be 'config' or one of {ADAM_IMPLS}, got {impl!r}")
    return {"foreach": impl == "foreach", "fused": True if impl == "fused" else None}


def lr_factor(schedule: str, progress: float, final: float) -> float:
    """The multiplier of ``schedule`` at training ``progress`` in ``[0, 1]`` (of the
    learning rates for ``lr_schedule``, of the exploration noise for ``noise_schedule``).

    ``"constant"``: 1. ``"linear"``: ``1 - (1 - final) * p``. ``"cosine"``:
    ``final + (1 - final) * (1 + cos(pi p)) / 2``. Both go from 1 at ``p = 0`` to
    ``final`` at ``p = 1``; ``p`` is clipped to ``[0, 1]``.
    """
    if schedule == "constant":
        return 1.0
    p = min(max(float(progress), 0.0), 1.0)
    if schedule == "linear":
        return 1.0 - (1.0 - final) * p
    if schedule == "cosine":
        return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * p))
    raise ValueError(f"schedule must be one of {LR_SCHEDULES}, got {schedule!r}")


@dataclass
class DDPGConfig(AlgorithmConfig):
    """Configuration of the DDPG core (defaults: the paper's vanilla DDPG on FO, Table I).

    Attributes:
        agents: ``"single"`` (one learner over the whole state space) or ``"per_region"``
            (one learner per region; only the active region's learner acts).
        transitions: ``"step"`` (one transition per env step) or ``"own_turn"`` (from a
            learner's turn to its next turn or the horizon; IDDPG).
        bootstrap: ``"own"`` (the learner's own targets at x', the paper) or
            ``"next_region"`` (the targets of the region x' lies in).
        actor_hidden: actor hidden layer widths (ReLU; tanh output scaled to the bounds).
        critic_hidden: critic hidden layer widths (ReLU; linear output, see networks.py).
        actor_lr: actor Adam learning rate.
        critic_lr: critic Adam learning rate.
        batch_size: minibatch size of an update.
        buffer_size: capacity of each learner's replay buffer.
        gamma: discount factor; 1 = the undiscounted finite-horizon objective J.
        tau: soft target update coefficient (the paper: tau << 1, no value). 0.05 rather
            than the common 0.005: with gamma = 1 a TD(0) backup moves the cost-to-go one
            step per target refresh (docs/quality.md).
        noise: exploration noise scale, as a fraction of the control range: the standard
            deviation of the Gaussian noise, or the OU process's ``sigma``.
        exploration: ``"gaussian"`` (default; TorchRL's ``AdditiveGaussianModule``,
            independent noise at every step) or ``"ou"`` (TorchRL's
            ``OrnsteinUhlenbeckProcessModule``: ``n_k = n_{k-1} - theta n_{k-1} dt +
            sigma sqrt(dt) W_k`` with the card's ``dt``, ``theta = ou_theta`` and
            ``sigma = noise`` times the control range, reset to 0 at the start of every
            episode; the time-correlated process of the original DDPG, which the paper's
            "random process N" allows). Each group has its own process, which advances at
            every step (the stock multi-group TorchRL policy's behaviour). The env gets
            TorchRL's ``InitTracker`` transform for the episode starts
            (:meth:`DDPGCore.env_transforms`). Needs equal control ranges (TorchRL's
            ``sigma`` is one scalar). Works in both engines (``switched_marl.training``).
        n_steps: ``transitions = "step"`` only: 1 (default, the paper's one-step TD
            target) or ``n > 1``: n-step transitions (TorchRL's ``MultiStepTransform`` on
            each env copy's step stream, see
            :class:`~switched_marl.algorithms.ddpg.transitions.TransitionBuilder`): the
            target sums the next ``n`` rewards and bootstraps ``gamma^n`` from the
            critic at ``x_{k+n}`` (or stops at the horizon), so fewer of the critic's own
            errors enter each target. The rewards come from the behaviour policy (no
            off-policy correction, as in D4PG). Not in the paper.
        ou_theta: the OU process's mean-reversion rate in 1/s (``exploration = "ou"``);
            its correlation time is ``1 / ou_theta`` seconds. Default 0.15, TorchRL's and
            the DDPG paper's value.
        updates_per_step: updates per env step a learner acted in (fractions accumulate).
        warmup: a learner updates only once its buffer holds ``max(batch_size, warmup)``.
        frames_per_batch: env steps per collected batch (1 = update after every step).
        normalize_inputs: feed both networks the observation through a fixed affine map
            from the card (``x`` centred on the training-start box and divided by its
            half-width, ``t`` mapped to ``[-1, 1]``) and the critic the action mapped to
            ``[-1, 1]``. Not in the paper (which gives no scaling); without it the
            critic's action input spans ``[-10, 10]`` while ``t`` spans ``[0, 1]``.
        value_scale: the critic's linear output is multiplied by this constant (return
            normalisation inside the network, see ``networks.py``); ``0`` = automatic:
            the card's zero-control cost ``J_zero``. Not in the paper: a fresh critic
            otherwise needs thousands of Adam steps to reach the returns' magnitude
            (docs/quality.md).
        value_max: upper bound on the bootstrapped value ``Q'(x', mu'(x'))`` in the
            target; ``inf`` disables it. Default 0: every cost of the catalogue is
            nonnegative, so every true value is <= 0. Not in the paper: without it the
            own-target bootstrap drifts upward without bound (docs/quality.md).
        critic_advantage: 0 (default, Table I): the critic is one MLP on ``[o, u]``.
            ``c > 0``: ``Q = V(o) + c * A(o, u)``, two MLPs of the critic widths
            (a deviation from Table I, offered as an option: one action's effect on Q
            is O(dt)). No reliable gain measured, hence off (docs/quality.md).
        adam_impl: how torch runs the Adam steps: ``"foreach"`` (default; multi-tensor
            kernels, bitwise the same results as torch's CPU default ``"for_loop"``, one
            kernel per parameter, checked by ``tests/test_train_throughput.py``) or
            ``"fused"`` (one fused kernel, fastest, opt-in: it rounds differently, by
            ~1 ulp per step; docs/performance.md).
        lr_schedule: how both learning rates of every learner follow the training
            progress ``p`` (the fraction of the run's env frames collected before the
            current batch, as SB3's ``progress_remaining = 1 - p``): ``"constant"``
            (default, Table I), ``"linear"`` or ``"cosine"`` from the configured rate at
            ``p = 0`` to ``lr_final`` times it at ``p = 1`` (:func:`lr_factor`). Before
            every collected batch's updates each optimiser's ``param_group["lr"]`` is set
            to its initial rate times the factor. Needs the run's frame budget, given by
            the training loop through :meth:`DDPGCore.set_training_budget`. Not in the
            paper, hence off by default (measurements: docs/quality.md).
        lr_final: the learning rates at the end of a non-constant ``lr_schedule``, as a
            fraction of the initial ones (in ``[0, 1]``; ignored by ``"constant"``).
        noise_schedule: how the exploration noise follows the training progress ``p``,
            with the shapes of ``lr_schedule``: ``"constant"`` (default, Table I),
            ``"linear"`` or ``"cosine"`` from ``noise`` at ``p = 0`` to ``noise_final``
            times it at ``p = 1``. The multiplier is the TorchRL module's own annealing
            buffer (:func:`noise_scale`: the Gaussian module's ``sigma``, the OU module's
            ``eps``), set after each collected batch from the progress before the next
            one, so every step of a batch collected from frame ``F`` on draws its noise
            at ``p = F / total_frames`` (TorchRL's ``module.step(frames)`` anneals
            linearly only, and per call rather than per progress). Not in the paper (one
            noise level); decaying it is the usual DDPG practice (docs/quality.md).
        noise_final: the noise at the end of a non-constant ``noise_schedule``, as a
            fraction of ``noise`` (in ``[0, 1]``; ignored by ``"constant"``).
        critic_activation: the critic's hidden activation: ``"relu"`` (default, Table I),
            ``"elu"``, ``"silu"``, ``"tanh"`` or ``"softplus"``. A ReLU critic is
            piecewise linear in the action, so its greedy action can sit on a kink; the
            smooth ones give a smooth ``dQ/du``; no gain measured, hence ReLU
            (docs/quality.md).
        actor_average: 0 (default, the paper): evaluate and save the last iterate of
            each actor. ``K > 0``: evaluate and save an average of each learner's actor
            weights over its last ~``K`` updates instead (torch's
            ``torch.optim.swa_utils.AveragedModel`` with :func:`warm_ema_multi_avg_fn`:
            the running mean of the first ``K`` iterates, then an exponential moving
            average with weight ``1 / K``). Training, exploration and the critics are
            unchanged (the same run for the same seed, bitwise); only the policy that
            :meth:`DDPGCore.act` evaluates differs. The last iterate is still evaluated
            alongside (:meth:`DDPGCore.last_iterate`; ``J_last`` and ``gap_last`` in the
            curve) and saved (``<agent>/actor_last``). Not in the paper: Polyak-Ruppert
            averaging of the iterates, for policies that oscillate between evaluations.
        policy_groups: which regions' actions the collection policy computes at each
            step: ``"active"`` (default; only the regions that are active in at least
            one env copy of the batch; the others' action entries are zeros, which the
            env ignores: only the active region's action moves the state) or ``"all"``
            (every region's actor: the stock TorchRL policy). Same algorithm and the
            same random draws, so bitwise the same run for the same seed
            (tests/test_algorithms.py); "active" saves the inactive regions' forwards
            (docs/performance.md). In either env layout (one
            group per region: :class:`ActiveGroupPolicy`; the stacked group that the
            built-in algorithms ask for, :attr:`DDPGCore.group_map`:
            :class:`StackedGroupPolicy`).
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
    updates_per_step: float = 1.0
    warmup: int = 0
    frames_per_batch: int = 1
    normalize_inputs: bool = True
    value_scale: float = 0.0
    value_max: float = 0.0
    critic_advantage: float = 0.0
    adam_impl: str = "foreach"
    policy_groups: str = "active"
    lr_schedule: str = "constant"
    lr_final: float = 0.0
    noise_schedule: str = "constant"
    noise_final: float = 0.0
    critic_activation: str = "relu"
    exploration: str = "gaussian"
    ou_theta: float = 0.15
    n_steps: int = 1
    actor_average: int = 0

    def __post_init__(self) -> None:
        choices = {
            "agents": ("single", "per_region"),
            "transitions": ("step", "own_turn"),
            "bootstrap": ("own", "next_region"),
            "adam_impl": ADAM_IMPLS,
            "policy_groups": ("all", "active"),
            "lr_schedule": LR_SCHEDULES,
            "noise_schedule": LR_SCHEDULES,
            "critic_activation": CRITIC_ACTIVATIONS,
            "exploration": EXPLORATIONS,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("batch_size", "buffer_size", "frames_per_batch"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma!r}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau!r}")
        for name in ("lr_final", "noise_final"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        if int(self.n_steps) != self.n_steps or self.n_steps < 1:
            raise ValueError(f"n_steps must be an integer >= 1, got {self.n_steps!r}")
        if self.transitions == "own_turn" and self.n_steps != 1:
            raise ValueError(
                f"n_steps={self.n_steps!r} needs transitions='step' (own-turn transitions "
                "already span a learner's turn)"
            )
        if int(self.actor_average) != self.actor_average or self.actor_average < 0:
            raise ValueError(
                f"actor_average must be an integer >= 0 (0 = off), got {self.actor_average!r}"
            )
        if not (math.isfinite(self.ou_theta) and self.ou_theta > 0):
            raise ValueError(f"ou_theta must be a finite number > 0, got {self.ou_theta!r}")
        if self.critic_advantage < 0:
            raise ValueError(f"critic_advantage must be >= 0, got {self.critic_advantage!r}")
        if self.value_scale < 0:
            raise ValueError(f"value_scale must be >= 0 (0 = automatic), got {self.value_scale!r}")
        if self.noise < 0 or self.updates_per_step < 0 or self.warmup < 0:
            raise ValueError("noise, updates_per_step and warmup must be >= 0")
        if self.agents == "single" and self.bootstrap == "next_region":
            raise ValueError("bootstrap='next_region' needs agents='per_region'")


@dataclass
class SMADDPGConfig(DDPGConfig):
    """SMADDPG (paper Algorithm 1): :class:`DDPGConfig` with one learner per region."""

    agents: str = "per_region"
    actor_hidden: tuple[int, ...] = field(default=(32, 32, 32))
    critic_hidden: tuple[int, ...] = field(default=(32, 32))


@dataclass
class IDDPGConfig(SMADDPGConfig):
    """IDDPG: per-region learners learning from their own turns only."""

    transitions: str = "own_turn"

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

import copy
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torch.optim.swa_utils import AveragedModel
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule
from torchrl.objectives import DDPGLoss, LossModule, SoftUpdate

from switched_marl.algorithms.base import AlgorithmConfig, TrainingStopped
from switched_marl.algorithms.networks import ACTIVATIONS, Affine, make_actor, make_critic
from switched_marl.algorithms.transitions import EnvLayout, TransitionBuilder, read_steps
from switched_marl.systems import SwitchedSystem

__all__ = [
    "ADAM_IMPLS",
    "CRITIC_ACTIVATIONS",
    "DDPG",
    "EXPLORATIONS",
    "IDDPG",
    "LR_SCHEDULES",
    "SMADDPG",
    "ActiveGroupPolicy",
    "DDPGConfig",
    "DDPGCore",
    "FiniteHorizonTarget",
    "IDDPGConfig",
    "ListSoftUpdate",
    "SMADDPGConfig",
    "StackedGroupPolicy",
    "input_maps",
    "lr_factor",
    "noise_scale",
    "resolve_value_scale",
    "warm_ema_multi_avg_fn",
]

#: Values of ``DDPGConfig.adam_impl``.
ADAM_IMPLS = ("for_loop", "foreach", "fused")
#: Values of ``DDPGConfig.lr_schedule`` and ``DDPGConfig.noise_schedule``.
LR_SCHEDULES = ("constant", "linear", "cosine")
#: Values of ``DDPGConfig.critic_activation``.
CRITIC_ACTIVATIONS = tuple(ACTIVATIONS)
#: Values of ``DDPGConfig.exploration``.
EXPLORATIONS = ("gaussian", "ou")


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


def noise_scale(module: nn.Module) -> torch.Tensor:
    """The scalar multiplier buffer of a TorchRL exploration module: ``sigma`` of
    ``AdditiveGaussianModule`` (its noise is ``N(mean, std) * sigma``), ``eps`` of
    ``OrnsteinUhlenbeckProcessModule`` (its noise is ``eps`` times the OU state). These
    are the buffers TorchRL's own annealing (``module.step(frames)``) writes."""
    if isinstance(module, AdditiveGaussianModule):
        return module.sigma
    if isinstance(module, OrnsteinUhlenbeckProcessModule):
        return module.eps
    raise TypeError(f"not a TorchRL exploration module: {type(module).__name__}")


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
            than the common 0.005: with gamma = 1 a TD(0) backup carries the cost-to-go
            one step per target refresh (~1/tau updates) over the N-step horizon; with
            0.005, 3000 FO updates left Q(x0) at +4.2 against a true -14.6 (0.05: -7.54
            against -7.55).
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
            ``sigma`` is one scalar). Not used by the lockstep trainer (those runs take
            the plain path).
        n_steps: ``transitions = "step"`` only: 1 (default, the paper's one-step TD
            target) or ``n > 1``: n-step transitions (TorchRL's ``MultiStepTransform`` on
            each env copy's step stream, see
            :class:`~switched_marl.algorithms.transitions.TransitionBuilder`): the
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
            the card's zero-control cost ``J_zero``. Not in the paper. Reason: with Adam
            a critic output must travel to ``-J`` by learning-rate-sized weight steps;
            with ``value_scale = 1`` a freshly initialised critic needs thousands of
            updates just to reach the magnitude of the returns (FO: ``-17`` at t = 0).
        value_max: upper bound on the bootstrapped value ``Q'(x', mu'(x'))`` in the
            target; ``inf`` disables it. Default 0: every cost of the catalogue is
            nonnegative, so every true value is <= 0. Not in the paper. Reason: with the
            paper's own-target bootstrap, a learner's critic is evaluated at next states
            in other regions, where it is never trained; its extrapolation there feeds
            back into its own targets and drifts upward without bound (measured on FO:
            R1's critic reached Q(x0) = +83 for a true value of -7.95).
        critic_advantage: 0 (default, Table I): the critic is one MLP on ``[o, u]``.
            ``c > 0``: ``Q = V(o) + c * A(o, u)``, two MLPs of the critic widths
            (a deviation from Table I, offered as an option). Reason: the effect of one
            action on Q is O(dt) (FO: dQ/du ~ 0.02 against |Q| ~ 10), and in a single
            MLP Adam's per-parameter steps are dominated by fitting the state value.
            Measured (benchmarks/results/perf/quality.md, c = 0.05): no reliable gain on
            FO and clearly worse on MR, hence off.
        adam_impl: how torch runs the Adam steps: ``"foreach"`` (default; multi-tensor
            kernels, bitwise the same results as torch's CPU default ``"for_loop"``, one
            kernel per parameter, checked by ``tests/test_train_throughput.py``) or
            ``"fused"`` (one fused kernel, fastest, opt-in: it rounds differently, by
            ~1 ulp per step, and the closed training loop amplifies that; measured on
            FO DDPG 256x256, parameters 8e-3 apart after 337 updates). Speed:
            ``benchmarks/results/perf/train_throughput.md``.
        lr_schedule: how both learning rates of every learner follow the training
            progress ``p`` (the fraction of the run's env frames collected before the
            current batch, as SB3's ``progress_remaining = 1 - p``): ``"constant"``
            (default, Table I), ``"linear"`` or ``"cosine"`` from the configured rate at
            ``p = 0`` to ``lr_final`` times it at ``p = 1`` (:func:`lr_factor`). Before
            every collected batch's updates each optimiser's ``param_group["lr"]`` is set
            to its initial rate times the factor. Needs the run's frame budget, given by
            the runner through :meth:`DDPGCore.set_training_budget`. Not in the paper,
            hence off by default. Measured on FO-v0
            (``benchmarks/results/perf/quality_fo_screening.md``, ``lr_final = 0``): with
            the card's start box it freezes whichever local optimum a run is in near the
            end (3 seeds, no gain); with the training starts below the optimal
            feedback's jump (``x0_high = [2.1]``) it keeps DDPG's runs in the switching
            basin (10 seeds, paper regime: mean gap 8.53 -> 3.86 %), so the FO-v0 DDPG
            preset sets it.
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
            linearly only, and per call rather than per progress). Not in the paper: the
            paper keeps one noise level; decaying it is the usual DDPG practice. Measured
            on FO-v0 (DDPG, 10 seeds, paper regime, with the start box and the lr decay;
            ``benchmarks/results/perf/quality_fo_screening.md``): ``noise = 0.1``
            decaying linearly to 0 took the mean gap from 3.86 % to 1.66 %, with every
            seed switching, so the FO-v0 DDPG preset sets it.
        noise_final: the noise at the end of a non-constant ``noise_schedule``, as a
            fraction of ``noise`` (in ``[0, 1]``; ignored by ``"constant"``).
        critic_activation: the critic's hidden activation: ``"relu"`` (default, Table I),
            ``"elu"``, ``"silu"``, ``"tanh"`` or ``"softplus"``. A ReLU critic is
            piecewise linear in the action, so its greedy action can sit on a kink; the
            smooth ones give a smooth ``dQ/du``. Measured on FO-v0 (3 seeds, same file):
            SiLU (SMADDPG) and ELU (DDPG) runs converge smoothly but to policies that
            never switch or switch too early; no gain, hence ReLU.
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
            (``benchmarks/results/perf/agent_scaling.md``). In either env layout (one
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


class FiniteHorizonTarget:
    """TD(0) target with a terminal horizon, per-sample discount and a choice of bootstrap.

    ``y = r + discount * (1 - terminated) * Q'_j(x', mu'_j(x'))`` with ``j`` the learner
    itself (``bootstrap="own"``) or the region of ``x'`` (``"next_region"``). Plugged into
    ``DDPGLoss`` through its ``value_estimator`` property; it only implements what
    ``DDPGLoss`` calls (``set_keys`` and ``value_estimate``). Deliberately not an
    ``nn.Module``: assigning a module to ``loss.value_estimator`` would register it as a
    submodule and bypass the property (TorchRL's TD0 would silently be used instead), and
    it holds no parameters of its own.
    """

    def __init__(self, core: DDPGCore, index: int, bootstrap: str) -> None:
        self._core = core
        self.index, self.bootstrap = index, bootstrap

    def set_keys(self, **kwargs: Any) -> None:
        """Accepted for ``DDPGLoss``'s key forwarding; the keys here are fixed."""

    @torch.no_grad()
    def value_estimate(self, tensordict: TensorDictBase, **kwargs: Any) -> torch.Tensor:
        """The target ``y`` of each transition, shape ``(B, 1)``."""
        nxt = tensordict["next"]
        next_obs = nxt["observation"]
        losses = self._core.losses
        if self.bootstrap == "own":
            value = _target_q(losses[self.index], next_obs)
        else:
            value = torch.zeros(next_obs.shape[0], 1)
            region = nxt["region"]
            for j in region.unique().tolist():
                sel = region == j
                value[sel] = _target_q(losses[j], next_obs[sel])
        value = value.clamp(max=self._core.config.value_max)
        live = (~nxt["terminated"]).to(value.dtype)
        return nxt["reward"] + nxt["discount"] * live * value


class ListSoftUpdate(SoftUpdate):
    """TorchRL's ``SoftUpdate`` whose ``step`` is one ``torch._foreach_lerp_`` call.

    ``SoftUpdate.step`` walks its TensorDicts of source and target parameters by key on
    every call and then runs the same foreach lerp (``target += (1 - eps) (source -
    target)``). Here the two lists of tensors are collected once, at the first step (the
    parameters are updated in place by the optimisers and by ``load_state_dict``, so the
    tensors stay the same objects), so the results are bitwise those of ``SoftUpdate``
    (``tests/test_train_throughput.py``) at a fraction of the overhead. Call
    :meth:`refresh` after replacing a parameter tensor of the loss module.
    """

    _lists: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None

    def refresh(self) -> None:
        """Forget the cached tensor lists (rebuilt at the next :meth:`step`)."""
        self._lists = None

    def _collect(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        sources: list[torch.Tensor] = []
        targets: list[torch.Tensor] = []
        for key, source in self._sources.items():
            target = self._targets.get(f"target_{key}")
            leaves = source.keys(True, True) if isinstance(source, TensorDictBase) else [None]
            for leaf in leaves:
                src = source if leaf is None else source.get(leaf)
                tgt = target if leaf is None else target.get(leaf)
                if tgt.requires_grad:
                    raise RuntimeError("the target parameter is part of a graph.")
                sources.append(src.data)
                targets.append(tgt.data)
        return sources, targets

    def step(self) -> None:
        """``target <- lerp(target, source, 1 - eps)`` for every parameter pair."""
        if not self.initialized:
            raise RuntimeError("ListSoftUpdate must be initialized (init_()) before step()")
        if self._lists is None:
            self._lists = self._collect()
        sources, targets = self._lists
        torch._foreach_lerp_(targets, sources, 1 - self.eps)


class ActiveGroupPolicy(TensorDictModuleBase):
    """Collection policy that runs only the groups active in some env copy.

    ``per_group[g]`` computes group ``g``'s action (its actor, then TorchRL's
    ``AdditiveGaussianModule``) for every env copy; it runs only when ``(g, "mask")`` is
    set in at least one copy. Other groups get a zero action of the right shape: the env
    moves the state with the active group's action alone, and the transition builders read
    only the active group's action, so the algorithm is unchanged. To keep the random
    stream of the all-groups policy (and so bitwise the same runs for the same seed), an
    inactive group still draws its exploration noise, with the same ``torch.normal`` call
    on the same shapes as ``AdditiveGaussianModule``; the draw is discarded.
    ``tests/test_algorithms.py`` checks the equality against the stock policy.
    """

    def __init__(
        self, groups: list[str], per_group: list[TensorDictSequential], control_dim: int
    ) -> None:
        super().__init__()
        self.groups = list(groups)
        self.per_group = nn.ModuleList(per_group)
        self.noise = [
            next((m for m in seq.module if isinstance(m, AdditiveGaussianModule)), None)
            for seq in per_group
        ]
        self.control_dim = int(control_dim)
        self.in_keys = [(g, k) for g in self.groups for k in ("observation", "mask")]
        self.out_keys = [(g, "action") for g in self.groups]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write every group's ``(group, "action")`` into ``tensordict``."""
        for group, module, noise in zip(self.groups, self.per_group, self.noise, strict=True):
            if bool(tensordict.get((group, "mask")).any()):
                module(tensordict)
                continue
            obs = tensordict.get((group, "observation"))
            action = obs.new_zeros((*obs.shape[:-1], self.control_dim))
            if noise is not None and exploration_type() in (ExplorationType.RANDOM, None):
                torch.normal(
                    mean=noise.mean.expand(action.shape).to(action.dtype),
                    std=noise.std.expand(action.shape).to(action.dtype),
                )
            tensordict.set((group, "action"), action)
        return tensordict


class StackedGroupPolicy(TensorDictModuleBase):
    """Collection policy for the stacked layout: one group of every region's agent.

    The env's group ``group`` holds agent ``i`` = region ``i`` on an agent dimension
    (``(group, "observation")`` of shape ``(*B, N, n+1)``, ``(group, "mask")`` ``(*B, N)``;
    TorchRL's ``MarlGroupMapType.ALL_IN_ONE_GROUP``). ``actors[i]`` computes agent ``i``'s
    action (the same module for every ``i`` for a single learner). With
    ``active_only`` (``policy_groups = "active"``) only the agents active in some env copy
    run their actor, over every copy's observation, and the other agents' columns stay 0
    (the env moves the state with the active agent's action alone); otherwise every
    agent's actor runs (the stock TorchRL policy). The cost per step is then that of the
    active agents, whatever the number of regions. ``noise`` (TorchRL's
    ``AdditiveGaussianModule`` or ``OrnsteinUhlenbeckProcessModule`` on the group's
    action) then perturbs the whole ``(*B, N, m)`` action in one draw, as it does for the
    stock policy, so both settings give the same random stream and the same run.
    """

    def __init__(
        self,
        group: str,
        actors: list[nn.Module],
        control_dim: int,
        noise: TensorDictModuleBase | None,
        active_only: bool = True,
    ) -> None:
        super().__init__()
        self.group = group
        self.actors = nn.ModuleList(actors)
        self.single = all(a is actors[0] for a in actors)
        self.noise = noise
        self.control_dim = int(control_dim)
        self.active_only = bool(active_only)
        self.in_keys = [(group, "observation"), (group, "mask")]
        self.out_keys = [(group, "action")]
        #: entries the noise module carries from step to step (the OU process's state)
        self.state_keys: list[Any] = []
        if noise is not None:
            self.state_keys = [k for k in noise.out_keys if k not in self.out_keys]
            self.out_keys += self.state_keys
            if isinstance(noise, OrnsteinUhlenbeckProcessModule):
                self.in_keys.append(noise.is_init_key)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``(group, "action")`` (and the noise module's state entries)."""
        obs = tensordict.get((self.group, "observation"))
        n_agents = obs.shape[-2]
        flat = obs.reshape(-1, n_agents, obs.shape[-1])
        if self.active_only:
            mask = tensordict.get((self.group, "mask")).reshape(-1, n_agents)
            agents = mask.any(0).nonzero().flatten().tolist()
        else:
            agents = list(range(n_agents))
        outs: dict[int, torch.Tensor] = {}
        for i in agents:
            if self.single and outs:  # one actor, and every agent sees the same observation
                outs[i] = next(iter(outs.values()))
            else:
                outs[i] = self.actors[i](flat[:, i])
        dtype = next(iter(outs.values())).dtype if outs else obs.dtype  # the actors' dtype
        action = flat.new_zeros(flat.shape[0], n_agents, self.control_dim, dtype=dtype)
        for i, out in outs.items():
            action[:, i] = out
        tensordict.set((self.group, "action"), action.reshape(*obs.shape[:-1], self.control_dim))
        if self.noise is not None:
            self.noise(tensordict)
        return tensordict


def _target_q(loss: DDPGLoss, observation: torch.Tensor) -> torch.Tensor:
    # DDPGLoss caches this TensorDict of target parameters (same tensors, updated in place
    # by SoftUpdate); building it anew for every minibatch cost a tenth of an update.
    params = getattr(loss, "_cached_target_params", None)
    if params is None:  # pragma: no cover - a DDPGLoss without the cache
        params = TensorDict(
            {
                "module": {
                    "0": loss.target_actor_network_params,
                    "1": loss.target_value_network_params,
                }
            },
            batch_size=[],
        )
    td = TensorDict({"observation": observation}, batch_size=[observation.shape[0]])
    with params.to_module(loss.actor_critic):
        loss.actor_critic(td)
    return td["state_action_value"]


def input_maps(system: SwitchedSystem) -> tuple[Affine, Affine]:
    """The fixed observation and action maps of ``normalize_inputs`` (see DDPGConfig).

    ``x``: centre and half-width of the card's training-start box (the domain box when the
    card has none); ``t``: ``(t - tf/2) / (tf/2)``; the action: the control box to
    ``[-1, 1]``.
    """
    if system.x0_distribution is not None:
        lo, hi = (torch.as_tensor(v, dtype=torch.float64) for v in system.x0_distribution)
    else:
        lo = torch.as_tensor(system.domain_low, dtype=torch.float64)
        hi = torch.as_tensor(system.domain_high, dtype=torch.float64)
    half = ((hi - lo) / 2).clamp_min(1e-3)
    obs_loc = [*((hi + lo) / 2).tolist(), system.tf / 2]
    obs_scale = [*half.tolist(), system.tf / 2]
    u_lo = torch.as_tensor(system.u_low, dtype=torch.float64)
    u_hi = torch.as_tensor(system.u_high, dtype=torch.float64)
    return (
        Affine(obs_loc, obs_scale),
        Affine(((u_hi + u_lo) / 2).tolist(), ((u_hi - u_lo) / 2).clamp_min(1e-6).tolist()),
    )


def resolve_value_scale(system: SwitchedSystem, value_scale: float) -> float:
    """``value_scale``, or for ``0`` the card's zero-control cost (at least 1e-3)."""
    if value_scale > 0:
        return float(value_scale)
    j_zero = system.zero_control_cost()
    return float(j_zero) if math.isfinite(j_zero) and j_zero > 1e-3 else 1.0


class DDPGCore:
    """The one DDPG implementation behind DDPG, SMADDPG and IDDPG (module docstring).

    Args:
        system: the switched system (agents = its regions for ``per_region``).
        config: a :class:`DDPGConfig`.
        seed: recorded only; the runner seeds torch's generator before construction.

    Subclasses may override :meth:`make_loss` (and :attr:`loss_terms`) to swap the
    objective while keeping buffers, transitions, update regime and exploration, as the
    TD3 plug-in in ``examples/td3_plugin`` does.
    """

    config_class: ClassVar[type[AlgorithmConfig]] = DDPGConfig
    #: Loss entries summed into the optimised objective.
    loss_terms: ClassVar[tuple[str, ...]] = ("loss_actor", "loss_value")

    def __init__(self, system: SwitchedSystem, config: DDPGConfig, *, seed: int = 0) -> None:
        if not isinstance(config, DDPGConfig):
            raise TypeError(f"expected a DDPGConfig, got {type(config).__name__}")
        self.system, self.config, self.seed = system, config, seed
        self.groups = list(system.region_names)
        per_region = config.agents == "per_region"
        self.agent_names = self.groups if per_region else ["all"]
        self.obs_dim = system.state_dim + 1
        low, high = system.u_low.tolist(), system.u_high.tolist()
        obs_norm, act_norm = input_maps(system) if config.normalize_inputs else (None, None)
        self.value_scale = resolve_value_scale(system, config.value_scale)
        self.actors = nn.ModuleList(
            make_actor(self.obs_dim, low, high, config.actor_hidden, copy.deepcopy(obs_norm))
            for _ in self.agent_names
        )
        #: per learner, torch's ``AveragedModel`` of its actor network (``actor_average``;
        #: empty when off): the policy :meth:`act` evaluates
        self.averages: list[AveragedModel] = []
        horizon = int(getattr(config, "actor_average", 0))
        if horizon:
            self.averages = [
                AveragedModel(
                    actor.module, multi_avg_fn=warm_ema_multi_avg_fn(horizon), use_buffers=False
                )
                for actor in self.actors
            ]
        self.losses: list[LossModule] = []
        self.optimizers: list[tuple[torch.optim.Optimizer, ...]] = []
        self.updaters: list[SoftUpdate] = []
        self.buffers: list[TensorDictReplayBuffer] = []
        for i, actor in enumerate(self.actors):
            critic = make_critic(
                self.obs_dim,
                system.control_dim,
                config.critic_hidden,
                copy.deepcopy(obs_norm),
                copy.deepcopy(act_norm),
                self.value_scale,
                config.critic_advantage,
                activation=getattr(config, "critic_activation", "relu"),
            )
            loss = self.make_loss(actor, critic, i)
            self.losses.append(loss)
            self.optimizers.append(self.make_optimizers(loss))
            self.updaters.append(ListSoftUpdate(loss, tau=config.tau))
            self.buffers.append(
                TensorDictReplayBuffer(
                    storage=LazyTensorStorage(config.buffer_size), batch_size=config.batch_size
                )
            )
        self.builder = TransitionBuilder(
            len(self.agent_names),
            config.transitions,
            config.gamma,
            n_steps=getattr(config, "n_steps", 1),
        )
        n = len(self.agent_names)
        self._counts = {k: [0] * n for k in ("turns", "transitions", "updates", "skipped_updates")}
        self._carry = [0.0] * n
        #: Env frames collected so far and the run's total (see ``set_training_budget``).
        self.frames_seen = 0
        self.total_frames: int | None = None
        #: the env layout :meth:`exploration_policy` was built for (None before)
        self.layout: EnvLayout | None = None
        #: the exploration modules of the latest :meth:`exploration_policy` (for
        #: :meth:`apply_noise_schedule`)
        self.noise_modules: list[TensorDictModuleBase] = []

    # ---- the objective (override in variants) -------------------------------------
    def make_loss(self, actor: TensorDictModule, critic: TensorDictModule, index: int) -> Any:
        """``DDPGLoss`` with target actor and critic and the finite-horizon target."""
        loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True, loss_function="l2")
        loss.value_estimator = FiniteHorizonTarget(self, index, self.config.bootstrap)
        if not isinstance(loss.value_estimator, FiniteHorizonTarget):
            raise RuntimeError("DDPGLoss did not accept the finite-horizon target")
        return loss

    def make_optimizers(self, loss: Any) -> tuple[torch.optim.Optimizer, ...]:
        """Adam for the actor and for the critic, with the configured learning rates.

        ``config.adam_impl`` picks torch's implementation (``foreach`` / ``fused`` flags).
        """
        impl = getattr(self.config, "adam_impl", "foreach")
        flags = {"foreach": impl == "foreach", "fused": True if impl == "fused" else None}
        return (
            torch.optim.Adam(
                loss.actor_network_params.values(True, True), lr=self.config.actor_lr, **flags
            ),
            torch.optim.Adam(
                loss.value_network_params.values(True, True), lr=self.config.critic_lr, **flags
            ),
        )

    # ---- the protocol ---------------------------------------------------------------
    #: The env layout this algorithm asks the runner for (``make_env(group_map=...)``):
    #: TorchRL's ``ALL_IN_ONE_GROUP`` (one group, an agent dimension), whose per-step cost
    #: does not grow with the number of regions. :meth:`exploration_policy` and the
    #: transition reading accept either layout.
    group_map: ClassVar[str] = "all_in_one_group"

    def env_transforms(self) -> list[Any]:
        """TorchRL transforms the runner appends to the training env.

        ``[InitTracker()]`` for ``exploration = "ou"`` (the OU process restarts from 0
        where ``"is_init"`` is set); none otherwise. An optional protocol extension.
        """
        if getattr(self.config, "exploration", "gaussian") == "ou":
            from torchrl.envs import InitTracker

            return [InitTracker()]
        return []

    def _noise_module(self, spec: Any, action_key: Any) -> TensorDictModuleBase | None:
        """The configured TorchRL exploration module on ``action_key`` (or None)."""
        if self.config.noise <= 0:
            return None
        span = self.system.u_high - self.system.u_low
        module: TensorDictModuleBase
        if getattr(self.config, "exploration", "gaussian") == "ou":
            if not bool((span == span[0]).all()):
                raise ValueError(
                    f"{self.system.id}: exploration='ou' needs equal control ranges "
                    f"(TorchRL's OU sigma is one scalar), got {span.tolist()}"
                )
            module = OrnsteinUhlenbeckProcessModule(
                spec=spec,
                eps_init=1.0,
                eps_end=1.0,
                annealing_num_steps=1,
                theta=float(self.config.ou_theta),
                sigma=float(self.config.noise * span[0]),
                dt=float(self.system.dt),
                action_key=action_key,
                is_init_key="is_init",
            )
        else:
            module = AdditiveGaussianModule(
                spec=spec,
                sigma_init=1.0,
                sigma_end=1.0,
                annealing_num_steps=1,
                std=torch.as_tensor(self.config.noise * span, dtype=torch.float32).tolist(),
                action_key=action_key,
            )
        self.noise_modules.append(module)
        return module

    def exploration_policy(self, env: Any) -> TensorDictModuleBase:
        """Each region's action from its learner's actor, plus exploration noise.

        For the stacked layout (one group): a :class:`StackedGroupPolicy`. For one group
        per region: per group, its learner's actor and Gaussian noise
        (:class:`ActiveGroupPolicy`, or the stock sequence for ``policy_groups="all"``).
        """
        spec = env.full_action_spec
        layout = self.layout = EnvLayout.of(env, self.groups)
        active_only = getattr(self.config, "policy_groups", "active") == "active"
        self.noise_modules = []
        policy = self._build_policy(spec, layout, active_only)
        if self.total_frames is not None:
            self.apply_noise_schedule()
        return policy

    def _build_policy(
        self, spec: Any, layout: EnvLayout, active_only: bool
    ) -> TensorDictModuleBase:
        """:meth:`exploration_policy` for ``layout``."""
        if layout.is_stacked:
            group = layout.groups[0]
            actors = [
                self.actors[i if len(self.actors) > 1 else 0].module
                for i in range(len(self.groups))
            ]
            noise = self._noise_module(spec[group, "action"], (group, "action"))
            return StackedGroupPolicy(
                group, actors, self.system.control_dim, noise, active_only=active_only
            )
        if getattr(self.config, "exploration", "gaussian") != "gaussian":
            raise ValueError(
                f"exploration={self.config.exploration!r} needs the stacked env layout "
                "(group_map='all_in_one_group'): TorchRL's OU module keeps one state "
                "per tensordict, not one per group"
            )
        per_group: list[TensorDictSequential] = []
        for gi, group in enumerate(self.groups):
            actor = self.actors[gi if len(self.actors) > 1 else 0]
            modules: list[TensorDictModuleBase] = [
                TensorDictModule(
                    actor.module, in_keys=[(group, "observation")], out_keys=[(group, "action")]
                )
            ]
            noise = self._noise_module(spec[group, "action"], (group, "action"))
            if noise is not None:
                modules.append(noise)
            per_group.append(TensorDictSequential(*modules))
        if active_only:
            return ActiveGroupPolicy(self.groups, per_group, self.system.control_dim)
        return TensorDictSequential(*[m for seq in per_group for m in seq.module])

    def policy_networks(self, last_iterate: bool = False) -> list[nn.Module]:
        """The actor network of each learner that evaluation runs: the averaged one with
        ``actor_average`` (unless ``last_iterate``), else the trained actor itself."""
        if self.averages and not last_iterate:
            return [avg.module for avg in self.averages]
        return [actor.module for actor in self.actors]

    @torch.no_grad()
    def act(self, observation: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
        """Deterministic control of the actor owning each state's region (the averaged
        actor with ``actor_average``, see :meth:`policy_networks`)."""
        return _act(self.policy_networks(), observation, region, self.system.control_dim)

    def last_iterate(self) -> _LastIterate | None:
        """With ``actor_average``: the last-iterate policy, an object with :meth:`act`,
        which the evaluation protocol also evaluates (``J_last`` in the curve); else None.
        An optional protocol extension."""
        return _LastIterate(self) if self.averages else None

    def set_training_budget(self, total_frames: int) -> None:
        """The run's total env frames (all env copies), for a progress-driven ``lr_schedule``.

        The runner calls this once, before the first batch (an optional extension of the
        protocol: a driver that does not call it can only train ``lr_schedule="constant"``).
        """
        if int(total_frames) < 1:
            raise ValueError(f"total_frames must be >= 1, got {total_frames!r}")
        self.total_frames = int(total_frames)

    def progress(self) -> float:
        """Training progress ``frames_seen / total_frames`` (0 without a budget)."""
        if not self.total_frames:
            return 0.0
        return min(self.frames_seen / self.total_frames, 1.0)

    def scheduled_factor(self, name: str) -> float | None:
        """The multiplier of the schedule ``name`` (``"lr"`` or ``"noise"``: the config's
        ``<name>_schedule`` and ``<name>_final``) at :meth:`progress`; None for
        ``"constant"``."""
        schedule = getattr(self.config, f"{name}_schedule", "constant")
        if schedule == "constant":
            return None
        if self.total_frames is None:
            raise RuntimeError(
                f"{name}_schedule={schedule!r} needs the run's frame budget: call "
                "set_training_budget(total_frames) before the first batch"
            )
        return lr_factor(schedule, self.progress(), getattr(self.config, f"{name}_final"))

    def apply_lr_schedule(self) -> float:
        """Set every optimiser's learning rates from ``lr_schedule`` at :meth:`progress`.

        Each ``param_group["lr"] = param_group["initial_lr"] * lr_factor(...)``; the
        initial rate is recorded at the first call (as torch's lr schedulers do). Does
        nothing for ``"constant"`` (bitwise the unscheduled run). Returns the factor.
        """
        factor = self.scheduled_factor("lr")
        if factor is None:
            return 1.0
        for opts in self.optimizers:
            for opt in opts:
                for group in opt.param_groups:
                    group.setdefault("initial_lr", group["lr"])
                    group["lr"] = group["initial_lr"] * factor
        return factor

    def apply_noise_schedule(self) -> float:
        """Set the exploration modules' multiplier from ``noise_schedule`` at
        :meth:`progress` (:func:`noise_scale`); the noise of the steps collected next.

        Does nothing for ``"constant"`` (bitwise the unscheduled run). Returns the factor.
        """
        factor = self.scheduled_factor("noise")
        if factor is None:
            return 1.0
        for module in self.noise_modules:
            noise_scale(module).fill_(factor)
        return factor

    def observe(self, batch: TensorDictBase) -> dict[str, float]:
        """Store the batch's transitions, then run the configured updates.

        The learning rates are first set from ``lr_schedule`` at the progress before this
        batch (:meth:`apply_lr_schedule`), then ``frames_seen`` counts the batch and the
        noise of the next batch is set from ``noise_schedule`` (:meth:`apply_noise_schedule`).
        """
        self.apply_lr_schedule()
        self.frames_seen += batch.numel()
        self.apply_noise_schedule()
        turns = self.store(batch)
        sums: dict[str, float] = {}
        n_updates = 0
        for i, n_turns in enumerate(turns):
            count = self.planned_updates(i, n_turns, len(self.buffers[i]))
            for _ in range(count):
                for key, value in self.update(i).items():
                    sums[key] = sums.get(key, 0.0) + value
            n_updates += count
        return {k: v / n_updates for k, v in sums.items()}

    def store(self, batch: TensorDictBase) -> list[int]:
        """Store the batch's transitions in the learners' buffers; turns per learner."""
        steps = read_steps(batch, self.batch_layout(batch))
        owners = self.builder.agent_of(steps.active).reshape(-1)
        turns = torch.bincount(owners, minlength=len(self.agent_names)).tolist()
        for i, td in enumerate(self.builder(steps)):
            self.record_stored(i, turns[i], 0 if td is None else td.shape[0])
            if td is not None:
                self.buffers[i].extend(td)
        return turns

    def batch_layout(self, batch: TensorDictBase) -> EnvLayout:
        """The env layout of a collected batch: the one :meth:`exploration_policy` saw,
        else one group per region if the batch has the first region's group, else the
        batch's one group with a ``"mask"`` entry (the stacked layout)."""
        layout = getattr(self, "layout", None)
        if layout is not None:
            return layout
        keys = set(batch.keys())
        if self.groups[0] in keys:
            return EnvLayout.per_agent(self.groups)
        stacked = [k for k in keys if isinstance(k, str) and (k, "mask") in batch.keys(True)]
        if len(stacked) != 1:
            raise ValueError(
                f"batch has neither the group {self.groups[0]!r} nor one stacked group "
                f"with a 'mask' entry: {sorted(map(str, keys))}"
            )
        return EnvLayout.stacked(stacked[0], len(self.groups))

    def record_stored(self, i: int, turns: int, transitions: int) -> None:
        """Count ``turns`` turns of learner ``i`` and ``transitions`` stored transitions."""
        self._counts["turns"][i] += turns
        self._counts["transitions"][i] += transitions

    def planned_updates(self, i: int, turns: int, stored: int) -> int:
        """How many updates learner ``i`` runs now, after ``turns`` new turns.

        ``updates_per_step`` per turn, fractions carried over; with fewer than
        ``max(batch_size, warmup)`` transitions ``stored`` the updates are skipped
        (counted in ``skipped_updates``) and 0 is returned. Shared by :meth:`observe` and
        the lockstep trainer (``switched_marl.algorithms.lockstep``).
        """
        wanted = turns * self.config.updates_per_step + self._carry[i]
        count = math.floor(wanted)
        self._carry[i] = wanted - count
        if count == 0:
            return 0
        if stored < max(self.config.batch_size, self.config.warmup):
            self._counts["skipped_updates"][i] += count
            return 0
        return count

    def update(self, i: int) -> dict[str, float]:
        """One gradient step of learner ``i`` on a minibatch from its buffer."""
        sample = self.buffers[i].sample()
        out = self.losses[i](sample)
        total = sum(out[k] for k in self.loss_terms)
        self.check_finite(total, self.agent_names[i])
        for opt in self.optimizers[i]:
            opt.zero_grad(set_to_none=True)
        total.backward()
        for opt in self.optimizers[i]:
            opt.step()
        self.updaters[i].step()
        self.record_update(i)
        return {k: float(out[k].detach()) for k in self.loss_terms}

    def record_update(self, i: int) -> None:
        """Count one update of learner ``i`` and move its averaged actor
        (``actor_average``) toward the updated actor. Called after every update, by
        :meth:`update`, by variants overriding it and by the lockstep trainer."""
        self._counts["updates"][i] += 1
        if self.averages:
            self.averages[i].update_parameters(self.actors[i].module)

    @staticmethod
    def check_finite(total: torch.Tensor, agent: str) -> None:
        """Raise :class:`TrainingStopped` (``"nan_loss"``) for a non-finite loss."""
        if not bool(torch.isfinite(total)):
            raise TrainingStopped("nan_loss", f"agent {agent}: non-finite loss {float(total)}")

    def agent_stats(self) -> dict[str, dict[str, int]]:
        """Per learner: ``turns``, ``transitions``, ``updates``, ``skipped_updates``."""
        return {
            name: {k: v[i] for k, v in self._counts.items()}
            for i, name in enumerate(self.agent_names)
        }

    def state_dicts(self) -> dict[str, dict[str, torch.Tensor]]:
        """Per learner: ``actor`` and ``loss`` (critic and targets) state dicts."""
        out: dict[str, dict[str, torch.Tensor]] = {}
        for i, (name, actor, loss) in enumerate(
            zip(self.agent_names, self.actors, self.losses, strict=True)
        ):
            own = {k: v.detach().clone() for k, v in actor.state_dict().items()}
            if self.averages:  # the evaluated policy, in the actor's own key layout
                avg = self.averages[i].module.state_dict()
                out[f"{name}/actor"] = {f"module.{k}": v.detach().clone() for k, v in avg.items()}
                out[f"{name}/actor_last"] = own
            else:
                out[f"{name}/actor"] = own
            out[f"{name}/loss"] = {k: v.detach().clone() for k, v in loss.state_dict().items()}
        return out


def _act(
    networks: list[nn.Module], observation: torch.Tensor, region: torch.Tensor, control_dim: int
) -> torch.Tensor:
    """Each state's control from the network of its region (one network: all states)."""
    if len(networks) == 1:
        return networks[0](observation)
    out = torch.zeros(observation.shape[0], control_dim)
    for j in region.unique().tolist():
        sel = region == j
        out[sel] = networks[j](observation[sel])
    return out


class _LastIterate:
    """The last-iterate policy of a core that evaluates averaged actors."""

    def __init__(self, core: DDPGCore) -> None:
        self._core = core

    @torch.no_grad()
    def act(self, observation: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
        """As :meth:`DDPGCore.act`, with the trained (not averaged) actors."""
        core = self._core
        networks = core.policy_networks(last_iterate=True)
        return _act(networks, observation, region, core.system.control_dim)


def warm_ema_multi_avg_fn(horizon: int) -> Any:
    """A ``multi_avg_fn`` for torch's ``AveragedModel``: after ``n`` averaged iterates,
    the next moves the average by ``max(1 / (n + 1), 1 / horizon)`` toward it (one
    ``torch._foreach_lerp_``): the running mean of the first ``horizon`` iterates, then an
    exponential moving average over about ``horizon`` of them (without the plain EMA's
    pull toward the initial weights)."""
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")

    def avg_fn(averaged: list[torch.Tensor], current: list[torch.Tensor], n: Any) -> None:
        weight = max(1.0 / (float(n) + 1.0), 1.0 / float(horizon))
        torch._foreach_lerp_(averaged, current, weight)

    return avg_fn


class DDPG(DDPGCore):
    """The paper's vanilla DDPG: one learner over the whole state space."""

    config_class = DDPGConfig


class SMADDPG(DDPGCore):
    """The paper's SMADDPG (Algorithm 1): one DDPG learner per region."""

    config_class = SMADDPGConfig


class IDDPG(DDPGCore):
    """Independent per-region DDPG learners with AEC (own-turn) transitions."""

    config_class = IDDPGConfig

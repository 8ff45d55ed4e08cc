"""The one DDPG core (:class:`DDPGCore`) and its three configurations, DDPG, SMADDPG and
IDDPG (see the package docstring)."""

from __future__ import annotations

import copy
import math
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torch.optim.swa_utils import AveragedModel
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule
from torchrl.objectives import DDPGLoss, LossModule, SoftUpdate

from switched_marl.algorithms.base import AlgorithmConfig, TrainingStopped
from switched_marl.algorithms.ddpg.config import (
    DDPGConfig,
    IDDPGConfig,
    SMADDPGConfig,
    adam_flags,
    lr_factor,
)
from switched_marl.algorithms.ddpg.networks import Affine, make_actor, make_critic
from switched_marl.algorithms.ddpg.policies import (
    ActiveGroupPolicy,
    StackedGroupPolicy,
    noise_scale,
)
from switched_marl.algorithms.ddpg.targets import FiniteHorizonTarget, ListSoftUpdate
from switched_marl.algorithms.ddpg.transitions import EnvLayout, TransitionBuilder, read_steps
from switched_marl.systems import SwitchedSystem

__all__ = [
    "DDPG",
    "IDDPG",
    "LOCKSTEP_HOOKS",
    "SMADDPG",
    "DDPGCore",
    "input_maps",
    "resolve_value_scale",
    "warm_ema_multi_avg_fn",
]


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


#: The hooks the lockstep engine replaces by batched equivalents (``switched_marl.training``).
LOCKSTEP_HOOKS = (
    "store",
    "make_loss",
    "make_optimizers",
    "exploration_policy",
    "observe",
    "update",
    "planned_updates",
    "record_update",
    "act",
)


class DDPGCore:
    """The one DDPG implementation behind DDPG, SMADDPG and IDDPG (module docstring).

    Args:
        system: the switched system (agents = its regions for ``per_region``).
        config: a :class:`DDPGConfig`.
        seed: recorded only; the runner seeds torch's generator before construction.

    Subclasses may override :meth:`make_loss` (and :attr:`loss_terms`) to swap the
    objective while keeping buffers, transitions, update regime and exploration (they
    then train on the plain engine only).
    """

    config_class: ClassVar[type[AlgorithmConfig]] = DDPGConfig
    #: Loss entries summed into the optimised objective.
    loss_terms: ClassVar[tuple[str, ...]] = ("loss_actor", "loss_value")
    #: Capability: the lockstep engine reproduces this class's training. A subclass that
    #: overrides one of :data:`LOCKSTEP_HOOKS` and does not set ``lockstep`` itself gets
    #: False (the engine would skip its override); :attr:`lockstep_reason` says why.
    lockstep: ClassVar[bool] = True
    lockstep_reason: ClassVar[str | None] = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "lockstep" in cls.__dict__:
            return
        hooks = [name for name in LOCKSTEP_HOOKS if name in cls.__dict__]
        if hooks:
            cls.lockstep = False
            cls.lockstep_reason = f"{cls.__name__} overrides DDPGCore.{hooks[0]}"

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
        horizon = int(config.actor_average)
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
                activation=config.critic_activation,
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
            n_steps=config.n_steps,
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
        flags = adam_flags(self.config.adam_impl)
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
        if self.config.exploration == "ou":
            from torchrl.envs import InitTracker

            return [InitTracker()]
        return []

    def _noise_module(self, spec: Any, action_key: Any) -> TensorDictModuleBase | None:
        """The configured TorchRL exploration module on ``action_key`` (or None)."""
        if self.config.noise <= 0:
            return None
        span = self.system.u_high - self.system.u_low
        module: TensorDictModuleBase
        if self.config.exploration == "ou":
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
        active_only = self.config.policy_groups == "active"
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
        if self.config.exploration != "gaussian":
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
        schedule = getattr(self.config, f"{name}_schedule")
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
        the lockstep engine (``switched_marl.training.lockstep``).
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

"""The row-native PPO core (:class:`RowPPO`): R stacked rows, each a whole training run (its
actors' and critic's parameters, Adam state, random generator and per-row
hyperparameters); a single run is R = 1.

Each row has ``A`` actors (1 for ``agents = "single"``, one per region otherwise) and one
value critic ``V(x, t)``, so the core holds ``R * A`` actors and ``R`` critics on leading
axes (the stacked MLPs and ``RowAdam`` of ``offpolicy.stacked``). One update, after each
rollout of ``frames_per_batch`` steps of every env copy:

- values of every step and of its next state, then GAE (TorchRL's
  ``generalized_advantage_estimate``) with ``terminated`` at the horizon, so nothing is
  bootstrapped past tf; a rollout that ends mid-episode bootstraps its last step;
- ``epochs`` passes over the rollout in minibatches of ``batch_size`` drawn without
  replacement from each row's generator; per minibatch TorchRL's ``ClipPPOLoss``
  (clipped surrogate, ``l2`` value loss, no entropy bonus) for every row at once, then an
  Adam step of each actor that had samples in the minibatch and of each row's critic.

The policy: a Gaussian over the control box mapped to ``[-1, 1]``, its mean the actor's
linear output and its log standard deviation a learned, state-independent parameter; the
env receives the sample clipped to the box (SB3's and CleanRL's PPO), the log-probability
is the unclipped sample's (stored in the batch under ``policy.SAMPLE_KEY``), so it stays
exact at the box, where bang-bang optima live. The deterministic policy is the mean,
clipped to the box. With per-region actors a step's sample is the active region's: only
that actor acts and only its own samples train it; the critic is shared by the regions of
a row (docs/algorithms.md says why).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

from switched_marl.algorithms.base import AlgorithmConfig, EnvLayout, TrainingStopped, check_rows
from switched_marl.algorithms.offpolicy.config import schedule_factor
from switched_marl.algorithms.offpolicy.rows import RowRuns, RowView, linear_state
from switched_marl.algorithms.offpolicy.stacked import (
    RowAdam,
    init_mlp,
    input_maps,
    mlp_forward,
    row_randn,
)
from switched_marl.algorithms.offpolicy.transitions import read_steps
from switched_marl.algorithms.onpolicy.config import ROW_FIELDS, PPOConfig
from switched_marl.algorithms.onpolicy.losses import clip_ppo_losses, gae_rows, normal_log_prob
from switched_marl.algorithms.onpolicy.policy import SAMPLE_KEY, PPOPolicy

__all__ = ["RowPPO"]


class RowPPO(RowRuns):
    """PPO over R stacked rows (module docstring).

    ``RowPPO(system, config, seed=s)`` is one run (R = 1) implementing the
    :class:`~switched_marl.algorithms.base.Algorithm` protocol; :meth:`from_rows` builds
    R rows, which the training loop's row engine drives.
    """

    config_class: ClassVar[type[AlgorithmConfig]] = PPOConfig
    #: the env layout asked of the runner: one group with an agent axis (regions)
    group_map: ClassVar[str] = "all_in_one_group"
    #: config fields in which the rows of one group may differ
    row_fields: ClassVar[tuple[str, ...]] = ROW_FIELDS

    def __init__(self, system: Any, config: PPOConfig, *, seed: int = 0) -> None:
        self._build(system, [config], [int(seed)])

    def _build(self, system: Any, configs: list[Any], seeds: list[int]) -> None:
        check_rows(system, configs, seeds, PPOConfig, self.row_fields)
        self.system, self.configs, self.seeds = system, configs, seeds
        self.config = config = configs[0]
        self.groups = list(system.region_names)
        self.agent_names = self.groups if config.agents == "per_region" else ["all"]
        self.R, self.A = len(seeds), len(self.agent_names)
        self.obs_dim, self.m = system.state_dim + 1, system.control_dim
        self.generators = [torch.Generator().manual_seed(s) for s in seeds]
        self._build_maps(system, configs)
        gens = self.generators
        self.actor = init_mlp([self.obs_dim, *config.actor_hidden, self.m], gens, self.A)
        self.log_std = torch.tensor(
            [[c.init_log_std] * self.m for c in configs], dtype=self.actor[0].dtype
        ).repeat_interleave(self.A, 0)
        self.critic = init_mlp([self.obs_dim, *config.critic_hidden, 1], gens, 1)
        self.actor_adam = RowAdam([*self.actor, self.log_std])
        self.critic_adam = RowAdam(self.critic)
        # per actor: turns, transitions (samples it trained on), updates (its minibatch
        # steps; the row's critic steps once per minibatch)
        self.counts = {
            k: torch.zeros(self.R * self.A, dtype=torch.int64)
            for k in ("turns", "transitions", "updates")
        }
        self.critic_updates = torch.zeros(self.R, dtype=torch.int64)
        self.live = [True] * self.R
        #: rows that met a non-finite loss since the last :meth:`take_failures`
        self.failures: dict[int, str] = {}
        self.frames_seen = 0
        self.total_frames: int | None = None
        self.layout: EnvLayout | None = None
        self.lr_factor = torch.ones(self.R, dtype=torch.float64)
        #: the samples behind the controls of the last :meth:`collect`
        self.last_sample = torch.zeros(0, self.m)

    def _build_maps(self, system: Any, configs: list[Any]) -> None:
        dtype = torch.get_default_dtype()
        obs_loc, obs_scale, _, _ = input_maps(system)
        if not configs[0].normalize_inputs:
            obs_loc, obs_scale = torch.zeros_like(obs_loc), torch.ones_like(obs_scale)
        self.obs_loc, self.obs_scale = obs_loc, obs_scale
        self.u_low = torch.as_tensor(system.u_low, dtype=dtype)
        self.u_high = torch.as_tensor(system.u_high, dtype=dtype)
        self.u_center = (self.u_high + self.u_low) / 2
        self.u_half = ((self.u_high - self.u_low) / 2).clamp_min(1e-6)
        j_zero = None
        scales = []
        for c in configs:
            if c.value_scale > 0:
                scales.append(float(c.value_scale))
                continue
            if j_zero is None:
                j_zero = system.zero_control_cost()
            scales.append(float(j_zero) if math.isfinite(j_zero) and j_zero > 1e-3 else 1.0)
        #: per row, the critic's output scale, shape (R, 1, 1)
        self.value_scale = torch.tensor(scales, dtype=dtype).view(-1, 1, 1)
        self.clip_epsilon = torch.tensor([c.clip_epsilon for c in configs], dtype=dtype)
        self.gammas = torch.tensor([c.gamma for c in configs], dtype=torch.float64)
        self.lambdas = torch.tensor([c.gae_lambda for c in configs], dtype=torch.float64)
        self.actor_lr0 = torch.tensor([c.actor_lr for c in configs], dtype=torch.float64)
        self.critic_lr0 = torch.tensor([c.critic_lr for c in configs], dtype=torch.float64)

    # ---- networks ---------------------------------------------------------------------
    def actor_mean(self, params: list[torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
        """The Gaussian's mean ``(k, B, m)`` (normalised action space) of each actor of
        ``params`` for ``obs`` ``(k, B, n+1)``."""
        x = (obs - self.obs_loc) / self.obs_scale
        return mlp_forward(params, x, self.config.activation)

    def value(self, params: list[torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
        """``V (R, B, 1)``: each row's critic on its normalised ``obs`` ``(R, B, n+1)``,
        linear output times the row's value scale."""
        x = (obs - self.obs_loc) / self.obs_scale
        return self.value_scale * mlp_forward(params, x, self.config.activation)

    def to_control(self, sample: torch.Tensor) -> torch.Tensor:
        """A normalised action (any real number) as a control in the box."""
        u = self.u_center + self.u_half * sample
        return torch.maximum(torch.minimum(u, self.u_high), self.u_low)

    def active_policy(
        self, actor: list[torch.Tensor], log_std: torch.Tensor, obs: torch.Tensor, active: Any
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log std ``(R, B, m)`` of each sample's acting actor: ``obs`` is
        ``(R, B, n+1)``, ``active`` ``(R, B)`` the acting region (ignored for one actor)."""
        if self.A == 1:
            return self.actor_mean(actor, obs), log_std.unsqueeze(1).expand(-1, obs.shape[1], -1)
        every = self.actor_mean(actor, obs.repeat_interleave(self.A, 0))
        every = every.reshape(self.R, self.A, obs.shape[1], self.m)
        pick = active.reshape(self.R, 1, -1, 1).expand(-1, 1, -1, self.m)
        mean = every.gather(1, pick)[:, 0]
        stds = log_std.reshape(self.R, self.A, self.m)
        return mean, stds.gather(1, active.unsqueeze(-1).expand(-1, -1, self.m))

    # ---- the protocol (row 0 for a single run) ----------------------------------------
    def exploration_policy(self, env: Any) -> TensorDictModuleBase:
        """The collection policy over every row's env copies (:class:`PPOPolicy`)."""
        self.layout = EnvLayout.of(env, self.groups)
        if not self.layout.is_stacked:
            raise ValueError(
                f"{type(self).__name__} needs the env layout group_map='all_in_one_group', "
                f"got {self.layout.kind!r}"
            )
        return PPOPolicy(self, self.layout.groups[0])

    def set_training_budget(self, total_frames: int) -> None:
        """Each row's total env frames (for the learning-rate schedule)."""
        if int(total_frames) < 1:
            raise ValueError(f"total_frames must be >= 1, got {total_frames!r}")
        self.total_frames = int(total_frames)

    def _lr_factors(self) -> torch.Tensor:
        progress = min(self.frames_seen / self.total_frames, 1.0) if self.total_frames else 0.0
        out = []
        for config in self.configs:
            if config.lr_schedule != "constant" and self.total_frames is None:
                raise RuntimeError(
                    f"lr_schedule={config.lr_schedule!r} needs the run's frame budget: call "
                    "set_training_budget(total_frames) before the first batch"
                )
            out.append(schedule_factor(config.lr_schedule, progress, config.lr_final))
        return torch.tensor(out, dtype=torch.float64)

    @torch.no_grad()
    def collect(self, obs: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """Controls ``(N, m)`` for ``N = R * copies`` env copies (row-major): a sample of
        each copy's active actor's Gaussian (its mean under a deterministic exploration
        type; 0 for a stopped row) clipped to the box. The samples are kept in
        ``last_sample`` for the policy to write beside the controls."""
        copies = obs.shape[0] // self.R
        x = obs.to(self.u_low.dtype).reshape(self.R, copies, -1)
        mean, log_std = self.active_policy(
            self.actor, self.log_std, x, active.reshape(self.R, copies)
        )
        sample = mean.clone()
        if exploration_type() in (ExplorationType.RANDOM, None):
            live = [r for r in range(self.R) if self.live[r]]
            if live:
                eps = row_randn(self.generators, live, (copies, self.m), mean.dtype)
                sample[live] = mean[live] + eps * log_std[live].exp()
        sample[[r for r in range(self.R) if not self.live[r]]] = 0.0
        self.last_sample = sample.reshape(-1, self.m)
        return self.to_control(self.last_sample)

    def observe(self, batch: TensorDictBase) -> dict[str, float]:
        """One PPO update of every live row from its rollout (module docstring).

        A single run raises :class:`TrainingStopped` on a non-finite loss; in a stacked
        group the row is stopped and listed by :meth:`take_failures`.
        """
        self.lr_factor = self._lr_factors()
        self.frames_seen += batch.numel() // self.R
        data = self.rollout(batch)
        sums = {"loss_objective": 0.0, "loss_critic": 0.0, "clip_fraction": 0.0}
        n = 0
        size = data["obs"].shape[1]
        mb = min(self.config.batch_size, size)
        for _ in range(self.config.epochs):
            perms = torch.stack([torch.randperm(size, generator=g) for g in self.generators])
            for b in range(size // mb):
                index = perms[:, b * mb : (b + 1) * mb]
                out = self.update({k: _rows_take(v, index) for k, v in data.items()})
                live = torch.tensor(self.live, dtype=torch.bool)
                if bool(live.any()):
                    for key in sums:
                        sums[key] += float(out[key][live].mean())
                    n += 1
        if self.R == 1 and self.failures:
            raise TrainingStopped("nan_loss", self.failures.pop(0))
        return {k: v / n for k, v in sums.items()} if n else {}

    @torch.no_grad()
    def rollout(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """Every row's samples of ``batch`` as ``(R, S, ...)`` tensors (``S`` = copies x
        steps): observations, samples, acting regions, behaviour log-probabilities,
        GAE advantages and value targets. Counts each actor's turns."""
        steps = read_steps(batch, self.layout or self._batch_layout(batch))
        n_envs, t = steps.active.shape
        copies = n_envs // self.R
        dtype = self.u_low.dtype
        sample = batch.get(SAMPLE_KEY).reshape(n_envs, t, self.m).to(dtype)
        obs = steps.observation.to(dtype).reshape(self.R, copies * t, -1)
        next_obs = steps.next_observation.to(dtype).reshape(self.R, copies * t, -1)
        active = steps.active.reshape(self.R, copies * t)
        shape = (self.R, copies, t, 1)
        value = self.value(self.critic, obs).reshape(shape)
        next_value = self.value(self.critic, next_obs).reshape(shape)
        advantage, target = gae_rows(
            self.gammas,
            self.lambdas,
            value,
            next_value,
            steps.reward.to(dtype).reshape(shape),
            steps.done.reshape(shape),
            steps.terminated.reshape(shape),
        )
        sample = sample.reshape(self.R, copies * t, self.m)
        mean, log_std = self.active_policy(self.actor, self.log_std, obs, active)
        learner = torch.arange(self.R)[:, None] * self.A + (active if self.A > 1 else 0 * active)
        live = torch.tensor(self.live, dtype=torch.bool)
        turns = torch.bincount(learner.reshape(-1), minlength=self.R * self.A)
        turns = torch.where(live.repeat_interleave(self.A), turns, 0)
        self.counts["turns"] += turns
        self.counts["transitions"] += turns
        return {
            "obs": obs,
            "sample": sample,
            "active": active,
            "old_log_prob": normal_log_prob(mean, log_std, sample),
            "advantage": advantage.reshape(self.R, -1),
            "value_target": target.reshape(self.R, -1, 1),
        }

    def _batch_layout(self, batch: TensorDictBase) -> EnvLayout:
        stacked = [k for k in batch if isinstance(k, str) and (k, "mask") in batch.keys(True)]
        if len(stacked) != 1:
            raise ValueError(f"batch has no single stacked group with a 'mask' entry: {stacked}")
        return EnvLayout.stacked(stacked[0], len(self.groups))

    def losses(
        self,
        actor: list[torch.Tensor],
        log_std: torch.Tensor,
        critic: list[torch.Tensor],
        mb: dict[str, torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per row ``(R,)``: ``loss_objective``, ``loss_critic`` and the clip fraction of
        the minibatch ``mb`` (ClipPPOLoss's, see :func:`losses.clip_ppo_losses`)."""
        mean, std = self.active_policy(actor, log_std, mb["obs"], mb["active"])
        return clip_ppo_losses(
            normal_log_prob(mean, std, mb["sample"]),
            mb["old_log_prob"],
            mb["advantage"],
            self.clip_epsilon,
            self.value(critic, mb["obs"]),
            mb["value_target"],
            normalize_advantage=self.config.normalize_advantage,
        )

    def update(self, mb: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One gradient step of every live row on its minibatch ``mb``: the actors that
        had samples in it and the critic. Returns the per-row losses."""
        actor = [p.detach().requires_grad_() for p in (*self.actor, self.log_std)]
        critic = [p.detach().requires_grad_() for p in self.critic]
        objective, critic_loss, clip_fraction = self.losses(actor[:-1], actor[-1], critic, mb)
        actor_grads = torch.autograd.grad(objective.sum(), actor)
        critic_grads = torch.autograd.grad(critic_loss.sum(), critic)
        for what, loss in (("objective", objective), ("critic loss", critic_loss)):
            for r in (~torch.isfinite(loss.detach())).nonzero().flatten().tolist():
                if self.live[r]:
                    self.failures.setdefault(r, f"non-finite {what} {float(loss[r])}")
                    self.live[r] = False
        live = torch.tensor(self.live, dtype=torch.bool)
        rows = live.nonzero().flatten()
        if rows.numel():
            lr = self.critic_lr0 * self.lr_factor
            self.critic_adam.step([g[rows] for g in critic_grads], lr, rows)
            self.critic_updates[rows] += 1
            learner = torch.arange(self.R)[:, None] * self.A + mb["active"] * (self.A > 1)
            acted = torch.bincount(learner.reshape(-1), minlength=self.R * self.A) > 0
            actors = (acted & live.repeat_interleave(self.A)).nonzero().flatten()
            lr = (self.actor_lr0 * self.lr_factor).repeat_interleave(self.A)
            self.actor_adam.step([g[actors] for g in actor_grads], lr, actors)
            self.counts["updates"][actors] += 1
        return {
            "loss_objective": objective.detach(),
            "loss_critic": critic_loss.detach(),
            "clip_fraction": clip_fraction,
        }

    def take_failures(self) -> dict[int, str]:
        """Rows stopped by a non-finite loss since the last call, with the message."""
        out, self.failures = self.failures, {}
        return out

    def stop_row(self, row: int) -> None:
        """Row ``row`` has stopped: it acts 0 and never updates again."""
        self.live[row] = False

    # ---- the whole training state (checkpoints) ---------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Every row's training state as plain tensors, lists and numbers (loadable with
        ``torch.load(weights_only=True)``): parameters, Adam, counters and generators (a
        rollout is consumed by the update that follows it, so nothing else is open)."""
        return {
            "actor": [p.clone() for p in self.actor],
            "log_std": self.log_std.clone(),
            "critic": [p.clone() for p in self.critic],
            "actor_adam": self.actor_adam.state_dict(),
            "critic_adam": self.critic_adam.state_dict(),
            "counts": {k: v.clone() for k, v in self.counts.items()},
            "critic_updates": self.critic_updates.clone(),
            "live": list(self.live),
            "frames_seen": int(self.frames_seen),
            "generators": [g.get_state() for g in self.generators],
        }

    @torch.no_grad()
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load :meth:`state_dict`'s ``state`` into this core (built with the same rows)."""
        for params, saved in ((self.actor, state["actor"]), (self.critic, state["critic"])):
            for p, v in zip(params, saved, strict=True):
                p.copy_(v)
        self.log_std.copy_(state["log_std"])
        self.actor_adam.load_state_dict(state["actor_adam"])
        self.critic_adam.load_state_dict(state["critic_adam"])
        self.counts = {k: v.clone() for k, v in state["counts"].items()}
        self.critic_updates = state["critic_updates"].clone()
        self.live = list(state["live"])
        self.frames_seen = int(state["frames_seen"])
        for g, saved in zip(self.generators, state["generators"], strict=True):
            g.set_state(saved)

    # ---- per row: what the loop evaluates and saves ----------------------------------
    def row(self, r: int) -> RowView:
        """Row ``r`` as the loop sees a run (``act``, ``agent_stats``, ``state_dicts``)."""
        return RowView(self, r)  # type: ignore[arg-type]

    @torch.no_grad()
    def act_row(self, r: int, observation: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
        """Deterministic controls of row ``r``: the mean of each state's region's actor,
        clipped to the box."""
        x = observation.to(self.u_low.dtype)
        params = [p[r * self.A : (r + 1) * self.A] for p in self.actor]
        mean = self.actor_mean(params, x.expand(self.A, *x.shape))
        if self.A > 1:
            pick = region.reshape(1, -1, 1).expand(1, x.shape[0], self.m)
            mean = mean.gather(0, pick)
        return self.to_control(mean[0])

    @torch.no_grad()
    def act_rows(
        self, rows: Sequence[int], observation: torch.Tensor, region: torch.Tensor
    ) -> torch.Tensor:
        """:meth:`act_row` of rows ``rows`` for one state each (``observation (k, n+1)``,
        ``region (k,)``), in one stacked forward pass of their actors."""
        mean = self.rows_forward(self.actor_mean, self.actor, rows, observation, region)
        return self.to_control(mean)

    def state_dicts_row(self, r: int) -> dict[str, dict[str, torch.Tensor]]:
        """Row ``r``'s actors (``<agent>/actor``, with their ``log_std``) and its critic
        (``critic``), plain tensors with ``nn.Linear`` names (``0.weight``, ...)."""

        out = {}
        for a, name in enumerate(self.agent_names):
            j = r * self.A + a
            out[f"{name}/actor"] = {
                **linear_state(self.actor, j),
                "log_std": self.log_std[j].clone(),
            }
        out["critic"] = linear_state(self.critic, r)
        return out


def _rows_take(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``values[r, index[r]]`` for every row: ``(R, S, ...)`` and ``(R, M)`` to ``(R, M, ...)``."""
    if values.ndim == 2:
        return values.gather(1, index)
    expand = index.reshape(*index.shape, *([1] * (values.ndim - 2))).expand(
        -1, -1, *values.shape[2:]
    )
    return values.gather(1, expand)

"""The row-native off-policy actor-critic (:class:`RowActorCritic`): R stacked rows, each a
whole training run (its learners' parameters, targets, Adam state, replay, random
generator and per-row hyperparameters); a single run is R = 1.

Each row has ``A`` learners (1 for ``agents = "single"``, one per region otherwise), so
the core holds ``L = R * A`` learners on a leading axis. After each collected batch every
learner plans its updates (``updates_per_step`` per turn it acted, fractions carried) and
the learners update in rounds: round ``j`` steps every learner with more than ``j``
planned updates, all in one stacked computation. Learners never share parameters, so a
round is, for each learner, the update it would run alone (``next_region`` bootstrapping
reads the targets of the row's other learners as they are at the round).

One update of a learner (Fujimoto et al.'s TD3; DDPG with the tricks off):

- target ``y = r + discount (1 - terminated) min_c Q'_c(x', a')``, capped at
  ``value_max``, with ``a' = mu'(x')`` plus clipped Gaussian smoothing noise
  (``target_noise``; 0 for DDPG) kept in the control box;
- critic loss ``sum_c mean (Q_c(x, u) - y)^2`` (TorchRL's ``TD3Loss`` / ``DDPGLoss``
  ``loss_value``) and an Adam step of the critics;
- every ``policy_delay``-th update: actor loss ``-mean Q_1(x, mu(x))`` (TorchRL's
  ``loss_actor``), on the updated critic (``loss_order = "critic_first"``, TD3's order) or
  on the critic before its step (``"joint"``: ``DDPGLoss``, both losses from the same
  parameters), an Adam step of the actor and then the soft update of every target.

Exploration: Gaussian noise or a per-learner OU process (``exploration``) on the action.

Randomness: each row draws its initial weights, exploration noise, minibatch positions
and smoothing noise from its own ``torch.Generator`` seeded with the row's seed, in the
same order as the row alone, so a row of a stacked group is the run of that seed alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

from switched_marl.algorithms.base import (
    AlgorithmConfig,
    EnvLayout,
    TrainingStopped,
    check_rows,
)
from switched_marl.algorithms.offpolicy.config import (
    ROW_FIELDS,
    ActorCriticConfig,
    schedule_factor,
)
from switched_marl.algorithms.offpolicy.exploration import OUNoise
from switched_marl.algorithms.offpolicy.rows import RowPolicy, RowRuns, RowView, linear_state
from switched_marl.algorithms.offpolicy.stacked import (
    RowAdam,
    RowReplay,
    SoftUpdate,
    init_mlp,
    input_maps,
    mlp_forward,
    row_randn,
    select,
    take,
)
from switched_marl.algorithms.offpolicy.state import load_training_state, training_state
from switched_marl.algorithms.offpolicy.transitions import TransitionBuilder, read_steps

__all__ = ["RowActorCritic"]


class RowActorCritic(RowRuns):
    """The off-policy actor-critic over R stacked rows (module docstring).

    ``RowActorCritic(system, config, seed=s)`` is one run (R = 1) implementing the
    :class:`~switched_marl.algorithms.base.Algorithm` protocol;
    :meth:`from_rows` builds R rows, which the training loop's row engine drives.
    """

    config_class: ClassVar[type[AlgorithmConfig]] = ActorCriticConfig
    #: the env layout asked of the runner: one group with an agent axis (regions)
    group_map: ClassVar[str] = "all_in_one_group"
    #: config fields in which the rows of one group may differ
    row_fields: ClassVar[tuple[str, ...]] = ROW_FIELDS

    def __init__(self, system: Any, config: ActorCriticConfig, *, seed: int = 0) -> None:
        self._build(system, [config], [int(seed)])

    def _build(self, system: Any, configs: list[Any], seeds: list[int]) -> None:
        check_rows(system, configs, seeds, ActorCriticConfig, self.row_fields)
        self.system, self.configs, self.seeds = system, configs, seeds
        self.config = config = configs[0]
        self.seed = seeds[0]
        self.groups = list(system.region_names)
        per_region = config.agents == "per_region"
        self.agent_names = self.groups if per_region else ["all"]
        self.R, self.A = len(seeds), len(self.agent_names)
        self.L = self.R * self.A
        self.obs_dim, self.m = system.state_dim + 1, system.control_dim
        self.generators = [torch.Generator().manual_seed(s) for s in seeds]
        self._build_maps(system, configs)
        self._build_learners(config)
        self.builder = TransitionBuilder(
            self.A, config.transitions, config.gamma, int(config.n_steps)
        )
        self.row_of = torch.arange(self.L) // self.A
        self.counts = {
            k: torch.zeros(self.L, dtype=torch.int64)
            for k in ("turns", "transitions", "updates", "skipped_updates")
        }
        self.critic_updates = torch.zeros(self.L, dtype=torch.int64)
        self.carry = torch.zeros(self.L, dtype=torch.float64)
        self.live = [True] * self.R
        #: rows that met a non-finite loss since the last :meth:`take_failures`
        self.failures: dict[int, str] = {}
        self.frames_seen = 0
        self.total_frames: int | None = None
        self.layout: EnvLayout | None = None
        self.noise_factor = torch.ones(self.R)
        self.lr_factor = torch.ones(self.R)

    def _build_maps(self, system: Any, configs: list[Any]) -> None:
        dtype = torch.get_default_dtype()
        obs_loc, obs_scale, act_loc, act_scale = input_maps(system)
        if not configs[0].normalize_inputs:
            obs_loc, act_loc = torch.zeros_like(obs_loc), torch.zeros_like(act_loc)
            obs_scale, act_scale = torch.ones_like(obs_scale), torch.ones_like(act_scale)
        self.obs_loc, self.obs_scale = obs_loc, obs_scale
        self.act_loc, self.act_scale = act_loc, act_scale
        self.u_low = torch.as_tensor(system.u_low, dtype=dtype)
        self.u_high = torch.as_tensor(system.u_high, dtype=dtype)
        self.u_center = (self.u_high + self.u_low) / 2
        self.u_half = (self.u_high - self.u_low) / 2
        j_zero = None
        scales = []
        for c in configs:
            if c.value_scale > 0:
                scales.append(float(c.value_scale))
                continue
            if j_zero is None:
                j_zero = system.zero_control_cost()
            scales.append(float(j_zero) if math.isfinite(j_zero) and j_zero > 1e-3 else 1.0)
        rows = torch.tensor(scales, dtype=dtype)
        #: per learner, the critic's output scale, shape (L, 1, 1)
        self.value_scale = rows.repeat_interleave(self.A).view(-1, 1, 1)
        span = self.u_high - self.u_low
        self.noise_std = torch.stack([c.noise * span for c in configs])  # (R, m)
        self.has_noise = (self.noise_std > 0).any(1).tolist()
        self.ou = None
        if configs[0].exploration == "ou":
            self.ou = OUNoise(self.noise_std, configs[0].ou_theta, system.dt, self.A)
        self.target_std = torch.tensor([c.target_noise for c in configs]).repeat_interleave(self.A)
        self.target_clip = torch.tensor([c.target_noise_clip for c in configs]).repeat_interleave(
            self.A
        )
        self.tau = torch.tensor([c.tau for c in configs], dtype=dtype).repeat_interleave(self.A)
        self.actor_lr0 = torch.tensor([c.actor_lr for c in configs], dtype=torch.float64)
        self.critic_lr0 = torch.tensor([c.critic_lr for c in configs], dtype=torch.float64)

    def _build_learners(self, config: Any) -> None:
        gens, a = self.generators, self.A
        self.actor = init_mlp([self.obs_dim, *config.actor_hidden, self.m], gens, a)
        self.critics = [
            init_mlp([self.obs_dim + self.m, *config.critic_hidden, 1], gens, a)
            for _ in range(config.critics)
        ]
        self.actor_target = [p.clone() for p in self.actor]
        self.critic_targets = [[p.clone() for p in c] for c in self.critics]
        self.actor_adam = RowAdam(self.actor)
        self.critic_adams = [RowAdam(c) for c in self.critics]
        self.soft_updates = [SoftUpdate(self.actor_target, self.actor, self.tau)] + [
            SoftUpdate(t, c, self.tau)
            for t, c in zip(self.critic_targets, self.critics, strict=True)
        ]
        o, m = self.obs_dim, self.m
        widths = {"obs": o, "action": m, "reward": 1, "next_obs": o, "live": 1, "region": 1}
        self.replay = RowReplay(self.L, config.buffer_size, widths)

    # ---- networks ---------------------------------------------------------------------
    def actor_forward(self, params: list[torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
        """Controls of each learner of ``params`` for ``obs`` ``(k, B, n+1)``: the MLP on
        the normalised observation, tanh scaled to the control box."""
        z = mlp_forward(params, (obs - self.obs_loc) / self.obs_scale)
        return self.u_center + self.u_half * torch.tanh(z)

    def critic_forward(
        self,
        params: list[torch.Tensor],
        scale: torch.Tensor,
        obs: torch.Tensor,
        action: torch.Tensor,
    ) -> torch.Tensor:
        """``Q (k, B, 1)``: the MLP on the normalised ``[obs, action]``, linear output
        times the learner's value scale ``scale (k, 1, 1)``."""
        inputs = torch.cat(
            [(obs - self.obs_loc) / self.obs_scale, (action - self.act_loc) / self.act_scale], -1
        )
        return scale * mlp_forward(params, inputs, self.config.critic_activation)

    # ---- the protocol (row 0 for a single run) ----------------------------------------
    def exploration_policy(self, env: Any) -> TensorDictModuleBase:
        """The collection policy over every row's env copies (:class:`RowPolicy`)."""
        self.layout = EnvLayout.of(env, self.groups)
        if not self.layout.is_stacked:
            raise ValueError(
                f"{type(self).__name__} needs the env layout group_map='all_in_one_group', "
                f"got {self.layout.kind!r}"
            )
        self._apply_noise_schedule()
        return RowPolicy(self, self.layout.groups[0])

    def set_training_budget(self, total_frames: int) -> None:
        """Each row's total env frames (for the schedules)."""
        if int(total_frames) < 1:
            raise ValueError(f"total_frames must be >= 1, got {total_frames!r}")
        self.total_frames = int(total_frames)

    def progress(self) -> float:
        """Training progress ``frames_seen / total_frames`` of every row (0 without a budget)."""
        if not self.total_frames:
            return 0.0
        return min(self.frames_seen / self.total_frames, 1.0)

    def _factors(self, name: str) -> torch.Tensor:
        out = []
        for config in self.configs:
            schedule = getattr(config, f"{name}_schedule")
            if schedule != "constant" and self.total_frames is None:
                raise RuntimeError(
                    f"{name}_schedule={schedule!r} needs the run's frame budget: call "
                    "set_training_budget(total_frames) before the first batch"
                )
            final = getattr(config, f"{name}_final")
            out.append(schedule_factor(schedule, self.progress(), final))
        return torch.tensor(out, dtype=torch.float64)

    def _apply_noise_schedule(self) -> None:
        self.noise_factor = self._factors("noise").to(torch.get_default_dtype())

    @torch.no_grad()
    def collect(self, obs: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """Exploration controls ``(N, m)`` for ``N = R * copies`` env copies (row-major):
        each copy's active learner's actor, plus the row's Gaussian or OU noise (under
        ``ExplorationType.RANDOM``), clamped to the control box; 0 for a stopped row."""
        copies = obs.shape[0] // self.R
        x = obs.to(self.u_low.dtype).reshape(self.R, copies, -1)
        if self.A == 1:
            u = self.actor_forward(self.actor, x)
        else:
            every = self.actor_forward(self.actor, x.repeat_interleave(self.A, 0))
            every = every.reshape(self.R, self.A, copies, self.m)
            pick = active.reshape(self.R, 1, copies, 1).expand(self.R, 1, copies, self.m)
            u = every.gather(1, pick)[:, 0]
        noisy = self._noisy_rows()
        if self.ou is not None:
            for r in noisy:
                u[r] = u[r] + self._noise(r, x[r], active.reshape(self.R, copies)[r], u.dtype)
        elif noisy:
            eps = row_randn(self.generators, noisy, (copies, self.m), u.dtype)
            scale = self.noise_std[noisy] * self.noise_factor[noisy, None]
            u[noisy] = u[noisy] + eps * scale[:, None]
        u[[r for r in range(self.R) if not self.live[r]]] = 0.0
        return torch.maximum(torch.minimum(u, self.u_high), self.u_low).reshape(-1, self.m)

    def _noisy_rows(self) -> list[int]:
        """The live rows with exploration noise (none under a deterministic exploration
        type), in row order."""
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return []
        return [r for r in range(self.R) if self.live[r] and self.has_noise[r]]

    def _noise(self, r: int, obs: torch.Tensor, active: torch.Tensor, dtype: Any) -> Any:
        """Row ``r``'s OU exploration noise for its env copies ``obs (copies, n+1)`` (an
        episode starts where t = 0)."""
        agent = self.builder.agent_of(active)  # the learner acting in each copy
        gen = self.generators[r]
        return self.noise_factor[r] * self.ou.step(r, gen, agent, obs[:, -1] == 0, dtype)

    def observe(self, batch: TensorDictBase) -> dict[str, float]:
        """Store the batch's transitions (every row's), then run the planned updates.

        The learning rates follow ``lr_schedule`` at the progress before the batch, the
        next batch's noise ``noise_schedule`` at the progress after it (DDPG's order). A
        single run raises :class:`TrainingStopped` on a non-finite loss; in a stacked group
        the row is stopped and listed by :meth:`take_failures`.
        """
        self.lr_factor = self._factors("lr")
        self.frames_seen += batch.numel() // self.R
        self._apply_noise_schedule()
        turns = self.store(batch)
        counts = self.plan(turns)
        sums: dict[str, torch.Tensor] = {}
        n_actor = n_critic = 0
        for j in range(int(counts.max()) if counts.numel() else 0):
            due = (counts > j).nonzero().flatten()
            due = due[
                torch.tensor([self.live[r] for r in self.row_of[due].tolist()], dtype=torch.bool)
            ]
            if due.numel() == 0:
                break
            out = self.update(None if due.numel() == self.L else due)
            for key, value in out.items():
                sums[key] = sums.get(key, 0.0) + value.sum()
            n_critic += int(out["loss_value"].numel())
            n_actor += int(out["loss_actor"].numel()) if "loss_actor" in out else 0
        if self.R == 1 and self.failures:
            raise TrainingStopped("nan_loss", self.failures.pop(0))
        metrics = {}
        if n_critic:
            metrics["loss_value"] = float(sums["loss_value"]) / n_critic
        if n_actor:
            metrics["loss_actor"] = float(sums["loss_actor"]) / n_actor
        return metrics

    def store(self, batch: TensorDictBase) -> torch.Tensor:
        """Store the batch's transitions in the learners' buffers; turns per learner."""
        steps = read_steps(batch, self.layout or self._batch_layout(batch))
        n_envs = steps.active.shape[0]
        copies = n_envs // self.R
        env_row = torch.arange(n_envs) // copies
        step_learner = env_row[:, None] * self.A + self.builder.agent_of(steps.active)
        turns = torch.bincount(step_learner.reshape(-1), minlength=self.L)
        td, agent, copy = self.builder.build(steps)
        live = torch.tensor(self.live, dtype=torch.bool)
        turns = torch.where(live[self.row_of], turns, 0)
        self.counts["turns"] += turns
        if td is None:
            return turns
        learner = (copy // copies) * self.A + agent
        keep = live[learner // self.A]
        td, learner = td[keep], learner[keep]
        nxt = td["next"]
        fields = {
            "obs": td["observation"],
            "action": td["action"],
            "reward": nxt["reward"],
            "next_obs": nxt["observation"],
            "live": nxt["discount"] * (~nxt["terminated"]).to(nxt["discount"].dtype),
            "region": nxt["region"].reshape(-1, 1),
        }
        self.replay.extend(learner, fields)
        self.counts["transitions"] += torch.bincount(learner, minlength=self.L)
        return turns

    def _batch_layout(self, batch: TensorDictBase) -> EnvLayout:
        stacked = [k for k in batch if isinstance(k, str) and (k, "mask") in batch.keys(True)]
        if len(stacked) != 1:
            raise ValueError(f"batch has no single stacked group with a 'mask' entry: {stacked}")
        return EnvLayout.stacked(stacked[0], len(self.groups))

    def plan(self, turns: torch.Tensor) -> torch.Tensor:
        """Updates each learner runs now: ``updates_per_step`` per turn, fractions carried;
        skipped (and counted) while its buffer holds fewer than ``max(batch_size, warmup)``."""
        wanted = turns.double() * self.config.updates_per_step + self.carry
        count = wanted.floor()
        self.carry = wanted - count
        count = count.to(torch.int64)
        count = torch.where(torch.tensor(self.live)[self.row_of], count, 0)
        short = self.replay.size < max(self.config.batch_size, self.config.warmup)
        self.counts["skipped_updates"] += torch.where(short, count, 0)
        return torch.where(short, 0, count)

    # ---- one update ---------------------------------------------------------------------
    def _gens(self, index: torch.Tensor) -> list[torch.Generator]:
        return [self.generators[r] for r in self.row_of[index].tolist()]

    @torch.no_grad()
    def target(self, index: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """``y (k, B, 1)`` of the learners ``index`` for their sampled ``batch``."""
        nxt = batch["next_obs"]
        if self.config.bootstrap == "own":
            value = self._target_q(index, index, nxt)
        else:
            region = batch["region"].to(torch.int64)
            rows = self.row_of[index]
            values = [self._target_q(index, rows * self.A + a, nxt) for a in range(self.A)]
            value = torch.stack(values, 0).gather(0, region[None]).squeeze(0)
        value = value.clamp(max=self.config.value_max)
        return batch["reward"] + batch["live"] * value

    def _target_q(
        self, index: torch.Tensor, owner: torch.Tensor, nxt: torch.Tensor
    ) -> torch.Tensor:
        """``min_c Q'_c(x', a')`` with the targets of learners ``owner`` (the smoothing
        noise of learners ``index``, from their rows' generators)."""
        action = self.actor_forward(select(self.actor_target, owner), nxt)
        std, clip = self.target_std[owner], self.target_clip[owner]
        if bool((std > 0).any()):
            shape = action.shape[1:]
            eps = torch.stack(
                [torch.randn(shape, generator=g, dtype=action.dtype) for g in self._gens(index)]
            )
            half = self.u_half
            noise = (eps * std.view(-1, 1, 1).to(eps.dtype) * half).clamp(
                -clip.view(-1, 1, 1) * half, clip.view(-1, 1, 1) * half
            )
            action = torch.maximum(torch.minimum(action + noise, self.u_high), self.u_low)
        scale = self.value_scale.index_select(0, owner)
        qs = [
            self.critic_forward(select(t, owner), scale, nxt, action) for t in self.critic_targets
        ]
        return qs[0] if len(qs) == 1 else torch.minimum(qs[0], qs[1])

    def critic_loss(
        self,
        params: Sequence[list[torch.Tensor]],
        index: torch.Tensor,
        batch: dict[str, torch.Tensor],
        y: torch.Tensor,
    ) -> torch.Tensor:
        """Per learner ``sum_c mean_B (Q_c(x, u) - y)^2``, shape ``(k,)``."""
        scale = self.value_scale.index_select(0, index)
        losses = [
            (self.critic_forward(p, scale, batch["obs"], batch["action"]) - y).pow(2).mean((1, 2))
            for p in params
        ]
        return torch.stack(losses).sum(0)

    def actor_loss(
        self,
        actor: list[torch.Tensor],
        critic: list[torch.Tensor],
        index: torch.Tensor,
        obs: torch.Tensor,
    ) -> torch.Tensor:
        """Per learner ``-mean_B Q_1(x, mu(x))``, shape ``(k,)``."""
        scale = self.value_scale.index_select(0, index)
        return -self.critic_forward(critic, scale, obs, self.actor_forward(actor, obs)).mean((1, 2))

    def _check(self, index: torch.Tensor, loss: torch.Tensor, what: str) -> torch.Tensor:
        """Mask of the learners whose ``loss`` is finite; the rows of the others stop."""
        ok = torch.isfinite(loss)
        for k in (~ok).nonzero().flatten().tolist():
            row = int(self.row_of[index[k]])
            name = self.agent_names[int(index[k]) % self.A]
            self.failures.setdefault(row, f"agent {name}: non-finite {what} {float(loss[k])}")
            self.live[row] = False
        return ok

    def update(self, due: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """One update of the learners ``due`` (None: all): losses per learner updated."""
        index = torch.arange(self.L) if due is None else due
        batch = self.replay.sample(index, self.config.batch_size, self._gens(index))
        y = self.target(index, batch)
        leaves = [[p.requires_grad_() for p in _detached(c, due)] for c in self.critics]
        loss_value = self.critic_loss(leaves, index, batch, y)
        grads = torch.autograd.grad(loss_value.sum(), [p for c in leaves for p in c])
        ok = self._check(index, loss_value.detach(), "critic loss")
        if not bool(ok.all()):
            due, index = index[ok], index[ok]
            grads = tuple(g[ok] for g in grads)
            batch = {k: v[ok] for k, v in batch.items()}
            if index.numel() == 0:
                return {"loss_value": loss_value.detach()[ok]}
        joint = None
        if self.config.loss_order == "joint":  # the actor's gradient before the critic steps
            due_now = (self.critic_updates.index_select(0, index) + 1) % self.config.policy_delay
            if bool((due_now == 0).any()):
                joint = (due_now == 0, self._actor_grads(index, due_now == 0, batch, due))
        lr = (self.critic_lr0 * self.lr_factor).repeat_interleave(self.A)
        n = len(self.critics[0])
        for c, adam in enumerate(self.critic_adams):
            adam.step(list(grads[c * n : (c + 1) * n]), lr, due)
        out = {"loss_value": loss_value.detach()[ok]}
        self.counts["updates"].index_add_(0, index, torch.ones_like(index))
        self.critic_updates.index_add_(0, index, torch.ones_like(index))
        if joint is not None:
            out["loss_actor"] = self._actor_apply(*joint[1])
            return out
        delayed = self.critic_updates.index_select(0, index) % self.config.policy_delay == 0
        if self.config.loss_order == "critic_first" and bool(delayed.any()):
            out["loss_actor"] = self._actor_step(index, delayed, batch, due)
        return out

    def _actor_step(
        self,
        index: torch.Tensor,
        delayed: torch.Tensor,
        batch: dict[str, torch.Tensor],
        due: torch.Tensor | None,
    ) -> torch.Tensor:
        """The actor step and target updates of the learners ``index[delayed]``."""
        return self._actor_apply(*self._actor_grads(index, delayed, batch, due))

    def _actor_grads(
        self,
        index: torch.Tensor,
        delayed: torch.Tensor,
        batch: dict[str, torch.Tensor],
        due: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, tuple[torch.Tensor, ...], torch.Tensor]:
        """The actor loss of the learners ``index[delayed]`` on the critic as it is now and
        its gradients: ``(learners, their index or None for all, grads, losses)``, the
        learners with a non-finite loss left out (their rows stop)."""
        whole = due is None and bool(delayed.all())
        sub = None if whole else index[delayed]
        idx = index if whole else index[delayed]
        leaves = [p.requires_grad_() for p in _detached(self.actor, sub)]
        critic = [p.detach() for p in select(self.critics[0], sub)]
        loss = self.actor_loss(leaves, critic, idx, batch["obs"][delayed])
        grads = torch.autograd.grad(loss.sum(), leaves)
        ok = self._check(idx, loss.detach(), "actor loss")
        if not bool(ok.all()):
            idx, sub = idx[ok], idx[ok]
            grads = tuple(g[ok] for g in grads)
        return idx, sub, grads, loss.detach()[ok]

    def _actor_apply(
        self,
        idx: torch.Tensor,
        sub: torch.Tensor | None,
        grads: tuple[torch.Tensor, ...],
        loss: torch.Tensor,
    ) -> torch.Tensor:
        """The actor's Adam step and every target's soft update for :meth:`_actor_grads`'s
        learners; their actor losses."""
        if idx.numel() == 0:
            return loss
        lr = (self.actor_lr0 * self.lr_factor).repeat_interleave(self.A)
        self.actor_adam.step(list(grads), lr, sub)
        for updater in self.soft_updates:
            updater.step(sub)
        return loss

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
        ``torch.load(weights_only=True)``; :func:`~.state.training_state`)."""
        return training_state(self)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load :meth:`state_dict`'s ``state`` into this core (built with the same rows)."""
        load_training_state(self, state)

    # ---- per row: what the loop evaluates and saves ----------------------------------
    def row(self, r: int) -> RowView:
        """Row ``r`` as the loop sees a run (``act``, ``agent_stats``, ``state_dicts``)."""
        return RowView(self, r)

    @torch.no_grad()
    def act_row(self, r: int, observation: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
        """Deterministic controls of row ``r``: each state's region's actor."""
        x = observation.to(self.u_low.dtype)
        params = [p[r * self.A : (r + 1) * self.A] for p in self.actor]
        u = self.actor_forward(params, x.expand(self.A, *x.shape))
        if self.A == 1:
            return u[0]
        pick = region.reshape(1, -1, 1).expand(1, x.shape[0], self.m)
        return u.gather(0, pick)[0]

    @torch.no_grad()
    def act_rows(
        self, rows: Sequence[int], observation: torch.Tensor, region: torch.Tensor
    ) -> torch.Tensor:
        """:meth:`act_row` of rows ``rows`` for one state each (``observation (k, n+1)``,
        ``region (k,)``), in one stacked forward pass of their learners."""
        return self.rows_forward(self.actor_forward, self.actor, rows, observation, region)

    def state_dicts_row(self, r: int) -> dict[str, dict[str, torch.Tensor]]:
        """Per learner of row ``r``: its actor and critics (plain tensors, ``nn.Linear``
        names: ``0.weight``, ``0.bias``, ``1.weight``, ...)."""
        out: dict[str, dict[str, torch.Tensor]] = {}
        for a, name in enumerate(self.agent_names):
            j = r * self.A + a
            nets = {"actor": self.actor, **{f"critic{c}": p for c, p in enumerate(self.critics)}}
            for net, params in nets.items():
                out[f"{name}/{net}"] = linear_state(params, j)
        return out


def _detached(params: list[torch.Tensor], index: torch.Tensor | None) -> list[torch.Tensor]:
    """Fresh leaves holding the learners ``index`` of ``params`` (None: all, sharing
    storage, so the optimiser's in-place step is seen by ``params``)."""
    if index is None:
        return [p.detach() for p in params]
    return [take(p, index) for p in params]

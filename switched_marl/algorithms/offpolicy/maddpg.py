"""MADDPG on the row-native core: per-region actors, one centralised critic per row.

Each row (a whole run) holds ``N`` actors, one per region, and one critic ``Q(x, t, e_q,
u)`` over the observation, the one-hot ``e_q`` of the active region ``q = q(x)`` and the
control, with its target networks, its Adam states and one replay buffer of every step of
the run. In the core's terms the learner is the row (``A = 1``: the critic, its replay and
its update plan); the actors sit beside it on their own axis of ``R * N`` learners.

- Acting: only the active region's actor acts (as in SMADDPG), plus the row's Gaussian
  exploration noise.
- Target: ``y = r + discount (1 - terminated) Q'(x', e_{q'}, mu'_{q'}(x'))``, capped at
  ``value_max``, where ``q' = q(x')`` is the region ``x'`` lies in, so the bootstrap uses
  the target actor of that region (the composite policy's Bellman backup); no bootstrap
  past ``tf`` (the env terminates there), undiscounted by default.
- Critic loss ``mean (Q(x, e_q, u) - y)^2`` and actor loss ``-mean Q(x, e_q, mu_q(x))``
  over one minibatch of the row's replay: TorchRL's ``DDPGLoss`` with the composite actor
  ``mu(x) = mu_{q(x)}(x)`` (each actor gets the gradient of its own region's samples);
  one Adam over every actor of the row, as one optimiser over the composite actor.

One update per env step of the row (``updates_per_step``), as DDPG's single learner; the
row's generator draws the initial weights (actors, then the critic), the noise and the
minibatch positions, so a row of a stacked group is the run of its seed alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torch.nn import functional as F

from switched_marl.algorithms.base import AlgorithmConfig
from switched_marl.algorithms.offpolicy.core import RowActorCritic, _detached
from switched_marl.algorithms.offpolicy.maddpg_config import MADDPGConfig
from switched_marl.algorithms.offpolicy.rows import linear_state
from switched_marl.algorithms.offpolicy.stacked import (
    RowAdam,
    RowReplay,
    SoftUpdate,
    init_mlp,
    mlp_forward,
    row_randn,
    select,
)
from switched_marl.algorithms.offpolicy.transitions import read_steps

__all__ = ["MADDPG"]


class MADDPG(RowActorCritic):
    """MADDPG: one actor per region, one centralised critic (module docstring)."""

    config_class: ClassVar[type[AlgorithmConfig]] = MADDPGConfig

    # ---- building -----------------------------------------------------------------------
    def _build_maps(self, system: Any, configs: list[Any]) -> None:
        # the core's learner is the row (critic, targets, replay); the N actors of a row
        # are kept on their own axis (built before the per-learner tensors that use A)
        self.n_actors = self.A
        self.A, self.L = 1, self.R
        self.agent_names = ["critic"]
        super()._build_maps(system, configs)
        self.actor_tau = self.tau.repeat_interleave(self.n_actors)
        self.actor_turns = torch.zeros(self.R * self.n_actors, dtype=torch.int64)

    def _build_learners(self, config: Any) -> None:
        gens, n = self.generators, self.n_actors
        self.actor = init_mlp([self.obs_dim, *config.actor_hidden, self.m], gens, n)
        critic = init_mlp([self.obs_dim + n + self.m, *config.critic_hidden, 1], gens, 1)
        self.critics = [critic]
        self.actor_target = [p.clone() for p in self.actor]
        self.critic_targets = [[p.clone() for p in critic]]
        self.actor_adam = RowAdam(self.actor)
        self.critic_adams = [RowAdam(critic)]
        self.soft_updates = [SoftUpdate(self.critic_targets[0], critic, self.tau)]
        self.actor_soft_update = SoftUpdate(self.actor_target, self.actor, self.actor_tau)
        o, m = self.obs_dim, self.m
        widths = {"obs": o, "action": m, "reward": 1, "next_obs": o, "live": 1, "region": 1}
        widths["obs_region"] = 1
        self.replay = RowReplay(self.R, config.buffer_size, widths)

    def actor_index(self, rows: torch.Tensor) -> torch.Tensor:
        """The actors of ``rows`` ``(k,)``, row by row: ``(k * N,)``."""
        return (rows[:, None] * self.n_actors + torch.arange(self.n_actors)).reshape(-1)

    # ---- networks ---------------------------------------------------------------------
    def composite(
        self, params: list[torch.Tensor], obs: torch.Tensor, region: torch.Tensor
    ) -> torch.Tensor:
        """The composite actor ``mu_{q}(x)``: ``params`` holds ``k * N`` actors (k rows),
        ``obs (k, B, n+1)`` and ``region (k, B, 1)``; every sample gets its region's actor."""
        k, batch = obs.shape[0], obs.shape[1]
        every = self.actor_forward(params, obs.repeat_interleave(self.n_actors, 0))
        every = every.reshape(k, self.n_actors, batch, self.m)
        pick = region.to(torch.int64).reshape(k, 1, batch, 1).expand(k, 1, batch, self.m)
        return every.gather(1, pick)[:, 0]

    def critic_forward(
        self,
        params: list[torch.Tensor],
        scale: torch.Tensor,
        obs: torch.Tensor,
        action: torch.Tensor,
        region: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``Q (k, B, 1)`` of the centralised critic on the normalised observation, the
        one-hot of ``region (k, B, 1)`` (the region of ``obs``) and the normalised action."""
        if region is None:
            raise TypeError("MADDPG's critic needs the region of each observation")
        onehot = F.one_hot(region.to(torch.int64).squeeze(-1), self.n_actors).to(obs.dtype)
        inputs = torch.cat(
            [
                (obs - self.obs_loc) / self.obs_scale,
                onehot,
                (action - self.act_loc) / self.act_scale,
            ],
            -1,
        )
        return scale * mlp_forward(params, inputs, self.config.critic_activation)

    # ---- acting and storing -------------------------------------------------------------
    @torch.no_grad()
    def collect(self, obs: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """Exploration controls ``(E, m)`` for the E env copies (row-major): the active
        region's actor plus the row's Gaussian noise, clamped; 0 for a stopped row."""
        copies = obs.shape[0] // self.R
        x = obs.to(self.u_low.dtype).reshape(self.R, copies, -1)
        u = self.composite(self.actor, x, active.reshape(self.R, copies, 1))
        noisy = self._noisy_rows()
        if noisy:
            eps = row_randn(self.generators, noisy, (copies, self.m), u.dtype)
            scale = self.noise_std[noisy] * self.noise_factor[noisy, None]
            u[noisy] = u[noisy] + eps * scale[:, None]
        u[[r for r in range(self.R) if not self.live[r]]] = 0.0
        return torch.maximum(torch.minimum(u, self.u_high), self.u_low).reshape(-1, self.m)

    def store(self, batch: TensorDictBase) -> torch.Tensor:
        """Store every step in its row's buffer with the region that acted; the steps
        per row (each is one turn of the row's critic)."""
        steps = read_steps(batch, self.layout or self._batch_layout(batch))
        n_envs, horizon = steps.active.shape
        copies = n_envs // self.R
        env_row = torch.arange(n_envs) // copies
        live = torch.tensor(self.live, dtype=torch.bool)
        turns = torch.bincount(env_row, minlength=self.R) * horizon
        turns = torch.where(live, turns, 0)
        self.counts["turns"] += turns
        acted = (env_row[:, None] * self.n_actors + steps.active)[live[env_row]].reshape(-1)
        self.actor_turns += torch.bincount(acted, minlength=self.R * self.n_actors)
        td, _, copy = self.builder.build(steps)
        if td is None:
            return turns
        region = steps.active.reshape(-1)  # the builder's order: copy-major, in time
        if region.numel() != td.shape[0]:
            raise RuntimeError("MADDPG needs one transition per step (transitions='step')")
        row = copy // copies
        keep = live[row]
        td, row, region = td[keep], row[keep], region[keep]
        nxt = td["next"]
        fields = {
            "obs": td["observation"],
            "action": td["action"],
            "reward": nxt["reward"],
            "next_obs": nxt["observation"],
            "live": nxt["discount"] * (~nxt["terminated"]).to(nxt["discount"].dtype),
            "region": nxt["region"].reshape(-1, 1),
            "obs_region": region.reshape(-1, 1),
        }
        self.replay.extend(row, fields)
        self.counts["transitions"] += torch.bincount(row, minlength=self.L)
        return turns

    # ---- losses -------------------------------------------------------------------------
    @torch.no_grad()
    def target(self, index: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """``y (k, B, 1)`` of the rows ``index``: the target critic at ``x'`` with the
        target actor of the region ``x'`` lies in."""
        nxt, region = batch["next_obs"], batch["region"]
        action = self.composite(select(self.actor_target, self.actor_index(index)), nxt, region)
        scale = self.value_scale.index_select(0, index)
        critic = select(self.critic_targets[0], index)
        value = self.critic_forward(critic, scale, nxt, action, region)
        value = value.clamp(max=self.config.value_max)
        return batch["reward"] + batch["live"] * value

    def critic_loss(
        self,
        params: Any,
        index: torch.Tensor,
        batch: dict[str, torch.Tensor],
        y: torch.Tensor,
    ) -> torch.Tensor:
        """Per row ``mean_B (Q(x, e_q, u) - y)^2``, shape ``(k,)``."""
        scale = self.value_scale.index_select(0, index)
        q = self.critic_forward(
            params[0], scale, batch["obs"], batch["action"], batch["obs_region"]
        )
        return (q - y).pow(2).mean((1, 2))

    def actor_loss(
        self,
        actor: list[torch.Tensor],
        critic: list[torch.Tensor],
        index: torch.Tensor,
        obs: torch.Tensor,
        region: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Per row ``-mean_B Q(x, e_q, mu_q(x))`` (``actor``: the rows' ``k * N`` actors),
        shape ``(k,)``."""
        if region is None:
            raise TypeError("MADDPG's actor loss needs the region of each observation")
        scale = self.value_scale.index_select(0, index)
        action = self.composite(actor, obs, region)
        return -self.critic_forward(critic, scale, obs, action, region).mean((1, 2))

    def _actor_step(
        self,
        index: torch.Tensor,
        delayed: torch.Tensor,
        batch: dict[str, torch.Tensor],
        due: torch.Tensor | None,
    ) -> torch.Tensor:
        """The actor step of the rows ``index`` (``policy_delay`` is 1: all of them) and
        the soft updates of their actors' and critic's targets."""
        sub = None if due is None else index
        actors = None if due is None else self.actor_index(index)
        leaves = [p.requires_grad_() for p in _detached(self.actor, actors)]
        critic = [p.detach() for p in select(self.critics[0], sub)]
        loss = self.actor_loss(leaves, critic, index, batch["obs"], batch["obs_region"])
        grads = torch.autograd.grad(loss.sum(), leaves)
        ok = self._check(index, loss.detach(), "actor loss")
        if not bool(ok.all()):
            index = sub = index[ok]
            actors = self.actor_index(index)
            grads = tuple(g[ok.repeat_interleave(self.n_actors)] for g in grads)
            if index.numel() == 0:
                return loss.detach()[ok]
        lr = (self.actor_lr0 * self.lr_factor).repeat_interleave(self.n_actors)
        self.actor_adam.step(list(grads), lr, actors)
        self.actor_soft_update.step(actors)
        for updater in self.soft_updates:
            updater.step(sub)
        return loss.detach()[ok]

    # ---- state and rows -----------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The core's training state plus each actor's turns (plain data)."""
        return {**super().state_dict(), "actor_turns": self.actor_turns.clone()}

    @torch.no_grad()
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load :meth:`state_dict`'s ``state``."""
        super().load_state_dict(state)
        self.actor_turns = state["actor_turns"].clone()

    @torch.no_grad()
    def act_row(self, r: int, observation: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
        """Deterministic controls of row ``r``: each state's region's actor."""
        x = observation.to(self.u_low.dtype)
        n = self.n_actors
        params = [p[r * n : (r + 1) * n] for p in self.actor]
        return self.composite(params, x[None], region.reshape(1, -1, 1))[0]

    @torch.no_grad()
    def act_rows(
        self, rows: Sequence[int], observation: torch.Tensor, region: torch.Tensor
    ) -> torch.Tensor:
        """:meth:`act_row` of rows ``rows`` for one state each, in one stacked pass."""
        x = observation.to(self.u_low.dtype)[:, None]
        params = select(self.actor, self.actor_index(torch.tensor(list(rows))))
        return self.composite(params, x, region.reshape(-1, 1, 1))[:, 0]

    def stats_row(self, r: int) -> dict[str, dict[str, int]]:
        """Row ``r``: each region's actor's turns, and the critic's turns (steps),
        transitions, updates and skipped updates."""
        n = self.n_actors
        out = {
            name: {"turns": int(self.actor_turns[r * n + a])} for a, name in enumerate(self.groups)
        }
        out["critic"] = {k: int(v[r]) for k, v in self.counts.items()}
        return out

    def state_dicts_row(self, r: int) -> dict[str, dict[str, torch.Tensor]]:
        """Row ``r``: each region's actor (``<region>/actor``) and the centralised critic
        (``critic/critic0``), plain tensors with ``nn.Linear`` names."""

        n = self.n_actors
        out = {
            f"{name}/actor": linear_state(self.actor, r * n + a)
            for a, name in enumerate(self.groups)
        }
        out["critic/critic0"] = linear_state(self.critics[0], r)
        return out

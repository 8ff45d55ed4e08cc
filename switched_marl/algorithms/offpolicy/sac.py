"""SAC, SMASAC and ISAC on the row-native core: a tanh-squashed Gaussian actor, twin critics
and an entropy temperature per learner, over R stacked rows.

=========  ============  ===========  ==========================================
algorithm  ``agents``    transitions  learners
=========  ============  ===========  ==========================================
SAC        single        step         one over the whole state space
SMASAC     per_region    step         one per region, only the active one (switched)
ISAC       per_region    own_turn     independent per region (own turns, as IDDPG)
=========  ============  ===========  ==========================================

The actor's MLP outputs ``(loc, s)``; the pre-tanh Gaussian has standard deviation
``max(softplus(s + b) + 0.01, policy_scale_min)`` with ``b`` such that a zero ``s`` gives
``policy_scale_init`` (TorchRL's ``NormalParamExtractor("biased_softplus_...")``) and the
control is ``u = c + h tanh(z)`` on the control box (centre ``c``, half-range ``h``),
``log pi(u|x)`` that of TorchRL's ``TanhNormal`` (the Gaussian's, minus the tanh's and the
box's log-Jacobians). Evaluation acts with ``c + h tanh(loc)``.

One update of a learner (TorchRL's ``SACLoss``, v2, every loss on the parameters before
the step, then one step of each, as TorchRL's sota ``sac.py``):

- target ``y = r + discount (1 - terminated) (min_c Q'_c(x', a') - alpha log pi(a'|x'))``
  with ``a' ~ pi(.|x')`` from the online actor, the soft value capped at ``value_max``;
  no bootstrap past ``tf`` (the env terminates there), undiscounted by default;
- critic loss ``sum_c mean (Q_c(x, u) - y)^2`` (``loss_qvalue``);
- actor loss ``mean (alpha log pi(a|x) - min_c Q_c(x, a))``, ``a ~ pi(.|x)``
  reparameterised, the critics held fixed (``loss_actor``);
- temperature loss ``mean (-log alpha (log pi(a|x) + H))``, ``H = target_entropy dim(u)``
  (``loss_alpha``; no step with ``fixed_alpha``); then the soft update of the critics'
  targets (there is no target actor).

Randomness: each row's generator draws the initial weights (actor, then critics), the
exploration samples, the minibatch positions, then the target's and the actor loss's
reparameterisation noise, so a row of a stacked group is the run of its seed alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import torch
from torchrl.envs.utils import ExplorationType, exploration_type

from switched_marl.algorithms.base import AlgorithmConfig
from switched_marl.algorithms.offpolicy.core import RowActorCritic, _detached
from switched_marl.algorithms.offpolicy.sac_config import (
    SAC_ROW_FIELDS,
    ISACConfig,
    SACConfig,
    SMASACConfig,
)
from switched_marl.algorithms.offpolicy.stacked import (
    RowAdam,
    RowReplay,
    SoftUpdate,
    init_mlp,
    mlp_forward,
    row_randn,
    select,
)

__all__ = ["ISAC", "SAC", "SMASAC"]

#: the floor inside TorchRL's ``biased_softplus`` mapping (its ``min_val`` default)
_SOFTPLUS_FLOOR = 0.01
_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


class SAC(RowActorCritic):
    """SAC (Haarnoja et al. 2018): one learner over the whole state space (module
    docstring); SMASAC and ISAC are its per-region configurations."""

    config_class: ClassVar[type[AlgorithmConfig]] = SACConfig
    row_fields: ClassVar[tuple[str, ...]] = SAC_ROW_FIELDS

    # ---- building -----------------------------------------------------------------------
    def _build_learners(self, config: Any) -> None:
        gens, a, m = self.generators, self.A, self.m
        # the actor outputs (loc, s) per control; drawn before the critics (the core's order)
        self.actor = init_mlp([self.obs_dim, *config.actor_hidden, 2 * m], gens, a)
        self.critics = [
            init_mlp([self.obs_dim + m, *config.critic_hidden, 1], gens, a)
            for _ in range(config.critics)
        ]
        self.actor_target = []  # SAC v2 has no target actor
        self.critic_targets = [[p.clone() for p in c] for c in self.critics]
        self.actor_adam = RowAdam(self.actor)
        self.critic_adams = [RowAdam(c) for c in self.critics]
        self.soft_updates = [
            SoftUpdate(t, c, self.tau)
            for t, c in zip(self.critic_targets, self.critics, strict=True)
        ]
        o = self.obs_dim
        widths = {"obs": o, "action": m, "reward": 1, "next_obs": o, "live": 1, "region": 1}
        self.replay = RowReplay(self.L, config.buffer_size, widths)
        dtype = torch.get_default_dtype()
        per_row = {
            "alpha_init": [math.log(c.alpha_init) for c in self.configs],
            "target_entropy": [c.target_entropy * m for c in self.configs],
        }
        self.log_alpha = torch.tensor(per_row["alpha_init"], dtype=dtype).repeat_interleave(a)
        self.log_alpha = self.log_alpha.view(-1, 1)
        self.target_entropy = torch.tensor(per_row["target_entropy"], dtype=dtype)
        self.target_entropy = self.target_entropy.repeat_interleave(a).view(-1, 1, 1)
        self.alpha_adam = RowAdam([self.log_alpha])
        self.alpha_lr0 = torch.tensor([c.alpha_lr for c in self.configs], dtype=torch.float64)
        bias = config.policy_scale_init - _SOFTPLUS_FLOOR
        self.scale_bias = math.log(math.expm1(bias)) if bias < 20 else bias
        self.scale_min = config.policy_scale_min

    # ---- the policy -------------------------------------------------------------------
    def policy(
        self, params: list[torch.Tensor], obs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loc, scale)`` of each learner's pre-tanh Gaussian for ``obs (k, B, n+1)``."""
        out = mlp_forward(params, (obs - self.obs_loc) / self.obs_scale)
        loc, raw = out.chunk(2, -1)
        scale = _softplus(raw + self.scale_bias) + _SOFTPLUS_FLOOR
        return loc, scale.clamp_min(self.scale_min)

    def actor_forward(self, params: list[torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
        """The deterministic controls ``c + h tanh(loc)`` (evaluation's)."""
        loc, _ = self.policy(params, obs)
        return self.u_center + self.u_half * torch.tanh(loc)

    def squash(
        self, loc: torch.Tensor, scale: torch.Tensor, eps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The control ``c + h tanh(z)``, ``z = loc + scale eps``, and its log-density
        ``(k, B, 1)`` (TorchRL's ``TanhNormal.rsample_and_log_prob``)."""
        z = loc + scale * eps
        gauss = -0.5 * eps.pow(2) - scale.log() - _LOG_SQRT_2PI
        tanh_jacobian = 2.0 * (math.log(2.0) - z - _softplus(-2.0 * z))
        log_prob = (gauss - tanh_jacobian - self.u_half.log()).sum(-1, keepdim=True)
        return self.u_center + self.u_half * torch.tanh(z), log_prob

    def sample(
        self, params: list[torch.Tensor], obs: torch.Tensor, gens: Sequence[torch.Generator]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised controls and log-densities of each learner of ``params`` (one
        noise draw per learner from ``gens``)."""
        loc, scale = self.policy(params, obs)
        shape = loc.shape[1:]
        eps = torch.stack([torch.randn(shape, generator=g, dtype=loc.dtype) for g in gens])
        return self.squash(loc, scale, eps)

    @torch.no_grad()
    def collect(self, obs: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """Exploration controls ``(N, m)`` for ``N = R * copies`` env copies (row-major):
        a sample of each copy's active learner's policy (its mean under
        ``ExplorationType.DETERMINISTIC``); 0 for a stopped row."""
        copies = obs.shape[0] // self.R
        x = obs.to(self.u_low.dtype).reshape(self.R, copies, -1)
        loc, scale = self.policy(self.actor, x.repeat_interleave(self.A, 0))
        if self.A > 1:
            pick = active.reshape(self.R, 1, copies, 1).expand(self.R, 1, copies, self.m)
            loc = loc.reshape(self.R, self.A, copies, self.m).gather(1, pick)[:, 0]
            scale = scale.reshape(self.R, self.A, copies, self.m).gather(1, pick)[:, 0]
        u = self.u_center + self.u_half * torch.tanh(loc)
        if exploration_type() in (ExplorationType.RANDOM, None):
            live = [r for r in range(self.R) if self.live[r]]
            if live:
                eps = row_randn(self.generators, live, (copies, self.m), u.dtype)
                u[live] = self.squash(loc[live], scale[live], eps)[0]
        u[[r for r in range(self.R) if not self.live[r]]] = 0.0
        return torch.maximum(torch.minimum(u, self.u_high), self.u_low).reshape(-1, self.m)

    # ---- losses ---------------------------------------------------------------------------
    @torch.no_grad()
    def target(self, index: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """``y (k, B, 1)`` of the learners ``index``: reward plus the soft value at ``x'``
        of the learner's own networks (``bootstrap = "own"``) or of those of the region
        ``x'`` lies in (``"next_region"``)."""
        nxt, gens = batch["next_obs"], self._gens(index)
        if self.config.bootstrap == "own":
            value = self._soft_value(index, nxt, gens)
        else:
            rows = self.row_of[index]
            values = [self._soft_value(rows * self.A + a, nxt, gens) for a in range(self.A)]
            region = batch["region"].to(torch.int64)
            value = torch.stack(values, 0).gather(0, region[None]).squeeze(0)
        value = value.clamp(max=self.config.value_max)
        return batch["reward"] + batch["live"] * value

    def _soft_value(
        self, owner: torch.Tensor, nxt: torch.Tensor, gens: Sequence[torch.Generator]
    ) -> torch.Tensor:
        """``min_c Q'_c(x', a') - alpha log pi(a'|x')`` of the learners ``owner``."""
        action, log_prob = self.sample(select(self.actor, owner), nxt, gens)
        scale = self.value_scale.index_select(0, owner)
        qs = [
            self.critic_forward(select(t, owner), scale, nxt, action) for t in self.critic_targets
        ]
        alpha = self.log_alpha.index_select(0, owner).exp().view(-1, 1, 1)
        return _min(qs) - alpha * log_prob

    def losses(
        self,
        index: torch.Tensor,
        batch: dict[str, torch.Tensor],
        actor: list[torch.Tensor],
        critics: Sequence[list[torch.Tensor]],
        log_alpha: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """The three losses per learner ``index`` (shape ``(k,)`` each) on ``batch``:
        ``loss_qvalue``, ``loss_actor`` (the critics held fixed) and ``loss_alpha``, with
        the learners' parameters ``actor``, ``critics`` and ``log_alpha (k, 1)``."""
        gens = self._gens(index)
        y = self.target(index, batch)
        loss_qvalue = self.critic_loss(critics, index, batch, y)
        action, log_prob = self.sample(actor, batch["obs"], gens)
        scale = self.value_scale.index_select(0, index)
        qs = [
            self.critic_forward([p.detach() for p in c], scale, batch["obs"], action)
            for c in critics
        ]
        alpha = log_alpha.detach().exp().view(-1, 1, 1)
        loss_actor = (alpha * log_prob - _min(qs)).mean((1, 2))
        entropy_gap = log_prob.detach() + self.target_entropy.index_select(0, index)
        loss_alpha = (-log_alpha.view(-1, 1, 1) * entropy_gap).mean((1, 2))
        return {"loss_qvalue": loss_qvalue, "loss_actor": loss_actor, "loss_alpha": loss_alpha}

    # ---- one update -----------------------------------------------------------------------
    def update(self, due: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """One update of the learners ``due`` (None: all): the losses per learner updated
        (``loss_value`` is the critics' loss, the core's name for it)."""
        index = torch.arange(self.L) if due is None else due
        batch = self.replay.sample(index, self.config.batch_size, self._gens(index))
        actor = [p.requires_grad_() for p in _detached(self.actor, due)]
        critics = [[p.requires_grad_() for p in _detached(c, due)] for c in self.critics]
        (log_alpha,) = (p.requires_grad_() for p in _detached([self.log_alpha], due))
        out = self.losses(index, batch, actor, critics, log_alpha)
        leaves = [*actor, *(p for c in critics for p in c), log_alpha]
        total = out["loss_qvalue"].sum() + out["loss_actor"].sum() + out["loss_alpha"].sum()
        grads = list(torch.autograd.grad(total, leaves))
        ok = torch.ones(index.numel(), dtype=torch.bool)
        for key in ("loss_qvalue", "loss_actor", "loss_alpha"):
            ok &= self._check(index, out[key].detach(), key.replace("loss_", "") + " loss")
        out = {k: v.detach()[ok] for k, v in out.items()}
        if not bool(ok.all()):
            due = index = index[ok]
            grads = [g[ok] for g in grads]
            if index.numel() == 0:
                return {"loss_value": out["loss_qvalue"]}
        n = len(self.actor)
        rates = {
            "actor": self.actor_lr0 * self.lr_factor,
            "critic": self.critic_lr0 * self.lr_factor,
            "alpha": self.alpha_lr0 * self.lr_factor,
        }
        lr = {k: v.repeat_interleave(self.A) for k, v in rates.items()}
        self.actor_adam.step(grads[:n], lr["actor"], due)
        width = len(self.critics[0])
        for c, adam in enumerate(self.critic_adams):
            adam.step(grads[n + c * width : n + (c + 1) * width], lr["critic"], due)
        if not self.config.fixed_alpha:
            self.alpha_adam.step(grads[-1:], lr["alpha"], due)
        for updater in self.soft_updates:
            updater.step(due)
        self.counts["updates"].index_add_(0, index, torch.ones_like(index))
        self.critic_updates.index_add_(0, index, torch.ones_like(index))
        return {
            "loss_value": out["loss_qvalue"],
            "loss_actor": out["loss_actor"],
            "loss_alpha": out["loss_alpha"],
        }

    # ---- state ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The core's training state plus each learner's temperature and its Adam state."""
        return {
            **super().state_dict(),
            "log_alpha": self.log_alpha.clone(),
            "alpha_adam": self.alpha_adam.state_dict(),
        }

    @torch.no_grad()
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load :meth:`state_dict`'s ``state``."""
        super().load_state_dict(state)
        self.log_alpha.copy_(state["log_alpha"])
        self.alpha_adam.load_state_dict(state["alpha_adam"])

    def alpha_row(self, r: int) -> list[float]:
        """The entropy temperature of each learner of row ``r``."""
        return self.log_alpha[r * self.A : (r + 1) * self.A, 0].exp().tolist()


def _softplus(x: torch.Tensor) -> torch.Tensor:
    """``log(1 + exp(x))``, written out: torch's vectorised ``softplus`` rounds differently
    from its scalar tail, so its value for one learner would depend on how many learners
    share the tensor (and a stacked row would drift from its run alone)."""
    return torch.log1p(torch.exp(-x.abs())) + x.clamp_min(0)


def _min(qs: list[torch.Tensor]) -> torch.Tensor:
    """The smallest of one or two critics' values."""
    return qs[0] if len(qs) == 1 else torch.minimum(qs[0], qs[1])


class SMASAC(SAC):
    """SMASAC: one SAC learner per region; only the active region's acts and learns."""

    config_class = SMASACConfig


class ISAC(SAC):
    """ISAC: independent per-region SAC learners over their own turns."""

    config_class = ISACConfig

"""Collection policies over the rows of a lockstep group: each row's own exploration
policy with its generator state swapped in (:class:`LockstepPolicy`), or all rows' actors
in one stacked call with each row's noise drawn as its own policy draws it
(:class:`BatchedActing`)."""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import OrnsteinUhlenbeckProcessModule

from switched_marl.algorithms.ddpg import ActiveGroupPolicy, StackedGroupPolicy
from switched_marl.training.rowwise import to_rowwise

if TYPE_CHECKING:
    from switched_marl.training.lockstep import LockstepEngine

__all__ = ["BatchedActing", "LockstepPolicy"]


class LockstepPolicy(TensorDictModuleBase):
    """Collection policy over the S env copies: seed s's own exploration policy on copy s.

    For each running seed: its actor refreshed from the stacked parameters, its generator
    state swapped in, then its ``DDPGCore.exploration_policy`` on its copy's observation
    (so actions and noise are the row's own run's, bitwise). Stopped seeds get zero actions.
    Until :attr:`armed` (the Collector calls its policy while it is built) the seeds'
    policies run without their generator states.
    """

    def __init__(self, trainer: LockstepEngine) -> None:
        super().__init__()
        self.__dict__["_trainer"] = trainer  # not a submodule
        first = trainer.policies[0]
        #: entries a policy carries from step to step (e.g. the OU noise state): optional
        #: inputs, absent before the first step
        self.state_keys = list(getattr(first, "state_keys", []))
        self.in_keys = list(first.in_keys) + self.state_keys
        self.out_keys = [k for k in first.out_keys if isinstance(k, tuple) and k[-1] == "action"]
        self.out_keys += self.state_keys
        self.armed = False

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write every group's ``(group, "action")`` for every env copy."""
        tr = self._trainer
        if self.armed and tr.batched_policy is not None:
            return tr.batched_policy(tensordict)
        n_seeds = len(tr.seeds)
        outs: list[TensorDictBase | None] = [None] * n_seeds
        sub = tensordict.select(*self.in_keys, strict=False)
        if tr.copies > 1:  # seed s's block of env copies, as its own batched env's
            sub = sub.reshape(n_seeds, tr.copies)
        if not self.armed:
            # While the Collector is built (torch's generator is restored afterwards): the
            # same modules, so the Collector sizes its buffers with the same dtypes.
            for s in range(n_seeds):
                outs[s] = tr.policies[s](sub[s])
        else:
            for s in tr.running():
                torch.set_rng_state(tr.rng[s])
                outs[s] = tr.policies[s](sub[s])
                tr.rng[s] = torch.get_rng_state()
        # one group per region: (..., 1, m) each; stacked: (..., N, m)
        unit = (len(tr.groups) if tr.layout.is_stacked else 1, tr.system.control_dim)
        seed_dims = len(sub.shape) - 1  # a seed's own batch dims (its env copies)
        for key in self.out_keys:
            live = [o.get(key) for o in outs if o is not None]
            if not live and key in self.state_keys:
                continue
            zero = (
                live[0].new_zeros(live[0].shape)
                if live
                else torch.zeros(*sub.shape[1:], *unit, dtype=torch.float32)
            )
            value = torch.stack([zero if o is None else o.get(key) for o in outs])
            tensordict.set(key, value.reshape(*tensordict.shape, *value.shape[1 + seed_dims :]))
        return tensordict


class BatchedActing:
    """All running seeds' exploration policies in one stacked actor forward.

    Replaces the per-seed calls of :class:`LockstepPolicy` where every seed's policy is
    an :class:`~switched_marl.algorithms.ddpg.ActiveGroupPolicy` (one group per region)
    or a :class:`~switched_marl.algorithms.ddpg.StackedGroupPolicy` with Gaussian noise
    (stacked layout), computing only the active agents' actions (``policy_groups =
    "active"``, the default): the actors of every (seed, region) run as one call over their
    stacked parameter rows (the rows the learners update, so no copy; a row-wise copy of
    the actor, :func:`to_rowwise`, or ``torch.vmap`` with ``loss="vmap"``). Then
    each running seed, with its generator state swapped in, draws its noise as its plain
    policy does, through the same TorchRL ``AdditiveGaussianModule._add_noise`` (the same
    ``torch.normal`` draw and spec projection): per group, in order, an inactive group's
    draw discarded and its action zero (``ActiveGroupPolicy``), or one draw over the
    seed's whole ``(copies, N, m)`` action whose inactive agents' columns are zero
    (``StackedGroupPolicy``). So the random streams are the rows' own runs' draw for draw;
    the actions differ from it only by the rounding of batched against single matrix
    products.
    """

    def __init__(
        self, trainer: LockstepEngine, actor_rows: TensorDictBase, per_region: bool
    ) -> None:
        self.tr = trainer
        self.per_region = per_region
        self.rows = actor_rows  # (learners,) actor parameters, one row per learner
        template = trainer.cores[0].actors[0]
        self.policies = trainer.policies
        if trainer.loss_impl == "rowwise":  # as the loss: one call over the rows
            rowwise = copy.deepcopy(template)
            if to_rowwise([rowwise]):

                def act_rows(params: TensorDictBase, obs: torch.Tensor) -> torch.Tensor:
                    with params.to_module(rowwise):
                        return rowwise.module(obs)

                self._act = act_rows
                return

        def act(params: TensorDictBase, obs: torch.Tensor) -> torch.Tensor:
            with params.to_module(template):
                return template.module(obs)

        self._act = torch.vmap(act, (0, 0))

    @staticmethod
    def applies(trainer: LockstepEngine) -> bool:
        """Whether every row's policy declares a stacked form this class reproduces
        (:class:`~switched_marl.algorithms.ddpg.policies.CollectionPolicy`)."""
        return all(getattr(p, "batched", lambda: False)() for p in trainer.policies)

    def _inputs(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Observations ``(S * E, G, 1, dim)`` and masks ``(S * E, G, 1)`` of any layout."""
        tr = self.tr
        if tr.layout.is_stacked:
            group = tr.layout.groups[0]
            obs = tensordict.get((group, "observation")).unsqueeze(-2)
            return obs, tensordict.get((group, "mask")).unsqueeze(-1)
        obs = torch.stack([tensordict.get((g, "observation")) for g in tr.groups], 1)
        return obs, torch.stack([tensordict.get((g, "mask")) for g in tr.groups], 1)

    @torch.no_grad()
    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the action entries of every env copy."""
        tr = self.tr
        groups, n_seeds, copies = tr.groups, len(tr.seeds), tr.copies
        n_groups = len(groups)
        obs, mask = self._inputs(tensordict)
        # (S * E, G, 1, dim) -> per seed and group: its E copies
        obs = obs.reshape(n_seeds, copies, n_groups, *obs.shape[2:]).transpose(1, 2)
        active = mask.reshape(n_seeds, copies, n_groups, -1).any(-1).any(1)
        if self.per_region:  # row s * G + g acts for group g of seed s
            flat = obs.reshape(n_seeds * n_groups, -1, obs.shape[-1])
        else:  # row s acts for every group of seed s
            flat = obs.reshape(n_seeds, -1, obs.shape[-1])
        out = self._act(self.rows, flat)
        unit = (copies, 1) if copies > 1 else (1,)  # the plain env's shape per group
        out = out.reshape(n_seeds, n_groups, *unit, out.shape[-1])
        actions = torch.zeros_like(out)
        flags = active.tolist()
        for s in tr.running():
            policy = self.policies[s]
            torch.set_rng_state(tr.rng[s])
            if policy.batched_form == "stacked":
                actions[s] = self._stacked_noise(policy, out[s], active[s], tensordict, s)
            else:
                self._group_noise(policy, out[s], flags[s], actions[s])
            tr.rng[s] = torch.get_rng_state()
        # (S, G, [E,] 1, m) -> (S * E, G, m)
        actions = actions.reshape(n_seeds, n_groups, copies, -1).transpose(1, 2)
        if tr.layout.is_stacked:
            tensordict.set(
                (tr.layout.groups[0], "action"), actions.reshape(n_seeds * copies, n_groups, -1)
            )
            return tensordict
        for gi, g in enumerate(groups):
            tensordict.set((g, "action"), actions[:, :, gi].reshape(n_seeds * copies, 1, -1))
        return tensordict

    @staticmethod
    def _group_noise(
        policy: ActiveGroupPolicy, out: torch.Tensor, active: list[bool], actions: torch.Tensor
    ) -> None:
        """``ActiveGroupPolicy.forward``'s draws on one seed's ``(G, [E,] 1, m)`` actions."""
        for gi, noise in enumerate(policy.noise):
            if active[gi]:
                a = out[gi]
                actions[gi] = a if noise is None else noise._add_noise(a)
            elif noise is not None:  # the discarded draw of ActiveGroupPolicy
                shape = out[gi].shape
                torch.normal(
                    mean=noise.mean.expand(shape).to(out.dtype),
                    std=noise.std.expand(shape).to(out.dtype),
                )

    def _stacked_noise(
        self,
        policy: StackedGroupPolicy,
        out: torch.Tensor,
        active: torch.Tensor,
        tensordict: TensorDictBase,
        s: int,
    ) -> torch.Tensor:
        """``StackedGroupPolicy.forward``'s noise on seed ``s``'s ``(G, [E,] 1, m)`` actions.

        Gaussian: ``AdditiveGaussianModule._add_noise`` on the seed's plain action. OU:
        the seed's own ``OrnsteinUhlenbeckProcessModule`` on a TensorDict of its plain
        env's shape holding its action, ``is_init`` and its rows of the process state
        (carried in ``tensordict`` from step to step, as in the row's own run), which are
        written back.
        """
        shape = out.shape
        a = torch.where(active.view(-1, *[1] * (out.ndim - 1)), out, 0.0)
        # the plain env's (E, N, m) or (N, m) action
        plain = a.squeeze(-2).transpose(0, 1) if out.ndim == 4 else a.squeeze(-2)
        noise = policy.noise
        if isinstance(noise, OrnsteinUhlenbeckProcessModule):
            plain = self._ou_step(policy, plain, tensordict, s)
        elif noise is not None:
            plain = noise._add_noise(plain)
        back = plain.transpose(0, 1) if out.ndim == 4 else plain
        return back.reshape(shape)

    def _ou_step(
        self, policy: StackedGroupPolicy, plain: torch.Tensor, tensordict: TensorDictBase, s: int
    ) -> torch.Tensor:
        """One OU step of seed ``s`` (see :meth:`_stacked_noise`); the noisy action."""
        tr, noise = self.tr, policy.noise
        copies = tr.copies
        rows = slice(s * copies, (s + 1) * copies)
        batch = (copies,) if copies > 1 else ()

        def own(key: Any) -> torch.Tensor:
            value = tensordict.get(key)[rows]
            return value.reshape(*batch, *value.shape[1:])

        entries: dict[Any, torch.Tensor] = {noise.is_init_key: own(noise.is_init_key)}
        for key in policy.state_keys:
            if key in tensordict:
                entries[key] = own(key)
        sub = TensorDict(entries, batch_size=batch)
        # the group keeps its agent dimension, as the plain env's (the OU steps count has
        # the group's batch shape)
        sub.set(policy.group, TensorDict({"action": plain}, batch_size=plain.shape[:-1]))
        noise(sub)
        for key in policy.state_keys:
            value = sub.get(key)
            if key not in tensordict:
                full = value.new_zeros(len(tr.seeds) * copies, *value.shape[len(batch) :])
                tensordict.set(key, full)
            tensordict.get(key)[rows] = value.reshape(copies, *value.shape[len(batch) :])
        return sub.get((policy.group, "action"))

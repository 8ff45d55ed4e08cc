"""Lockstep training: the seeds of one (env, algorithm) side by side in one process.

:func:`train_lockstep` trains S seeds of a DDPG-core configuration (DDPG, SMADDPG, IDDPG)
at once and returns, per seed, what :func:`~switched_marl.algorithms.runner.train`
returns for that seed alone (same summary, curve and evaluations, by the same evaluation
code). What is shared, and what is kept per seed:

- **Env**: one native batched env with S copies; copy s belongs to seed s. With
  ``random_x0`` each copy draws its start states from its own generator, seeded like the
  seed's own env (:class:`SeedCopiesEnv`). One TorchRL ``Collector`` steps all copies.
- **Learners**: one :class:`~switched_marl.algorithms.ddpg.DDPGCore` per seed, built
  exactly as the plain path builds it (torch seeded, then the constructor), so
  initialisation is the plain path's.
- **Acting**: each running seed's own ``DDPGCore.exploration_policy`` on its env copy,
  with its generator state swapped in: actions and exploration noise are the plain
  path's, bitwise.
- **Random streams**: each seed keeps its own torch generator state, swapped in around
  its draws in the plain path's order: construction, the draws the plain path's
  ``Collector`` makes when it is built, each step's exploration noise, each update's
  replay indices (``torch.randint``, as TorchRL's ``RandomSampler``).
- **Parameters**: every learner's tensors (actor, critic, both targets, input maps) are
  stacked into one TensorDict over the learners (``TensorDict.from_modules``), and each
  seed's own modules are made views of their rows (:func:`_alias_rows`), so acting,
  ``next_region`` targets, evaluation and the returned state dicts see every update
  without a copy.
- **Update, one learner per seed** (DDPG; ``agents = "single"``, ``transitions =
  "step"``): one call of TorchRL's ``DDPGLoss`` over all rows (the stacked parameters
  swapped with ``to_module`` into a row-wise copy of the loss module, whose linear layers
  are batched products, :func:`_batched_loss`; or ``torch.vmap`` of the loss, the
  fallback; the loss keeps its finite-horizon target,
  :class:`~switched_marl.algorithms.ddpg.FiniteHorizonTarget`), one backward, one
  Adam step per network over the stacked tensors (elementwise: every seed's slice gets
  its own Adam update, and all seeds update at every step), one ``torch._foreach_lerp_``
  for the soft targets. Replay: one stacked ring buffer (:class:`StackedReplay`,
  TorchRL's ``RoundRobinWriter`` / ``RandomSampler`` semantics per seed).
- **Update, per-region learners** (SMADDPG, IDDPG): the S x N learners are rows
  ``s * N + i``. One :class:`~switched_marl.algorithms.transitions.TransitionBuilder`
  over the S env copies builds the transitions (the builder is per env copy, so each
  seed's are its own builder's), each goes to its learner's row of a
  :class:`StackedReplay`. Each step's updates run in rounds, round r holding the r-th
  update of every seed in the plain order (``DDPGCore.planned_updates``; at most one
  learner per seed per round, so in the paper's regime one round per step: each seed's
  active learner); the round's rows are gathered, one stacked ``DDPGLoss`` forward and
  backward serves them, then torch's Adam (``torch.optim.adam.adam``) steps the views of
  those rows only, each with its own step count, and one foreach lerp moves their
  targets. Learners that do not act do not update and their Adam state does not move, as
  the paper's Algorithm 1 requires.
- **Adam**: fused by default (``train_lockstep``'s ``adam``).

Same results: acting, storing and sampling are bitwise those of the plain path; the
stacked loss runs batched matrix products instead of single ones, which round differently
(~1e-7 relative in float32), fused Adam rounds differently from foreach by about an ulp,
and the closed training loop amplifies rounding (see ``DDPGConfig.adam_impl``). So the
same seed gives the same run to floating-point tolerance:
``tests/test_train_throughput.py`` runs both paths in float64 over a few hundred updates
and compares every parameter of every learner.

Scope (:func:`lockstep_unsupported` says why a configuration is not supported):
DDPG-core configurations (either bootstrap; with ``"next_region"`` each learner's
targets, which read the seed's other learners, are computed by its own
``FiniteHorizonTarget`` before the stacked loss), any ``num_envs`` (copies per seed),
the native backend, and algorithm classes that do not override the core's learning
methods. A seed that stops
early (``nan_loss``, ``diverged``) is finished and evaluated at that point, as in the
plain path; its slot then idles (zero actions, ignored updates) while the other seeds go
on. An error raised by the env or the loss ends every running seed of the group with
``env_error``.
"""

from __future__ import annotations

import copy
import random
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch.optim.adam import adam as torch_adam
from torchrl.modules import AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule

from switched_marl.algorithms.ddpg import (
    ADAM_IMPLS,
    ActiveGroupPolicy,
    DDPGConfig,
    DDPGCore,
    StackedGroupPolicy,
)
from switched_marl.algorithms.evaluation import Evaluation, evaluate, evaluate_last_iterate
from switched_marl.algorithms.presets import resolve
from switched_marl.algorithms.runner import (
    TrainResult,
    curve_row,
    make_env,
    next_observations,
    resolve_algorithm,
    run_summary,
    training_numerics,
    with_env_transforms,
    write_outputs,
)
from switched_marl.algorithms.transitions import (
    EnvLayout,
    TransitionBuilder,
    read_steps,
    step_keys,
)
from switched_marl.catalogue import load_system
from switched_marl.envs.torchrl_env import SwitchedTorchEnv

__all__ = [
    "SeedCopiesEnv",
    "StackedReplay",
    "lockstep_unsupported",
    "supports_lockstep",
    "train_lockstep",
]

#: DDPGCore methods a lockstep-trained class must not override (the lockstep trainer
#: replaces them by their batched equivalents).
_CORE_METHODS = (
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


def lockstep_unsupported(
    cls: Any, config: Any, train_cfg: Any, backend: str = "native"
) -> str | None:
    """Why ``cls`` with ``config`` cannot train in lockstep, or None if it can."""
    if not (isinstance(cls, type) and issubclass(cls, DDPGCore)):
        return f"{getattr(cls, '__name__', cls)!r} is not a DDPGCore algorithm"
    for method in _CORE_METHODS:
        if getattr(cls, method) is not getattr(DDPGCore, method):
            return f"{cls.__name__} overrides DDPGCore.{method}"
    if not isinstance(config, DDPGConfig):
        return f"config is a {type(config).__name__}, not a DDPGConfig"
    if backend != "native":
        return f"backend={backend!r}: lockstep needs the native batched env"
    return None


def supports_lockstep(
    algo: str | type,
    env_id: str,
    *,
    preset: str | Path | None = "auto",
    overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
    backend: str = "native",
) -> bool:
    """Whether :func:`train_lockstep` accepts this run configuration."""
    cls, _, preset = resolve_algorithm(algo, preset)
    config, train_cfg = resolve(cls.config_class, env_id, preset, overrides, train_overrides)
    return lockstep_unsupported(cls, config, train_cfg, backend) is None


class SeedCopiesEnv(SwitchedTorchEnv):
    """The native env with ``copies`` env copies per seed (copies ``s * copies`` to
    ``(s + 1) * copies - 1`` are seed ``s``'s), each seed's with its own start-state stream.

    With ``random_x0`` the copies of seed ``s`` draw their start states from a generator
    seeded with ``s``, one ``(copies, n)`` draw per reset, exactly as the seed's own env
    (``make_env(..., batch_size=(copies,), seed=s)``, unbatched for one copy) draws them;
    otherwise it is the plain batched env.
    """

    def __init__(
        self,
        env: Any,
        seeds: Sequence[int],
        random_x0: bool = False,
        copies: int = 1,
        group_map: str = "one_group_per_agent",
    ) -> None:
        if copies < 1:
            raise ValueError(f"copies must be >= 1, got {copies!r}")
        super().__init__(
            env, batch_size=(len(seeds) * copies,), random_x0=random_x0, group_map=group_map
        )
        self.copies = copies
        self.copy_rngs = [torch.Generator().manual_seed(int(s)) for s in seeds]

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        given = tensordict is not None and kwargs.get("set_state")
        if not self.random_x0 or (given and tensordict.get("state", None) is not None):
            return super()._reset(tensordict, **kwargs)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        n_seeds, c = len(self.copy_rngs), self.copies
        flags = [True] * n_seeds if mask is None else mask.reshape(n_seeds, c).any(1).tolist()
        n = self.system.state_dim
        rows = [
            torch.rand((c, n), generator=rng, dtype=torch.float64)
            if flag
            else torch.zeros((c, n), dtype=torch.float64)  # not reset: TorchRL keeps it
            for rng, flag in zip(self.copy_rngs, flags, strict=True)
        ]
        x = self._x0_low + self._x0_span * torch.cat(rows).to(self.device)
        k = torch.zeros(x.shape[0], dtype=torch.int64, device=self.device)
        done = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        return self._build(x, k, self.sim.region(x), done, None)


class StackedReplay:
    """R replay buffers in one ``(R, capacity)`` TensorDict, written and sampled together.

    Row ``r`` is one learner's buffer (a seed's, or one region learner of a seed), with the
    semantics of ``TensorDictReplayBuffer(LazyTensorStorage(capacity))``: a round-robin
    write cursor, ``len = min(written, capacity)``, and uniform indices ``torch.randint(0,
    len, (batch_size,))`` from torch's generator (TorchRL's ``RandomSampler``; the caller
    swaps in the seed's generator state). The storage is allocated uninitialised, like
    ``LazyTensorStorage``'s: slots that were never written are never sampled, and untouched
    memory pages stay virtual.
    """

    def __init__(self, n_rows: int, capacity: int) -> None:
        if n_rows < 1 or capacity < 1:
            raise ValueError(f"n_rows and capacity must be >= 1, got {n_rows}, {capacity}")
        self.n_rows, self.capacity = n_rows, capacity
        self.data: TensorDictBase | None = None
        self.cursor = torch.zeros(n_rows, dtype=torch.int64)
        self.lengths = [0] * n_rows
        self._rows: torch.Tensor | None = None

    def length(self, row: int) -> int:
        """How many transitions row ``row`` holds."""
        return self.lengths[row]

    def extend(self, td: TensorDictBase) -> None:
        """Append ``td`` of shape ``(R, F)``: F transitions to every row."""
        r, f = td.shape
        if r != self.n_rows:
            raise ValueError(f"expected {self.n_rows} rows in dim 0, got shape {td.shape}")
        self.add(torch.arange(r).repeat_interleave(f), td.reshape(r * f))

    def add(self, rows: torch.Tensor, td: TensorDictBase) -> None:
        """Append transition ``td[m]`` to row ``rows[m]``, in order (``td`` of shape (M,))."""
        if td.ndim != 1 or rows.shape != td.shape:
            raise ValueError(f"rows {tuple(rows.shape)} and td {tuple(td.shape)} must be (M,)")
        if self.data is None:
            cap, n = self.capacity, self.n_rows
            self.data = td[0].apply(lambda t: t.new_empty((n, cap, *t.shape)), batch_size=[n, cap])
        counts = torch.bincount(rows, minlength=self.n_rows)
        if int(counts.max()) > self.capacity:
            raise ValueError(f"more than capacity={self.capacity} transitions for one row")
        # rank of each transition among those of its row, in order
        order = torch.argsort(rows, stable=True)
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.empty_like(rows)
        rank[order] = torch.arange(rows.numel()) - starts[rows[order]]
        self.data[rows, (self.cursor[rows] + rank) % self.capacity] = td
        self.cursor = (self.cursor + counts) % self.capacity
        for row, c in enumerate(counts.tolist()):
            if c:
                self.lengths[row] = min(self.lengths[row] + c, self.capacity)

    def draw(self, row: int, batch_size: int) -> torch.Tensor:
        """Sample indices for row ``row``, from torch's (swapped-in) generator."""
        return torch.randint(0, self.lengths[row], (batch_size,))

    def gather(self, index: torch.Tensor, rows: torch.Tensor | None = None) -> TensorDictBase:
        """The transitions at ``index`` ``(L, B)``: row ``l`` of the result from buffer row
        ``rows[l]`` (default: every row, in order)."""
        if self.data is None:
            raise RuntimeError("StackedReplay.gather before any add")
        if rows is not None:
            return self.data[rows[:, None].expand(index.shape), index]
        if self._rows is None or self._rows.shape != index.shape:
            self._rows = torch.arange(self.n_rows)[:, None].expand(index.shape)
        return self.data[self._rows, index]


class _LockstepPolicy(TensorDictModuleBase):
    """Collection policy over the S env copies: seed s's own exploration policy on copy s.

    For each running seed: its actor refreshed from the stacked parameters, its generator
    state swapped in, then its ``DDPGCore.exploration_policy`` on its copy's observation
    (so actions and noise are the plain path's, bitwise). Stopped seeds get zero actions.
    Until :attr:`armed` (the Collector calls its policy while it is built) the seeds'
    policies run without their generator states.
    """

    def __init__(self, trainer: _Lockstep) -> None:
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


class _BatchedActing:
    """All running seeds' exploration policies in one stacked actor forward.

    Replaces the per-seed calls of :class:`_LockstepPolicy` where every seed's policy is
    an :class:`~switched_marl.algorithms.ddpg.ActiveGroupPolicy` (one group per region)
    or a :class:`~switched_marl.algorithms.ddpg.StackedGroupPolicy` with Gaussian noise
    (stacked layout), computing only the active agents' actions (``policy_groups =
    "active"``, the default): the actors of every (seed, region) run as one call over their
    stacked parameter rows (the rows the learners update, so no copy; a row-wise copy of
    the actor, :func:`_to_rowwise`, or ``torch.vmap`` with ``loss="vmap"``). Then
    each running seed, with its generator state swapped in, draws its noise as its plain
    policy does, through the same TorchRL ``AdditiveGaussianModule._add_noise`` (the same
    ``torch.normal`` draw and spec projection): per group, in order, an inactive group's
    draw discarded and its action zero (``ActiveGroupPolicy``), or one draw over the
    seed's whole ``(copies, N, m)`` action whose inactive agents' columns are zero
    (``StackedGroupPolicy``). So the random streams are the plain path's draw for draw;
    the actions differ from it only by the rounding of batched against single matrix
    products.
    """

    def __init__(self, trainer: _Lockstep, actor_rows: TensorDictBase, per_region: bool) -> None:
        self.tr = trainer
        self.per_region = per_region
        self.rows = actor_rows  # (learners,) actor parameters, one row per learner
        template = trainer.cores[0].actors[0]
        self.policies = trainer.policies
        if trainer.loss_impl == "rowwise":  # as the loss: one call over the rows
            rowwise = copy.deepcopy(template)
            if _to_rowwise([rowwise]):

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
    def applies(trainer: _Lockstep) -> bool:
        """Whether every seed's policy is one this class reproduces (class docstring)."""
        for p in trainer.policies:
            if type(p) is ActiveGroupPolicy:
                continue
            stacked_ok = (
                type(p) is StackedGroupPolicy
                and p.active_only
                and (
                    p.noise is None
                    or type(p.noise) in (AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule)
                )
            )
            if not stacked_ok:
                return False
        return True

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
            if type(policy) is StackedGroupPolicy:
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
        (carried in ``tensordict`` from step to step, as on the plain path), which are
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


class _Seed:
    """Per-seed bookkeeping of a lockstep run (what ``runner._run`` keeps in locals)."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.status, self.message = "running", ""
        self.curve: list[dict[str, Any]] = []
        self.returns: list[float] = []
        self.result: TrainResult | None = None
        #: the last iterate's latest evaluation (averaged policies only)
        self.last: Evaluation | None = None


class _GivenTarget:
    """A ``DDPGLoss`` value estimator returning the targets stored in the sample under
    ``"given_target"`` (computed beforehand by the learner's own
    :class:`~switched_marl.algorithms.ddpg.FiniteHorizonTarget`)."""

    def set_keys(self, **kwargs: Any) -> None:
        """Accepted for ``DDPGLoss``'s key forwarding."""

    def value_estimate(self, tensordict: TensorDictBase, **kwargs: Any) -> torch.Tensor:
        """The stored targets, shape ``(B, 1)``."""
        return tensordict.get("given_target")


def _vmapped_loss(template: Any, terms: Sequence[str], given_target: bool = False) -> Any:
    """``vmap`` over ``(params, sample)`` of the loss module ``template``'s total loss.

    ``given_target``: the targets come with the sample (:class:`_GivenTarget`) instead of
    from the template's own value estimator.
    """
    estimator = _GivenTarget() if given_target else None

    def total_loss(params: TensorDictBase, sample: TensorDictBase) -> torch.Tensor:
        # DDPGLoss caches views of its parameters (detached critic, target params):
        # cleared so that the swapped-in parameters are the ones used.
        own = template.value_estimator
        try:
            if estimator is not None:
                template.value_estimator = estimator
            with params.to_module(template):
                template.__dict__.pop("_cache", None)
                out = template(sample)
                return sum(out[k] for k in terms)
        finally:
            template.value_estimator = own
            template.__dict__.pop("_cache", None)

    return torch.vmap(total_loss, (0, 0))


class _RowLinear(nn.Module):
    """``nn.Linear`` over stacked rows: ``x`` of shape ``(R, B, in)``, ``weight`` and
    ``bias`` of shapes ``(R, out, in)`` and ``(R, out)`` (swapped in with ``to_module``).

    The same products as ``torch.vmap`` of ``nn.Linear`` (``bmm`` with the transposed
    weight, then the bias), without vmap's per-operation batching."""

    def __init__(self, linear: nn.Linear) -> None:
        super().__init__()
        self.weight = linear.weight
        self.bias = linear.bias

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x @ weight^T + bias`` per row."""
        out = torch.bmm(x, self.weight.transpose(-1, -2))
        return out if self.bias is None else out + self.bias.unsqueeze(-2)


class _RowBuffers:
    """Mixin for a buffer-only module (:class:`~switched_marl.algorithms.networks.Affine`,
    :class:`~switched_marl.algorithms.networks.ScaledTanh`) over stacked rows: its
    ``(R, d)`` buffers are broadcast over the batch of ``(R, B, d)`` inputs, by the
    module's own ``forward`` (the buffer names, so the stacked keys, stay the same)."""

    _buffers: dict[str, torch.Tensor | None]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The module's own ``forward`` with every buffer given a batch axis."""
        saved = dict(self._buffers)
        try:
            for name, value in saved.items():
                if value is not None:
                    self._buffers[name] = value.unsqueeze(-2)
            return super().forward(x)  # type: ignore[misc]
        finally:
            self._buffers.update(saved)


#: Modules without parameters or buffers that act elementwise on the last axis (or not at
#: all): the same on ``(R, B, d)`` inputs as on each row's ``(B, d)``.
_ROWWISE = (nn.Identity, nn.ReLU, nn.ELU, nn.SiLU, nn.Tanh, nn.Softplus)


def _rowwise_copy(template: Any) -> Any | None:
    """A copy of the loss module ``template`` whose networks run on stacked rows
    (:func:`_to_rowwise`), or None when a submodule is not one known to be row-safe (the
    caller then uses :func:`_vmapped_loss`)."""

    estimator = template.value_estimator
    try:
        template.value_estimator = None
        clone = copy.deepcopy(template)
    finally:
        template.value_estimator = estimator
    # DDPGLoss keeps its networks outside its registered submodules (in __dict__)
    nets = [v for v in vars(clone).values() if isinstance(v, nn.Module)]
    return clone if _to_rowwise(nets) else None


def _to_rowwise(nets: Sequence[nn.Module]) -> bool:
    """Make the modules ``nets`` run on stacked rows, in place: each ``nn.Linear`` becomes a
    :class:`_RowLinear`, each :class:`~switched_marl.algorithms.networks.Affine` and
    :class:`~switched_marl.algorithms.networks.ScaledTanh` gets the :class:`_RowBuffers`
    mixin (the parameter and buffer names stay, so ``to_module`` of the stacked rows
    fits). False when some module is not one known to be row-safe."""
    from switched_marl.algorithms.networks import Affine, Critic, ScaledTanh

    for net in nets:
        for module in list(net.modules()):
            for name, child in list(module._modules.items()):
                if type(child) is nn.Linear:
                    module._modules[name] = _RowLinear(child)
                elif type(child) in (Affine, ScaledTanh):
                    cls = type(child)
                    child.__class__ = type(f"Row{cls.__name__}", (_RowBuffers, cls), {})
    # exact classes: a subclass may compute something else in its own forward
    known = (_RowLinear, Critic, nn.Sequential, nn.ModuleList, *_ROWWISE, *_wrappers())
    for net in nets:
        for module in net.modules():
            if not (type(module) in known or isinstance(module, _RowBuffers)):
                return False
    return True


def _wrappers() -> tuple[type, ...]:
    """TorchRL / tensordict classes that only route keys to the modules they hold, and
    TorchRL's ``MLP`` (a ``Sequential`` of linear layers and activations)."""
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.modules import MLP, Actor, ActorCriticWrapper, ValueOperator

    return (TensorDictModule, TensorDictSequential, ActorCriticWrapper, Actor, ValueOperator, MLP)


def _batched_loss(template: Any, terms: Sequence[str], given_target: bool = False) -> Any:
    """The per-row total loss of ``template`` over stacked rows, without ``vmap``: TorchRL's
    ``DDPGLoss`` (a row-wise copy, :func:`_rowwise_copy`) on a ``(R, B)`` sample with
    ``reduction="none"``, each term averaged over its row's batch. None when the template
    has a module the copy does not support."""
    clone = _rowwise_copy(template)
    if clone is None:
        return None
    from switched_marl.algorithms.ddpg import FiniteHorizonTarget

    estimator = template.value_estimator
    if given_target:
        clone.value_estimator = _GivenTarget()
    elif isinstance(estimator, FiniteHorizonTarget) and estimator.bootstrap == "own":
        clone.value_estimator = FiniteHorizonTarget(_OneLoss(clone, estimator), 0, "own")
    else:
        return None
    clone.reduction = "none"

    def total_loss(params: TensorDictBase, sample: TensorDictBase) -> torch.Tensor:
        with params.to_module(clone):
            clone.__dict__.pop("_cache", None)
            try:
                out = clone(sample)
            finally:
                clone.__dict__.pop("_cache", None)
            return sum(out[k].reshape(out[k].shape[0], -1).mean(-1) for k in terms)

    return total_loss


class _OneLoss:
    """What :class:`~switched_marl.algorithms.ddpg.FiniteHorizonTarget` reads of its core
    (``losses`` and ``config``), for the row-wise copy's own target."""

    def __init__(self, loss: Any, estimator: Any) -> None:
        self.losses = [loss]
        self.config = estimator._core.config


#: How the lockstep trainer runs the stacked loss (``train_lockstep``'s ``loss``).
LOSS_IMPLS = ("rowwise", "vmap")


def _stacked_loss(
    template: Any, terms: Sequence[str], impl: str, given_target: bool = False
) -> Any:
    """The per-row total loss over stacked rows: :func:`_batched_loss` (``"rowwise"``,
    where the networks allow it) or :func:`_vmapped_loss`."""
    if impl == "rowwise":
        loss = _batched_loss(template, terms, given_target)
        if loss is not None:
            return loss
    return _vmapped_loss(template, terms, given_target)


class _Lockstep:
    """The lockstep trainer of one (env, algorithm) over S seeds (module docstring).

    The base builds the seeds' cores, policies and generator states and runs the loop;
    :class:`_StackedLockstep` (one learner per seed) and :class:`_PerLearnerLockstep`
    (per-region learners) implement :meth:`observe`.
    """

    def __init__(
        self,
        system: Any,
        cls: type,
        config: DDPGConfig,
        train_cfg: Any,
        seeds: list[int],
        adam: str = "fused",
        loss: str = "rowwise",
    ) -> None:
        from torchrl.collectors import Collector

        #: how the stacked loss runs (``train_lockstep``'s ``loss``, validated there)
        self.loss_impl = loss
        self.system, self.cls, self.config, self.train_cfg = system, cls, config, train_cfg
        #: torch's Adam implementation for the stacked steps (``train_lockstep``'s ``adam``)
        self.adam_impl = config.adam_impl if adam == "config" else adam
        self.groups = list(system.region_names)
        #: the env layout of every seed's env (the class's ``group_map``, as runner._run)
        self.group_map = getattr(cls, "group_map", "one_group_per_agent")
        #: env copies per seed (``num_envs``) and frames per seed and collected batch, and
        #: the run's frame budget per seed: the plain path's (``runner._run``)
        self.copies = c = int(train_cfg.num_envs)
        self.frames = int(config.frames_per_batch) * c
        total = -(-int(train_cfg.episodes) // c) * c * system.horizon
        self.total_frames = -(-total // self.frames) * self.frames
        self.cores: list[DDPGCore] = []
        self.policies: list[TensorDictModuleBase] = []
        self.rng: list[torch.Tensor] = []
        for seed in seeds:
            # The plain path: seed, build, then its env and Collector (which draws from
            # torch's generator while it is built); the state after that is the seed's.
            random.seed(seed)
            torch.manual_seed(seed)
            core = cls(system, config, seed=seed)
            core.set_training_budget(self.total_frames)  # as runner._run: lr schedules
            env1 = make_env(
                system,
                "native",
                random_x0=train_cfg.random_x0,
                batch_size=(c,) if c > 1 else (),
                seed=seed,
                group_map=self.group_map,
            )
            env1 = with_env_transforms(env1, core)
            policy = core.exploration_policy(env1)
            self.layout = EnvLayout.of(env1, self.groups)
            Collector(
                env1,
                policy,
                frames_per_batch=self.frames,
                total_frames=self.total_frames,
                auto_register_policy_transforms=False,
            ).shutdown()
            self.cores.append(core)
            self.policies.append(policy)
            self.rng.append(torch.get_rng_state())
        self.seeds = [_Seed(s) for s in seeds]
        #: the stacked loss over rows (each subclass builds it: :func:`_stacked_loss`)
        self._loss: Any = None
        #: the collection policy over all seeds at once, where it applies (the subclasses
        #: set it once their parameter rows exist)
        self.batched_policy: _BatchedActing | None = None
        self.start = time.perf_counter()
        self.eval_time = 0.0
        self.episodes = self.steps = 0

    def observe(self, batch: TensorDictBase, meta: dict[str, Any]) -> None:
        """Store every running seed's transitions and run its planned updates."""
        raise NotImplementedError

    # ---- per-seed state ---------------------------------------------------------------
    def running(self) -> list[int]:
        """Indices of the seeds still training."""
        return [i for i, s in enumerate(self.seeds) if s.status == "running"]

    def record(self, s: int, final: bool = False) -> Evaluation:
        """Evaluate seed ``s`` (as ``runner._run``'s ``record``) and append its curve row."""
        seed, core = self.seeds[s], self.cores[s]
        t0 = time.perf_counter()
        ev = evaluate(self.system, core, self.train_cfg.max_abs_state)
        seed.last = evaluate_last_iterate(self.system, core, self.train_cfg.max_abs_state)
        self.eval_time += time.perf_counter() - t0
        row = curve_row(
            ev,
            core.agent_stats(),
            self.episodes,
            self.steps,
            time.perf_counter() - self.start,
            seed.returns,
            seed.last,
        )
        if not final or not seed.curve or seed.curve[-1]["episode"] != self.episodes:
            seed.curve.append(row)
        seed.returns.clear()
        return ev

    def finish(self, s: int, status: str, message: str, meta: dict[str, Any]) -> None:
        """End seed ``s`` with ``status`` (its final evaluation is taken now)."""
        seed = self.seeds[s]
        seed.status, seed.message = status, message
        for loss in self.cores[s].losses:
            _own_rows(loss)  # its rows may still move (stacked steps): keep them as they are
        wall = time.perf_counter() - self.start
        final = self.record(s, final=True)
        summary = run_summary(
            system=self.system,
            final=final,
            stats=self.cores[s].agent_stats(),
            seed=seed.seed,
            config=self.config,
            train_cfg=self.train_cfg,
            status=status,
            message=message,
            episodes=self.episodes,
            steps=self.steps,
            wall=wall,
            train_wall=wall - self.eval_time,
            final_last=seed.last,
            **meta,
        )
        summary["lockstep"] = {
            "seeds": [x.seed for x in self.seeds],
            "wall_time_s_share": round(wall / len(self.seeds), 3),
        }
        seed.result = TrainResult(summary=summary, curve=seed.curve, algorithm=self.cores[s])

    def run(self, meta: dict[str, Any]) -> list[TrainResult]:
        """Train every seed to the end (or its early stop); per-seed results."""
        from torchrl.collectors import Collector

        n_seeds = len(self.seeds)
        env = SeedCopiesEnv(
            self.system,
            [s.seed for s in self.seeds],
            random_x0=self.train_cfg.random_x0,
            copies=self.copies,
            group_map=self.group_map,
        )
        env = with_env_transforms(env, self.cores[0])
        policy = _LockstepPolicy(self)
        saved = torch.get_rng_state()
        collector = Collector(
            env,
            policy,
            frames_per_batch=self.frames * n_seeds,
            total_frames=self.total_frames * n_seeds,
            auto_register_policy_transforms=False,
        )
        torch.set_rng_state(saved)
        policy.armed = True
        cfg = self.train_cfg
        next_eval = cfg.eval_every or cfg.episodes
        self.start = time.perf_counter()
        for s in range(n_seeds):
            self.record(s)
        running = torch.zeros(n_seeds, self.copies, dtype=torch.float64)
        g0 = self.layout.groups[0]
        try:
            for batch in collector:
                x = next_observations(batch, self.layout).reshape(
                    n_seeds, -1, self.system.state_dim + 1
                )
                finite = torch.isfinite(x).flatten(1).all(1)
                big = x[..., :-1].abs().flatten(1).amax(1) > cfg.max_abs_state
                for s in self.running():
                    if not bool(finite[s]) or bool(big[s]):
                        message = f"state left |x| <= {cfg.max_abs_state}"
                        self.finish(s, "diverged", message, meta)
                if not self.running():
                    break
                for s in self.running():  # as DDPGCore.observe, before the batch's updates
                    self.cores[s].apply_lr_schedule()
                    self.cores[s].frames_seen += self.frames
                    self.cores[s].apply_noise_schedule()
                self.observe(batch, meta)
                if not self.running():
                    break
                reward = batch["next", g0, "reward"][..., 0, 0].reshape(n_seeds, self.copies, -1)
                done = batch["next", "done"].reshape(n_seeds, self.copies, -1)
                self.steps += reward.shape[1] * reward.shape[2]
                for t in range(reward.shape[2]):
                    running += reward[..., t].double()
                    finished = done[..., t]
                    if bool(finished.any()):
                        if not bool(finished.all()):
                            raise RuntimeError("lockstep: the env copies left step")
                        for s in self.running():
                            self.seeds[s].returns.extend(running[s].tolist())
                        running.zero_()
                        self.episodes += self.copies
                if self.episodes >= cfg.episodes:
                    break
                if self.episodes >= next_eval:
                    for s in self.running():
                        self.record(s)
                    next_eval += cfg.eval_every or cfg.episodes
        except (ValueError, RuntimeError) as exc:
            for s in self.running():
                self.finish(s, "env_error", f"{type(exc).__name__}: {exc}", meta)
        finally:
            collector.shutdown()
        for s in self.running():
            self.finish(s, "completed", "", meta)
        return [s.result for s in self.seeds if s.result is not None]


class _StackedLockstep(_Lockstep):
    """One learner per seed: parameters, Adam and replay stacked over the seeds."""

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        config = self.config
        self.stacked = TensorDict.from_modules(*[c.losses[0] for c in self.cores], as_module=True)
        flags = _adam_flags(self.adam_impl)
        self.optimizers = (
            torch.optim.Adam(
                self.stacked["actor_network_params"].values(True, True),
                lr=config.actor_lr,
                **flags,
            ),
            torch.optim.Adam(
                self.stacked["value_network_params"].values(True, True),
                lr=config.critic_lr,
                **flags,
            ),
        )
        self._sources: list[torch.Tensor] = []
        self._targets: list[torch.Tensor] = []
        for name in ("actor_network_params", "value_network_params"):
            src, tgt = self.stacked[name], self.stacked[f"target_{name}"]
            for key in src.keys(True, True):
                self._sources.append(src.get(key).data)
                self._targets.append(tgt.get(key).data)
        # The same expression as ListSoftUpdate.step: lerp weight 1 - eps.
        self._lerp_weight = 1 - self.cores[0].updaters[0].eps
        # each seed's own modules view its slice: acting, evaluation and the returned
        # state dicts see every update without a copy
        _alias_rows([c.losses[0] for c in self.cores], self.stacked)
        if _BatchedActing.applies(self):
            rows = self.stacked["actor_network_params"].detach()
            self.batched_policy = _BatchedActing(self, rows, per_region=False)
        capacity = min(int(config.buffer_size), self.total_frames)
        self.replay = StackedReplay(len(self.seeds), capacity)
        core = self.cores[0]
        self._loss = _stacked_loss(core.losses[0], core.loss_terms, self.loss_impl)

    def observe(self, batch: TensorDictBase, meta: dict[str, Any]) -> None:
        """Store every copy's transitions, then run the planned updates of all seeds."""
        # the learning rates the seeds' own optimisers were given (DDPGCore.apply_lr_schedule;
        # the seeds are in step, so one rate per network)
        rates = self.cores[self.running()[0]].optimizers[0]
        for opt, own in zip(self.optimizers, rates, strict=True):
            for group in opt.param_groups:
                group["lr"] = own.param_groups[0]["lr"]
        steps = read_steps(batch, self.layout)
        n_seeds, frames = len(self.seeds), self.frames
        # "step" transitions, copy-major, so seed s's are a block, in its own batched env's
        # order: one per step and copy, or with n_steps > 1 the same number per copy (the
        # copies step in time together), once n - 1 later steps are in
        td, _, copy = self.cores[0].builder.build(steps)
        per_seed = 0 if td is None else td.shape[0] // n_seeds
        if td is not None:
            seed_of = copy.reshape(n_seeds, -1) // self.copies
            if per_seed * n_seeds != td.shape[0] or not bool(
                (seed_of == torch.arange(n_seeds)[:, None]).all()
            ):
                raise RuntimeError("lockstep: expected the same transitions per copy")
            self.replay.extend(td.reshape(n_seeds, per_seed))
        counts = set()
        for s in self.running():
            self.cores[s].record_stored(0, frames, per_seed)
            counts.add(self.cores[s].planned_updates(0, frames, self.replay.length(s)))
        if len(counts) > 1:
            raise RuntimeError(f"lockstep: the seeds planned different updates {counts}")
        for _ in range(counts.pop() if counts else 0):
            self.update(meta)
            if not self.running():
                return

    def update(self, meta: dict[str, Any], clock: dict[str, float] | None = None) -> None:
        """One update of every running seed: stacked DDPGLoss, Adam, soft targets.

        With ``clock``, the phases' wall times are added to it (as :func:`_add_phases`).
        """
        pc = time.perf_counter
        t0 = pc()
        batch_size = int(self.config.batch_size)
        index = torch.zeros(len(self.seeds), batch_size, dtype=torch.int64)
        live = self.running()
        for s in live:
            torch.set_rng_state(self.rng[s])
            index[s] = self.replay.draw(s, batch_size)
            self.rng[s] = torch.get_rng_state()
        sample = self.replay.gather(index)
        t1 = pc()
        total = self._loss(self.stacked, sample)
        finite = torch.isfinite(total).tolist()
        for s in live:
            if not finite[s]:
                agent = self.cores[s].agent_names[0]
                message = f"agent {agent}: non-finite loss {float(total[s])}"
                self.finish(s, "nan_loss", message, meta)
        t2 = pc()
        for opt in self.optimizers:
            opt.zero_grad(set_to_none=True)
        total.sum().backward()
        t3 = pc()
        for opt in self.optimizers:
            opt.step()
        t4 = pc()
        torch._foreach_lerp_(self._targets, self._sources, self._lerp_weight)
        t5 = pc()
        for s in self.running():
            self.cores[s].record_update(0)
        if clock is not None:
            _add_phases(clock, t0, t1, t2, t3, t4 - t3, t5 - t4, pc())


def _add_phases(
    clock: dict[str, float],
    t0: float,
    t1: float,
    t2: float,
    t3: float,
    optim: float,
    target: float,
    end: float,
) -> None:
    """Add one update's phase times to ``clock``: ``sample`` (t0-t1), ``loss_fwd`` (t1-t2),
    ``backward`` (t2-t3), ``optim``, ``target`` and ``update_total`` (t0-end)."""
    for name, value in (
        ("sample", t1 - t0),
        ("loss_fwd", t2 - t1),
        ("backward", t3 - t2),
        ("optim", optim),
        ("target", target),
        ("update_total", end - t0),
    ):
        clock[name] = clock.get(name, 0.0) + value


class _PerLearnerLockstep(_Lockstep):
    """Per-region learners (SMADDPG, IDDPG), all S x N of them stacked (module docstring).

    Row ``j = s * N + i`` is learner ``i`` of seed ``s``. Its parameters (actor, critic,
    both targets) live in one ``(S * N,)`` TensorDict; each seed's own core keeps its
    modules, whose tensors are views of their rows (so acting, ``next_region`` targets,
    evaluation and the returned state dicts see every update without a copy). Its Adam
    state is the matching stack, stepped with torch's own Adam
    (``torch.optim.adam.adam``) on the views of the round's rows only, with each learner's
    own step count: the arithmetic of each learner's ``torch.optim.Adam`` step. Its
    transitions go to row ``j`` of a :class:`StackedReplay`.
    """

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        n = self.n_learners = len(self.cores[0].losses)
        losses = [loss for core in self.cores for loss in core.losses]
        self.master = TensorDict.from_modules(*losses).detach()
        keys = list(self.master.keys(True, True))
        _alias_rows(losses, self.master)
        if _BatchedActing.applies(self) and n == len(self.groups):
            rows = self.master["actor_network_params"]
            self.batched_policy = _BatchedActing(self, rows, per_region=True)
        first = TensorDict.from_module(losses[0])
        self._trainable = [k for k in keys if isinstance(first.get(k), nn.Parameter)]
        # The two optimisers of every learner (actor, critic), as DDPGCore.make_optimizers.
        self._opt_keys = [
            [k for k in self._trainable if k[0] == "actor_network_params"],
            [k for k in self._trainable if k[0] == "value_network_params"],
        ]
        if sum(map(len, self._opt_keys)) != len(self._trainable):
            raise RuntimeError("lockstep: parameters outside the actor and critic")
        rows = range(len(losses))
        views = {k: self.master.get(k).unbind(0) for k in keys}
        self._adam: list[list[dict[str, list[torch.Tensor]]]] = []
        for opt_keys in self._opt_keys:
            avg = {k: torch.zeros_like(self.master.get(k)).unbind(0) for k in opt_keys}
            sq = {k: torch.zeros_like(self.master.get(k)).unbind(0) for k in opt_keys}
            steps = torch.zeros(len(losses), len(opt_keys), dtype=_step_dtype()).unbind(0)
            self._adam.append(
                [
                    {
                        "params": [views[k][j] for k in opt_keys],
                        "exp_avgs": [avg[k][j] for k in opt_keys],
                        "exp_avg_sqs": [sq[k][j] for k in opt_keys],
                        "state_steps": list(steps[j].unbind(0)),
                    }
                    for j in rows
                ]
            )
        # soft targets, as ListSoftUpdate: every leaf of the actor and critic
        pairs = [
            (k, ("target_" + k[0], *k[1:]))
            for k in keys
            if k[0] in ("actor_network_params", "value_network_params")
        ]
        self._soft = [
            ([views[t][j] for _, t in pairs], [views[k][j] for k, _ in pairs]) for j in rows
        ]
        self._lerp_weight = 1 - self.cores[0].updaters[0].eps
        self._step_keys = step_keys(self.layout)
        self._builder = TransitionBuilder(
            n, self.config.transitions, self.config.gamma, n_steps=self.config.n_steps
        )
        capacity = min(int(self.config.buffer_size), self.total_frames)
        self.replay = StackedReplay(len(losses), capacity)
        # "next_region" targets read the networks of the seed's other learners: computed
        # by each learner's own FiniteHorizonTarget (bitwise the plain targets), then given
        # to the stacked loss with the sample.
        self._given = self.config.bootstrap != "own"
        core = self.cores[0]
        self._loss = _stacked_loss(
            core.losses[0], core.loss_terms, self.loss_impl, given_target=self._given
        )

    def observe(self, batch: TensorDictBase, meta: dict[str, Any]) -> None:
        """Store every running seed's transitions (one builder over the env copies, each
        transition to its learner's row), then its updates in rounds: the r-th update of
        every seed (in the plain order) in round r."""
        n = self.n_learners
        steps = read_steps(batch.select(*self._step_keys), self.layout)
        td, agent, copy = self._builder.build(steps)
        live = torch.zeros(len(self.seeds), dtype=torch.bool)
        running = self.running()
        live[running] = True
        seed_of = torch.arange(len(self.seeds)).repeat_interleave(self.copies)  # per copy
        owners = seed_of[:, None] * n + self._builder.agent_of(steps.active)
        turns = torch.bincount(owners.reshape(-1), minlength=len(self.seeds) * n).tolist()
        stored = [0] * (len(self.seeds) * n)
        if td is not None and td.shape[0]:
            keep = live[seed_of[copy]]
            rows = (seed_of[copy] * n + agent)[keep]
            if rows.numel():
                self.replay.add(rows, td[keep])
                stored = torch.bincount(rows, minlength=len(stored)).tolist()
        plans: dict[int, Any] = {}
        for s in running:
            core = self.cores[s]
            for i in range(n):
                core.record_stored(i, turns[s * n + i], stored[s * n + i])
            plans[s] = self._plan(core, turns[s * n : (s + 1) * n], self.replay, s * n)
        while plans:
            round_: list[tuple[int, int]] = []
            for s in list(plans):
                i = next(plans[s], None) if self.seeds[s].status == "running" else None
                if i is None:
                    del plans[s]
                else:
                    round_.append((s, i))
            if round_:
                self.update_round(round_, meta)

    @staticmethod
    def _plan(core: DDPGCore, turns: list[int], replay: StackedReplay, first_row: int) -> Any:
        # Lazily, as DDPGCore.observe: learner i's count is planned after i - 1's updates.
        for i, n_turns in enumerate(turns):
            for _ in range(core.planned_updates(i, n_turns, replay.length(first_row + i))):
                yield i

    def update_round(
        self,
        round_: list[tuple[int, int]],
        meta: dict[str, Any],
        clock: dict[str, float] | None = None,
    ) -> None:
        """One update of each learner ``(seed, index)`` of ``round_``.

        With ``clock``, the phases' wall times are added to it (:func:`_add_phases`; used
        by ``benchmarks/perf/train_throughput.py``).
        """
        pc = time.perf_counter
        t0 = pc()
        n, batch_size = self.n_learners, int(self.config.batch_size)
        rows = [s * n + i for s, i in round_]
        index = torch.empty(len(rows), batch_size, dtype=torch.int64)
        for k, (s, row) in enumerate(zip((s for s, _ in round_), rows, strict=True)):
            torch.set_rng_state(self.rng[s])
            index[k] = self.replay.draw(row, batch_size)
            self.rng[s] = torch.get_rng_state()
        row_index = torch.tensor(rows)
        sample = self.replay.gather(index, row_index)
        params = self.master.apply(lambda t: t.index_select(0, row_index), batch_size=[len(rows)])
        for key in self._trainable:
            params.get(key).requires_grad_(True)
        if self._given:
            targets = [
                self.cores[s].losses[i].value_estimator.value_estimate(sample[k])
                for k, (s, i) in enumerate(round_)
            ]
            sample.set("given_target", torch.stack(targets))
        t1 = pc()
        total = self._loss(params, sample)
        finite = torch.isfinite(total).tolist()
        for k, (s, i) in enumerate(round_):
            if not finite[k]:
                agent = self.cores[s].agent_names[i]
                message = f"agent {agent}: non-finite loss {float(total[k])}"
                self.finish(s, "nan_loss", message, meta)
        t2 = pc()
        # backward, not autograd.grad: AccumulateGrad gives every gradient its parameter's
        # layout, and torch's fused CPU Adam misreads gradients of another layout (a
        # transposed gradient of a contiguous parameter is stepped as if contiguous)
        total.sum().backward()
        t3 = pc()
        live = [k for k, (s, _) in enumerate(round_) if self.seeds[s].status == "running"]
        with torch.no_grad():
            for g, opt_keys in enumerate(self._opt_keys):
                grads = [params.get(key).grad.unbind(0) for key in opt_keys]
                by_lr: dict[tuple[Any, ...], list[int]] = {}
                for k in live:
                    s, i = round_[k]
                    hp = self.cores[s].optimizers[i][g].param_groups[0]
                    by_lr.setdefault(_adam_hyper(hp, self.adam_impl), []).append(k)
                for hyper, ks in by_lr.items():
                    lists: dict[str, list[torch.Tensor]] = {
                        "params": [],
                        "grads": [],
                        "exp_avgs": [],
                        "exp_avg_sqs": [],
                        "state_steps": [],
                    }
                    for k in ks:
                        state = self._adam[g][rows[k]]
                        for name, values in state.items():
                            lists[name] += values
                        lists["grads"] += [grad[k] for grad in grads]
                    _adam_step(lists, hyper)
            t4 = pc()
            targets: list[torch.Tensor] = []
            sources: list[torch.Tensor] = []
            for k in live:
                tgt, src = self._soft[rows[k]]
                targets += tgt
                sources += src
            if targets:
                torch._foreach_lerp_(targets, sources, self._lerp_weight)
        t5 = pc()
        for k in live:
            s, i = round_[k]
            self.cores[s].record_update(i)
        if clock is not None:
            _add_phases(clock, t0, t1, t2, t3, t4 - t3, t5 - t4, pc())


@torch.no_grad()
def _alias_rows(losses: Sequence[Any], master: TensorDictBase) -> None:
    """Make every tensor of ``losses[j]`` (parameters, targets, buffers) a view of row
    ``j`` of the matching entry of ``master`` (in place: the modules keep their tensor
    objects, so every holder of them, the exploration policy included, sees the rows)."""
    keys = list(master.keys(True, True))
    for j, loss in enumerate(losses):
        own = TensorDict.from_module(loss)
        for key in keys:
            own.get(key).data = master.get(key).data[j]
        loss.__dict__.pop("_cache", None)  # DDPGLoss's cached detached views of the old ones


@torch.no_grad()
def _own_rows(loss: Any) -> None:
    """Give every tensor of ``loss`` its own copy of its data (undo :func:`_alias_rows`)."""
    for value in TensorDict.from_module(loss).values(True, True):
        value.data = value.data.clone()
    loss.__dict__.pop("_cache", None)


def _step_dtype() -> torch.dtype:
    # torch.optim.Adam's CPU step counter: float64 under a float64 default dtype, else float32
    return torch.float64 if torch.get_default_dtype() == torch.float64 else torch.float32


_ADAM_FLAGS = (
    "lr",
    "betas",
    "eps",
    "weight_decay",
    "amsgrad",
    "maximize",
    "foreach",
    "fused",
    "differentiable",
    "decoupled_weight_decay",
)


def _adam_flags(impl: str) -> dict[str, bool | None]:
    """``torch.optim.Adam``'s ``foreach`` / ``fused`` flags for ``impl`` (as
    ``DDPGCore.make_optimizers`` reads ``DDPGConfig.adam_impl``)."""
    if impl not in ADAM_IMPLS:
        raise ValueError(f"adam must be 'config' or one of {ADAM_IMPLS}, got {impl!r}")
    return {"foreach": impl == "foreach", "fused": True if impl == "fused" else None}


def _adam_hyper(group: dict[str, Any], impl: str) -> tuple[Any, ...]:
    """The settings of a ``torch.optim.Adam`` param group that its step uses, run with
    the implementation ``impl``."""
    if group.get("amsgrad") or group.get("capturable") or group.get("differentiable"):
        raise ValueError("lockstep: Adam with amsgrad, capturable or differentiable")
    return tuple({**group, **_adam_flags(impl)}.get(k) for k in _ADAM_FLAGS)


def _adam_step(lists: dict[str, list[torch.Tensor]], hyper: tuple[Any, ...]) -> None:
    """torch's Adam step (``torch.optim.adam.adam``) on the tensors of ``lists``."""
    hp = dict(zip(_ADAM_FLAGS, hyper, strict=True))
    beta1, beta2 = hp["betas"]
    torch_adam(
        lists["params"],
        lists["grads"],
        lists["exp_avgs"],
        lists["exp_avg_sqs"],
        [],
        lists["state_steps"],
        foreach=hp["foreach"],
        fused=hp["fused"],
        decoupled_weight_decay=bool(hp["decoupled_weight_decay"]),
        amsgrad=False,
        beta1=beta1,
        beta2=beta2,
        lr=hp["lr"],
        weight_decay=hp["weight_decay"],
        eps=hp["eps"],
        maximize=hp["maximize"],
    )


def train_lockstep(
    env_id: str,
    algo: str | type = "ddpg",
    *,
    seeds: Sequence[int],
    preset: str | Path | None = "auto",
    overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
    backend: str = "native",
    outs: Sequence[str | Path | None] | None = None,
    threads: int | None = 1,
    adam: str = "fused",
    flush_denormal: bool = True,
    loss: str = "rowwise",
) -> list[TrainResult]:
    """Train ``algo`` on ``env_id`` for every seed of ``seeds`` side by side.

    Same arguments as :func:`~switched_marl.algorithms.runner.train` (``seeds`` instead of
    ``seed``; ``outs``: one output folder per seed, or None; no logger or progress bar).
    Returns one :class:`~switched_marl.algorithms.runner.TrainResult` per seed, in order,
    as ``train`` would for that seed alone (module docstring: same runs to floating-point
    tolerance). Each summary also has ``"lockstep"``: the group's seeds and the seed's
    share of the group's wall time. Raises ``ValueError`` for an unsupported configuration
    (:func:`lockstep_unsupported`) or bad ``seeds``/``outs``.

    ``adam``: torch's Adam implementation for the stacked optimiser steps: ``"fused"``
    (default; one kernel over each stacked tensor, the fastest on CPU), ``"foreach"``,
    ``"for_loop"``, or ``"config"`` (the run's ``adam_impl``). The plain path's default,
    ``"foreach"``, is bitwise torch's ``for_loop``; fused rounds differently, by about one
    ulp per step. Lockstep results already equal the plain run's only to floating-point
    tolerance (batched matrix products), and ``tests/test_train_throughput.py`` checks
    that tolerance with the default here.

    ``threads`` and ``flush_denormal``: as :func:`~switched_marl.algorithms.runner.train`
    (:func:`~switched_marl.algorithms.runner.training_numerics`).

    ``loss``: how the stacked ``DDPGLoss`` runs. ``"rowwise"`` (default): one copy of the
    loss module whose linear layers multiply all the rows' weights at once (``bmm``),
    called once on the ``(rows, batch)`` sample, where the networks are the library's own
    (:func:`_rowwise_copy`; others fall back to vmap); ``"vmap"``: ``torch.vmap`` of the
    loss over the rows. Both are the same products; the losses and gradients are bitwise
    equal (``tests/test_train_throughput.py``), the row-wise one without vmap's
    per-operation cost.
    """
    if adam != "config":
        _adam_flags(adam)
    if loss not in LOSS_IMPLS:
        raise ValueError(f"loss must be one of {LOSS_IMPLS}, got {loss!r}")
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct and non-empty, got {seeds!r}")
    if outs is not None and len(outs) != len(seeds):
        raise ValueError(f"outs must have one entry per seed ({len(seeds)}), got {len(outs)}")
    cls, name, preset = resolve_algorithm(algo, preset)
    config, train_cfg = resolve(cls.config_class, env_id, preset, overrides, train_overrides)
    system = train_cfg.training_system(load_system(env_id))
    reason = lockstep_unsupported(cls, config, train_cfg, backend)
    if reason is not None:
        raise ValueError(f"lockstep training does not support this run: {reason}")
    old_rng, old_py = torch.get_rng_state(), random.getstate()
    try:
        with training_numerics(threads, flush_denormal):
            stacked = config.agents == "single" and config.transitions == "step"
            trainer_cls = _StackedLockstep if stacked else _PerLearnerLockstep
            trainer = trainer_cls(system, cls, config, train_cfg, seeds, adam, loss)
            meta = {"name": name, "cls": cls, "backend": backend, "preset": preset}
            results = trainer.run(meta)
    finally:
        torch.set_rng_state(old_rng)
        random.setstate(old_py)
    for out, res in zip(outs or [None] * len(results), results, strict=True):
        if out is not None:
            Path(out).mkdir(parents=True, exist_ok=True)
            write_outputs(Path(out), res.summary, res.curve, res.algorithm)
    return results

"""The lockstep engine of per-region learners (SMADDPG, IDDPG): every seed's N learners
stacked as S x N rows, updated in rounds of at most one learner per seed (the plain
order), each with its own Adam step count; see :mod:`~switched_marl.training.lockstep`."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from switched_marl.algorithms.ddpg import DDPGCore
from switched_marl.algorithms.ddpg.transitions import TransitionBuilder, read_steps, step_keys
from switched_marl.training.acting import BatchedActing
from switched_marl.training.checkpoint import clone_pending, load_module_values, module_values
from switched_marl.training.lockstep import LockstepEngine, rows_by
from switched_marl.training.replay import StackedReplay
from switched_marl.training.rowwise import (
    RowAdam,
    adam_hyper,
    alias_rows,
    lerp_rows,
    soft_pairs,
    stacked_loss,
)

__all__ = ["PerLearnerEngine"]


class PerLearnerEngine(LockstepEngine):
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
        alias_rows(losses, self.master)
        if BatchedActing.applies(self) and n == len(self.groups):
            rows = self.master["actor_network_params"]
            self.batched_policy = BatchedActing(self, rows, per_region=True)
        first = TensorDict.from_module(losses[0])
        self._trainable = [k for k in keys if isinstance(first.get(k), nn.Parameter)]
        # The two optimisers of every learner (actor, critic), as DDPGCore.make_optimizers.
        self._opt_keys = [
            [k for k in self._trainable if k[0] == "actor_network_params"],
            [k for k in self._trainable if k[0] == "value_network_params"],
        ]
        if sum(map(len, self._opt_keys)) != len(self._trainable):
            raise RuntimeError("lockstep: parameters outside the actor and critic")
        self._adam = [
            RowAdam([self.master.get(k) for k in opt_keys], len(losses))
            for opt_keys in self._opt_keys
        ]
        # soft targets, as ListSoftUpdate: every leaf of the actor and critic
        pairs = [
            (k, ("target_" + k[0], *k[1:]))
            for k in keys
            if k[0] in ("actor_network_params", "value_network_params")
        ]
        self._soft = soft_pairs(self.master, pairs, len(losses))
        #: per learner row, its row's soft-update weight
        self._row_weights = [w for w in self.lerp_weights for _ in range(n)]
        self._step_keys = step_keys(self.layout)
        #: (rows' mask, builder) per distinct gamma, over every row's env copies
        self._builders = []
        for rows in rows_by(self.cores, "gamma"):
            mask = torch.zeros(len(self.seeds), dtype=torch.bool)
            mask[rows] = True
            gamma = self.cores[rows[0]].config.gamma
            builder = TransitionBuilder(
                n, self.config.transitions, gamma, n_steps=self.config.n_steps
            )
            self._builders.append((mask, builder))
        capacity = min(int(self.config.buffer_size), self.total_frames)
        self.replay = StackedReplay(len(losses), capacity)
        # "next_region" targets read the networks of the seed's other learners: computed
        # by each learner's own FiniteHorizonTarget (bitwise the plain targets), then given
        # to the stacked loss with the sample.
        self._given = self.config.bootstrap != "own"
        core = self.cores[0]
        self._loss = stacked_loss(
            core.losses[0], core.loss_terms, self.loss_impl, given_target=self._given
        )

    def learner_state(self) -> dict[str, Any]:
        """Every learner's parameters (targets and buffers too), Adam states, and the
        transition builders' open turns."""
        return {
            "params": module_values(self.master),
            "row_adam": [adam.state_dict() for adam in self._adam],
            "pending": [clone_pending(b._pending) for _, b in self._builders],
        }

    def load_learner_state(self, state: dict[str, Any]) -> None:
        """Load :meth:`learner_state`'s ``state`` in place (the learners' modules view it)."""
        load_module_values(self.master, state["params"])
        for adam, saved in zip(self._adam, state["row_adam"], strict=True):
            adam.load_state_dict(saved)
        for (_, builder), pending in zip(self._builders, state["pending"], strict=True):
            builder._pending = clone_pending(pending)

    def learn(self, batch: TensorDictBase) -> None:
        """Store every running seed's transitions (one builder over the env copies, each
        transition to its learner's row), then its updates in rounds: the r-th update of
        every seed (in the plain order) in round r."""
        n = self.n_learners
        steps = read_steps(batch.select(*self._step_keys), self.layout)
        live = torch.zeros(len(self.seeds), dtype=torch.bool)
        running = self.running()
        live[running] = True
        seed_of = torch.arange(len(self.seeds)).repeat_interleave(self.copies)  # per copy
        owners = seed_of[:, None] * n + self._builders[0][1].agent_of(steps.active)
        turns = torch.bincount(owners.reshape(-1), minlength=len(self.seeds) * n).tolist()
        stored = [0] * (len(self.seeds) * n)
        for mask, builder in self._builders:  # each row's transitions by its own gamma
            td, agent, copy = builder.build(steps)
            if td is None or not td.shape[0]:
                continue
            keep = (live & mask)[seed_of[copy]]
            rows = (seed_of[copy] * n + agent)[keep]
            if rows.numel():
                self.replay.add(rows, td[keep])
                added = torch.bincount(rows, minlength=len(stored)).tolist()
                stored = [a + b for a, b in zip(stored, added, strict=True)]
        plans: dict[int, Any] = {}
        for s in running:
            core = self.cores[s]
            for i in range(n):
                core.record_stored(i, turns[s * n + i], stored[s * n + i])
            plans[s] = self._plan(core, turns[s * n : (s + 1) * n], self.replay, s * n)
        while plans:
            round_: list[tuple[int, int]] = []
            for s in list(plans):
                i = next(plans[s], None) if self.live[s] else None
                if i is None:
                    del plans[s]
                else:
                    round_.append((s, i))
            if round_:
                self.update_round(round_)

    @staticmethod
    def _plan(core: DDPGCore, turns: list[int], replay: StackedReplay, first_row: int) -> Any:
        # Lazily, as DDPGCore.observe: learner i's count is planned after i - 1's updates.
        for i, n_turns in enumerate(turns):
            for _ in range(core.planned_updates(i, n_turns, replay.length(first_row + i))):
                yield i

    def update_round(self, round_: list[tuple[int, int]]) -> None:
        """One update of each learner ``(row, index)`` of ``round_``."""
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
        total = self._loss(params, sample)
        finite = torch.isfinite(total).tolist()
        for k, (s, i) in enumerate(round_):
            if not finite[k]:
                agent = self.cores[s].agent_names[i]
                message = f"agent {agent}: non-finite loss {float(total[k])}"
                self.stop(s, "nan_loss", message)
        # backward, not autograd.grad: AccumulateGrad gives every gradient its parameter's
        # layout, and torch's fused CPU Adam misreads gradients of another layout (a
        # transposed gradient of a contiguous parameter is stepped as if contiguous)
        total.sum().backward()
        live = [k for k, (s, _) in enumerate(round_) if self.live[s]]
        with torch.no_grad():
            for g, (opt_keys, adam) in enumerate(zip(self._opt_keys, self._adam, strict=True)):
                grads = [params.get(key).grad.unbind(0) for key in opt_keys]
                hypers = []
                for k in live:
                    s, i = round_[k]
                    hp = self.cores[s].optimizers[i][g].param_groups[0]
                    hypers.append(adam_hyper(hp, self.adam_impl))
                adam.step(
                    [rows[k] for k in live], [[grad[k] for grad in grads] for k in live], hypers
                )
            lerp_rows(self._soft, self._row_weights, [rows[k] for k in live])
        for k in live:
            s, i = round_[k]
            self.cores[s].record_update(i)

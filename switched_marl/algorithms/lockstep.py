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
- **Update, one learner per seed** (DDPG; ``agents = "single"``, ``transitions =
  "step"``): the seeds' parameters (actor, critic, both targets) are stacked into one
  ``TensorDictParams`` (``TensorDict.from_modules``), the working copy; one
  ``torch.vmap`` over TorchRL's ``DDPGLoss`` (each seed's slice swapped into the loss
  module with ``to_module``; the loss keeps its finite-horizon target,
  :class:`~switched_marl.algorithms.ddpg.FiniteHorizonTarget`), one backward, one Adam
  step per network over the stacked tensors (elementwise: every seed's slice gets its own
  Adam update, and all seeds update at every step), one ``torch._foreach_lerp_`` for the
  soft targets. Replay: one stacked ring buffer (:class:`StackedReplay`, TorchRL's
  ``RoundRobinWriter`` / ``RandomSampler`` semantics per seed). Each seed's own core is
  refreshed from its slice before it acts, is evaluated or is returned.
- **Update, per-region learners** (SMADDPG, IDDPG): every seed keeps its own core's
  buffers, transition builder, Adam optimisers and target updaters (the plain path's
  objects). Each step's updates run in rounds, round r holding the r-th update of every
  seed in the plain order (``DDPGCore.planned_updates``; at most one learner per seed per
  round, so in the paper's regime one round per step: each seed's active learner); the
  round's learners are stacked, one vmapped ``DDPGLoss`` forward and backward serves
  them, and each steps its own Adam and targets. Learners that do not act do not update
  and their Adam state does not move, as the paper's Algorithm 1 requires.

Same results: acting, storing and sampling are bitwise those of the plain path; the
vmapped loss runs batched matrix products instead of single ones, which round differently
(~1e-7 relative in float32), and the closed training loop amplifies rounding (as for
fused Adam, see ``DDPGConfig.adam_impl``). So the same seed gives the same run to
floating-point tolerance: ``tests/test_train_throughput.py`` runs both paths in float64
over a few hundred updates and compares every parameter of every learner.

Scope (:func:`lockstep_unsupported` says why a configuration is not supported):
DDPG-core configurations (either bootstrap; with ``"next_region"`` each learner's
targets, which read the seed's other learners, are computed by its own
``FiniteHorizonTarget`` before the vmapped loss), ``num_envs = 1`` (the paper's regime),
the native backend, and algorithm classes that do not override the core's learning
methods. A seed that stops
early (``nan_loss``, ``diverged``) is finished and evaluated at that point, as in the
plain path; its slot then idles (zero actions, ignored updates) while the other seeds go
on. An error raised by the env or the loss ends every running seed of the group with
``env_error``.
"""

from __future__ import annotations

import random
import time
from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from switched_marl.algorithms.ddpg import DDPGConfig, DDPGCore
from switched_marl.algorithms.evaluation import Evaluation, evaluate
from switched_marl.algorithms.presets import resolve
from switched_marl.algorithms.runner import (
    TrainResult,
    curve_row,
    make_env,
    resolve_algorithm,
    run_summary,
    write_outputs,
)
from switched_marl.algorithms.transitions import read_steps, step_keys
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
    if int(train_cfg.num_envs) != 1:
        return f"num_envs={train_cfg.num_envs!r}: lockstep runs one env copy per seed"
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
    """The native env with one copy per seed, each copy with its own start-state stream.

    With ``random_x0`` the copy of seed ``s`` draws its start states from a generator
    seeded with ``s``, one ``(1, n)`` draw per reset, exactly as the seed's own unbatched
    env (``make_env(..., seed=s)``) draws them; otherwise it is the plain batched env.
    """

    def __init__(self, env: Any, seeds: Sequence[int], random_x0: bool = False) -> None:
        super().__init__(env, batch_size=(len(seeds),), random_x0=random_x0)
        self.copy_rngs = [torch.Generator().manual_seed(int(s)) for s in seeds]

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        given = tensordict is not None and kwargs.get("set_state")
        if not self.random_x0 or (given and tensordict.get("state", None) is not None):
            return super()._reset(tensordict, **kwargs)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        flags = [True] * len(self.copy_rngs) if mask is None else mask.reshape(-1).tolist()
        n = self.system.state_dim
        rows = [
            torch.rand((1, n), generator=rng, dtype=torch.float64)
            if flag
            else torch.zeros((1, n), dtype=torch.float64)  # not reset: TorchRL keeps it
            for rng, flag in zip(self.copy_rngs, flags, strict=True)
        ]
        x = self._x0_low + self._x0_span * torch.cat(rows).to(self.device)
        k = torch.zeros(len(rows), dtype=torch.int64, device=self.device)
        done = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        return self._build(x, k, self.sim.region(x), done, None)


class StackedReplay:
    """S replay buffers in one ``(S, capacity)`` TensorDict, written and sampled together.

    Per seed, the semantics of ``TensorDictReplayBuffer(LazyTensorStorage(capacity))``:
    a round-robin write cursor, ``len = min(written, capacity)``, and uniform indices
    ``torch.randint(0, len, (batch_size,))`` from torch's generator (TorchRL's
    ``RandomSampler``; the caller swaps in each seed's generator state).
    """

    def __init__(self, n_seeds: int, capacity: int) -> None:
        if n_seeds < 1 or capacity < 1:
            raise ValueError(f"n_seeds and capacity must be >= 1, got {n_seeds}, {capacity}")
        self.n_seeds, self.capacity = n_seeds, capacity
        self.data: TensorDictBase | None = None
        self.cursor = self.written = 0
        self._rows: torch.Tensor | None = None

    def __len__(self) -> int:
        return min(self.written, self.capacity)

    def extend(self, td: TensorDictBase) -> None:
        """Append ``td`` of shape ``(S, F)``: F transitions of every seed."""
        s, f = td.shape
        if s != self.n_seeds:
            raise ValueError(f"expected {self.n_seeds} seeds in dim 0, got shape {td.shape}")
        if self.data is None:
            cap = self.capacity
            self.data = td[:, 0].apply(
                lambda t: t.new_zeros((s, cap, *t.shape[1:])), batch_size=[s, cap]
            )
        index = torch.arange(self.cursor, self.cursor + f) % self.capacity
        self.data[:, index] = td
        self.cursor = (self.cursor + f) % self.capacity
        self.written += f

    def draw(self, batch_size: int) -> torch.Tensor:
        """One seed's sample indices, from torch's (swapped-in) generator."""
        return torch.randint(0, len(self), (batch_size,))

    def gather(self, index: torch.Tensor) -> TensorDictBase:
        """The transitions at ``index`` ``(S, B)``: row s from seed s's buffer."""
        if self.data is None:
            raise RuntimeError("StackedReplay.gather before any extend")
        if self._rows is None or self._rows.shape != index.shape:
            self._rows = torch.arange(self.n_seeds)[:, None].expand(index.shape)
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
        self.in_keys = list(first.in_keys)
        self.out_keys = [(g, "action") for g in trainer.groups]
        self.armed = False

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write every group's ``(group, "action")`` for every env copy."""
        tr = self._trainer
        n_seeds = tensordict.shape[0]
        outs: list[TensorDictBase | None] = [None] * n_seeds
        sub = tensordict.select(*self.in_keys)
        if not self.armed:
            # While the Collector is built (torch's generator is restored afterwards): the
            # same modules, so the Collector sizes its buffers with the same dtypes.
            for s in range(n_seeds):
                outs[s] = tr.policies[s](sub[s])
        else:
            for s in tr.running():
                tr.sync(s, actor_only=True)
                torch.set_rng_state(tr.rng[s])
                outs[s] = tr.policies[s](sub[s])
                tr.rng[s] = torch.get_rng_state()
        for g in tr.groups:
            live = [o.get((g, "action")) for o in outs if o is not None]
            zero = (
                live[0].new_zeros(live[0].shape)
                if live
                else torch.zeros(1, tr.system.control_dim, dtype=torch.float32)
            )
            tensordict.set(
                (g, "action"),
                torch.stack([zero if o is None else o.get((g, "action")) for o in outs]),
            )
        return tensordict


class _Seed:
    """Per-seed bookkeeping of a lockstep run (what ``runner._run`` keeps in locals)."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.status, self.message = "running", ""
        self.curve: list[dict[str, Any]] = []
        self.returns: list[float] = []
        self.result: TrainResult | None = None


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
    ) -> None:
        from torchrl.collectors import Collector

        self.system, self.cls, self.config, self.train_cfg = system, cls, config, train_cfg
        self.groups = list(system.region_names)
        self.frames = int(config.frames_per_batch)
        total = int(train_cfg.episodes) * system.horizon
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
            env1 = make_env(system.id, "native", random_x0=train_cfg.random_x0, seed=seed)
            policy = core.exploration_policy(env1)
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
        self._loss = _vmapped_loss(self.cores[0].losses[0], self.cores[0].loss_terms)
        self.start = time.perf_counter()
        self.eval_time = 0.0
        self.episodes = self.steps = 0

    def sync(self, s: int, actor_only: bool = False) -> None:
        """Bring seed ``s``'s own core up to date (nothing to do here)."""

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
        self.sync(s)
        ev = evaluate(self.system, core, self.train_cfg.max_abs_state)
        self.eval_time += time.perf_counter() - t0
        row = curve_row(
            ev,
            core.agent_stats(),
            self.episodes,
            self.steps,
            time.perf_counter() - self.start,
            seed.returns,
        )
        if not final or not seed.curve or seed.curve[-1]["episode"] != self.episodes:
            seed.curve.append(row)
        seed.returns.clear()
        return ev

    def finish(self, s: int, status: str, message: str, meta: dict[str, Any]) -> None:
        """End seed ``s`` with ``status`` (its final evaluation is taken now)."""
        seed = self.seeds[s]
        seed.status, seed.message = status, message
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
            self.system, [s.seed for s in self.seeds], random_x0=self.train_cfg.random_x0
        )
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
        running = torch.zeros(n_seeds, dtype=torch.float64)
        g0 = self.groups[0]
        try:
            for batch in collector:
                x = torch.stack([batch["next", g, "observation"] for g in self.groups], 1)
                x = x.reshape(n_seeds, -1, x.shape[-1])
                finite = torch.isfinite(x).flatten(1).all(1)
                big = x[..., :-1].abs().flatten(1).amax(1) > cfg.max_abs_state
                for s in self.running():
                    if not bool(finite[s]) or bool(big[s]):
                        message = f"state left |x| <= {cfg.max_abs_state}"
                        self.finish(s, "diverged", message, meta)
                if not self.running():
                    break
                self.observe(batch, meta)
                if not self.running():
                    break
                reward = batch["next", g0, "reward"].reshape(n_seeds, -1)
                done = batch["next", "done"].reshape(n_seeds, -1)
                self.steps += reward.shape[1]
                for t in range(reward.shape[1]):
                    running += reward[:, t].double()
                    finished = done[:, t]
                    if bool(finished.any()):
                        if not bool(finished.all()):
                            raise RuntimeError("lockstep: the env copies left step")
                        for s in self.running():
                            self.seeds[s].returns.append(float(running[s]))
                        running.zero_()
                        self.episodes += 1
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
        self.optimizers = self.cores[0].make_optimizers(
            SimpleNamespace(
                actor_network_params=self.stacked["actor_network_params"],
                value_network_params=self.stacked["value_network_params"],
            )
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
        keys = list(self.stacked.keys(True, True))
        self._pairs: list[list[tuple[str, torch.Tensor, torch.Tensor]]] = []
        for core in self.cores:
            own = TensorDict.from_module(core.losses[0])
            self._pairs.append([(k, own.get(k).data, self.stacked.get(k).data) for k in keys])
        capacity = min(int(config.buffer_size), self.total_frames)
        self.replay = StackedReplay(len(self.seeds), capacity)

    @torch.no_grad()
    def sync(self, s: int, actor_only: bool = False) -> None:
        """Copy seed ``s``'s slice of the stacked parameters into its own core."""
        pairs = self._pairs[s]
        if actor_only:
            pairs = [p for p in pairs if p[0][0] == "actor_network_params"]
        torch._foreach_copy_([dst for _, dst, _ in pairs], [src[s] for _, _, src in pairs])

    def observe(self, batch: TensorDictBase, meta: dict[str, Any]) -> None:
        """Store every copy's transitions, then run the planned updates of all seeds."""
        steps = read_steps(batch, self.groups)
        n_seeds, frames = steps.active.shape
        td = self.cores[0].builder(steps)[0]  # "step" transitions: (S * F) rows, seed-major
        if td is None or td.shape[0] != n_seeds * frames:
            raise RuntimeError("lockstep: expected one transition per step and copy")
        self.replay.extend(td.reshape(n_seeds, frames))
        counts = set()
        for s in self.running():
            self.cores[s].record_stored(0, frames, frames)
            counts.add(self.cores[s].planned_updates(0, frames, len(self.replay)))
        if len(counts) > 1:
            raise RuntimeError(f"lockstep: the seeds planned different updates {counts}")
        for _ in range(counts.pop() if counts else 0):
            self.update(meta)
            if not self.running():
                return

    def update(self, meta: dict[str, Any], clock: dict[str, float] | None = None) -> None:
        """One update of every running seed: vmapped DDPGLoss, Adam, soft targets.

        With ``clock``, the phases' wall times are added to it (as :func:`_add_phases`).
        """
        pc = time.perf_counter
        t0 = pc()
        batch_size = int(self.config.batch_size)
        index = torch.zeros(len(self.seeds), batch_size, dtype=torch.int64)
        live = self.running()
        for s in live:
            torch.set_rng_state(self.rng[s])
            index[s] = self.replay.draw(batch_size)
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
    """Per-region learners (SMADDPG, IDDPG): each seed keeps its own core (buffers,
    transition builder, Adam, target updaters, all the plain path's objects); what is
    batched across seeds is the collection and, for each round of updates (at most one
    learner per seed, in the plain path's order), one vmapped ``DDPGLoss`` forward and
    backward over the round's learners, whose parameters are stacked for it. Each learner
    then steps its own Adam and target updater: only the learners that update move."""

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self._own = [[TensorDict.from_module(loss) for loss in core.losses] for core in self.cores]
        self._trainable = [
            k for k, v in self._own[0][0].items(True, True) if isinstance(v, nn.Parameter)
        ]
        self._step_keys = step_keys(self.groups)
        # "next_region" targets read the networks of the seed's other learners: computed
        # by each learner's own FiniteHorizonTarget (bitwise the plain targets), then given
        # to the vmapped loss with the sample.
        self._given = self.config.bootstrap != "own"
        if self._given:
            core = self.cores[0]
            self._loss = _vmapped_loss(core.losses[0], core.loss_terms, given_target=True)

    def observe(self, batch: TensorDictBase, meta: dict[str, Any]) -> None:
        """Store each running seed's transitions (its own buffers), then its updates in
        rounds: the r-th update of every seed (in the plain order) in round r."""
        plans: dict[int, Any] = {}
        batch = batch.select(*self._step_keys)  # what DDPGCore.store reads, once
        for s in self.running():
            core = self.cores[s]
            plans[s] = self._plan(core, core.store(batch[s]))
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
    def _plan(core: DDPGCore, turns: list[int]) -> Any:
        # Lazily, as DDPGCore.observe: learner i's count is planned after i - 1's updates.
        for i, n_turns in enumerate(turns):
            for _ in range(core.planned_updates(i, n_turns, len(core.buffers[i]))):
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
        samples = []
        for s, i in round_:
            torch.set_rng_state(self.rng[s])
            samples.append(self.cores[s].buffers[i].sample())
            self.rng[s] = torch.get_rng_state()
        params = torch.stack([self._own[s][i].detach() for s, i in round_])
        for key in self._trainable:
            params.get(key).requires_grad_(True)
        if self._given:
            for (s, i), sample in zip(round_, samples, strict=True):
                estimator = self.cores[s].losses[i].value_estimator
                sample.set("given_target", estimator.value_estimate(sample))
        t1 = pc()
        total = self._loss(params, torch.stack(samples))
        finite = torch.isfinite(total).tolist()
        for k, (s, i) in enumerate(round_):
            if not finite[k]:
                agent = self.cores[s].agent_names[i]
                message = f"agent {agent}: non-finite loss {float(total[k])}"
                self.finish(s, "nan_loss", message, meta)
        t2 = pc()
        total.sum().backward()
        t3 = pc()
        optim = target = 0.0
        for k, (s, i) in enumerate(round_):
            if self.seeds[s].status != "running":
                continue
            core, own = self.cores[s], self._own[s][i]
            a = pc()
            for key in self._trainable:
                own.get(key).grad = params.get(key).grad[k]
            for opt in core.optimizers[i]:
                opt.step()
            b = pc()
            core.updaters[i].step()
            core.record_update(i)
            optim += b - a
            target += pc() - b
        if clock is not None:
            _add_phases(clock, t0, t1, t2, t3, optim, target, pc())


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
) -> list[TrainResult]:
    """Train ``algo`` on ``env_id`` for every seed of ``seeds`` side by side.

    Same arguments as :func:`~switched_marl.algorithms.runner.train` (``seeds`` instead of
    ``seed``; ``outs``: one output folder per seed, or None; no logger or progress bar).
    Returns one :class:`~switched_marl.algorithms.runner.TrainResult` per seed, in order,
    as ``train`` would for that seed alone (module docstring: same runs to floating-point
    tolerance). Each summary also has ``"lockstep"``: the group's seeds and the seed's
    share of the group's wall time. Raises ``ValueError`` for an unsupported configuration
    (:func:`lockstep_unsupported`) or bad ``seeds``/``outs``.
    """
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct and non-empty, got {seeds!r}")
    if outs is not None and len(outs) != len(seeds):
        raise ValueError(f"outs must have one entry per seed ({len(seeds)}), got {len(outs)}")
    system = load_system(env_id)
    cls, name, preset = resolve_algorithm(algo, preset)
    config, train_cfg = resolve(cls.config_class, env_id, preset, overrides, train_overrides)
    reason = lockstep_unsupported(cls, config, train_cfg, backend)
    if reason is not None:
        raise ValueError(f"lockstep training does not support this run: {reason}")
    old_threads = torch.get_num_threads()
    old_rng, old_py = torch.get_rng_state(), random.getstate()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        stacked = config.agents == "single" and config.transitions == "step"
        trainer_cls = _StackedLockstep if stacked else _PerLearnerLockstep
        trainer = trainer_cls(system, cls, config, train_cfg, seeds)
        meta = {"name": name, "cls": cls, "backend": backend, "preset": preset}
        results = trainer.run(meta)
    finally:
        torch.set_num_threads(old_threads)
        torch.set_rng_state(old_rng)
        random.setstate(old_py)
    for out, res in zip(outs or [None] * len(results), results, strict=True):
        if out is not None:
            Path(out).mkdir(parents=True, exist_ok=True)
            write_outputs(Path(out), res.summary, res.curve, res.algorithm)
    return results

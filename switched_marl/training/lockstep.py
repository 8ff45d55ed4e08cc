"""The lockstep engine: S rows (seeds, and per-row hyperparameters) of one DDPG-family
(env, algorithm) trained side by side in one process, each row the run it would be alone.

What is shared, and what is kept per row:

- **Env**: one native batched env with S x ``num_envs`` copies (:class:`SeedCopiesEnv`),
  each row's random starts from its own generator.
- **Learners**: one :class:`~switched_marl.algorithms.ddpg.DDPGCore` per row, built with
  the row's own config exactly as the plain engine builds it (torch seeded, then the
  constructor, then its env and collector), so initialisation is the plain run's.
- **Acting**: each row's own exploration policy (its own noise scale and schedule), or all
  rows' actors in one stacked call (:class:`~switched_marl.training.acting.BatchedActing`)
  with each row's noise drawn as its policy would; each row's torch generator state is
  swapped in around its draws, in the plain order.
- **Parameters**: one stacked TensorDict; each row's modules are views of their rows, so
  acting, evaluation and the returned state dicts see every update without a copy.
- **Update**: one stacked ``DDPGLoss`` forward and backward over the rows
  (:func:`~switched_marl.training.rowwise.stacked_loss`), then torch's Adam on the rows,
  each with its own learning rates (:class:`~switched_marl.training.rowwise.RowAdam`
  where rows differ), and soft targets with each row's ``tau``. Per-region learners
  (SMADDPG, IDDPG) update in rounds of at most one learner per row
  (:class:`~switched_marl.training.per_learner.PerLearnerEngine`); a single learner per
  row updates every row at once (:class:`StackedEngine`).

Same results: acting, storing and sampling are bitwise the plain engine's; batched matrix
products and fused Adam round differently (~1e-7 relative in float32), so each row equals
its own plain run to floating-point tolerance (``tests/test_train_throughput.py`` checks it
in float64). Rows may differ only in :data:`ROW_FIELDS`.
"""

from __future__ import annotations

import dataclasses
import random
import time
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from switched_marl.algorithms.ddpg import DDPGConfig, DDPGCore, adam_flags
from switched_marl.algorithms.ddpg.transitions import read_steps
from switched_marl.training.acting import BatchedActing, LockstepPolicy
from switched_marl.training.checkpoint import (
    core_state,
    load_core_state,
    load_module_values,
    module_values,
)
from switched_marl.training.env import SeedCopiesEnv, with_env_transforms
from switched_marl.training.loop import StopSlot
from switched_marl.training.plain import PlainEngine
from switched_marl.training.replay import StackedReplay
from switched_marl.training.rowwise import (
    RowAdam,
    adam_hyper,
    alias_rows,
    lerp_rows,
    own_rows,
    soft_pairs,
    stacked_loss,
)

__all__ = [
    "ROW_FIELDS",
    "LockstepEngine",
    "StackedEngine",
    "engine_class",
    "lockstep_unsupported",
    "row_mismatch",
    "rows_by",
]

#: DDPGConfig fields in which the rows of one lockstep group may differ (besides the seed).
ROW_FIELDS = (
    "actor_lr",
    "critic_lr",
    "lr_schedule",
    "lr_final",
    "tau",
    "noise",
    "noise_schedule",
    "noise_final",
    "ou_theta",
    "gamma",
    "value_scale",
)


def lockstep_unsupported(
    cls: Any, config: Any, train_cfg: Any, backend: str = "native"
) -> str | None:
    """Why ``cls`` with ``config`` cannot train in lockstep, or None if it can."""
    if not (isinstance(cls, type) and issubclass(cls, DDPGCore)):
        return f"{getattr(cls, '__name__', cls)!r} is not a DDPGCore algorithm"
    if not cls.lockstep:
        return cls.lockstep_reason or f"{cls.__name__} sets lockstep = False"
    if not isinstance(config, DDPGConfig):
        return f"config is a {type(config).__name__}, not a DDPGConfig"
    if backend != "native":
        return f"backend={backend!r}: lockstep needs the native batched env"
    return None


def row_mismatch(
    configs: Sequence[DDPGConfig], row_fields: Sequence[str] | None = None
) -> str | None:
    """Why the row configs ``configs`` cannot share one lockstep group, or None if they
    can: they may differ only in ``row_fields`` (default :data:`ROW_FIELDS`) and must be
    of one class."""
    fields_ok = ROW_FIELDS if row_fields is None else tuple(row_fields)
    first = configs[0]
    for config in configs[1:]:
        if type(config) is not type(first):
            return f"rows mix {type(first).__name__} and {type(config).__name__} configs"
    for f in dataclasses.fields(first):
        if f.name in fields_ok:
            continue
        values = {repr(getattr(c, f.name)) for c in configs}
        if len(values) > 1:
            return (
                f"rows differ in {f.name!r} ({', '.join(sorted(values))}); rows of one "
                f"lockstep group may differ only in {', '.join(fields_ok)}"
            )
    return None


class LockstepEngine:
    """The lockstep engine of one (env, algorithm) over S rows (module docstring).

    The base builds the rows' cores, policies and generator states, the env over all rows
    and its collector; :class:`StackedEngine` (one learner per row) and
    :class:`~switched_marl.training.per_learner.PerLearnerEngine` (per-region learners)
    implement :meth:`observe`.
    """

    def __init__(
        self,
        system: Any,
        cls: type,
        configs: Sequence[DDPGConfig],
        train_cfg: Any,
        seeds: Sequence[int],
        adam: str = "fused",
        loss: str = "rowwise",
    ) -> None:
        config = configs[0]
        #: how the stacked loss runs (``train_lockstep``'s ``loss``, validated there)
        self.loss_impl = loss
        self.system, self.cls, self.config, self.train_cfg = system, cls, config, train_cfg
        #: torch's Adam implementation for the stacked steps (``train_lockstep``'s ``adam``)
        self.adam_impl = config.adam_impl if adam == "config" else adam
        self.groups = list(system.region_names)
        #: the env layout of every row's env (the class's ``group_map``, as the plain engine)
        self.group_map = getattr(cls, "group_map", "one_group_per_agent")
        self.seeds = [int(s) for s in seeds]
        self.live = [True] * len(self.seeds)
        self.cores: list[DDPGCore] = []
        self.policies: list[TensorDictModuleBase] = []
        self.rng: list[torch.Tensor] = []
        for seed, row_config in zip(self.seeds, configs, strict=True):
            # The plain engine: seed, build, then its env and Collector (which draws from
            # torch's generator while it is built); the state after that is the row's.
            random.seed(seed)
            torch.manual_seed(seed)
            core = cls(system, row_config, seed=seed)
            plain = PlainEngine(system, core, row_config, train_cfg, seed, "native")
            plain.collector().shutdown()
            self.layout = plain.layout
            self.cores.append(core)
            self.policies.append(plain.policy)
            self.rng.append(torch.get_rng_state())
        #: env copies per row (``num_envs``), frames per row and collected batch, and the
        #: run's frame budget per row: the plain engine's
        self.copies, self.frames, self.total_frames = plain.copies, plain.frames, plain.total_frames
        #: the stacked loss over rows (each subclass builds it: :func:`stacked_loss`)
        self._loss: Any = None
        #: the collection policy over all rows at once, where it applies (the subclasses
        #: set it once their parameter rows exist)
        self.batched_policy: BatchedActing | None = None
        #: per row, its soft-update weight ``1 - eps`` (``tau``, one per row's learners)
        self.lerp_weights = [1 - core.updaters[0].eps for core in self.cores]
        self._stop: StopSlot | None = None
        self._start = time.perf_counter()

    def running(self) -> list[int]:
        """Indices of the rows still training."""
        return [i for i, live in enumerate(self.live) if live]

    def stop(self, s: int, status: str, message: str) -> None:
        """End row ``s`` through the loop (which calls :meth:`release`)."""
        if self._stop is None:
            raise RuntimeError("lockstep: stop() outside observe()")
        self._stop(s, status, message)

    def release(self, slot: int) -> None:
        """Row ``slot`` stopped: its modules get their own copies of their rows (the stacked
        rows may still move) and its slot idles (zero actions, ignored updates)."""
        self.live[slot] = False
        for loss in self.cores[slot].losses:
            own_rows(loss)

    def summary_extra(self, slot: int) -> dict[str, Any]:
        """``"lockstep"``: the group's seeds and the row's share of the group's wall time."""
        wall = time.perf_counter() - self._start
        share = round(wall / len(self.seeds), 3)
        return {"lockstep": {"seeds": list(self.seeds), "wall_time_s_share": share}}

    def collector(self) -> Any:
        """One TorchRL ``Collector`` over every row's env copies (:class:`SeedCopiesEnv`)."""
        from torchrl.collectors import Collector

        env = SeedCopiesEnv(
            self.system,
            self.seeds,
            random_x0=self.train_cfg.random_x0,
            copies=self.copies,
            group_map=self.group_map,
        )
        self._env = env  # its start-state generators are part of a checkpoint
        env = with_env_transforms(env, self.cores[0])
        policy = LockstepPolicy(self)
        saved = torch.get_rng_state()
        collector = Collector(
            env,
            policy,
            frames_per_batch=self.frames * len(self.seeds),
            total_frames=self.total_frames * len(self.seeds),
            auto_register_policy_transforms=False,
        )
        torch.set_rng_state(saved)
        policy.armed = True
        self._start = time.perf_counter()
        return collector

    def fingerprint(self) -> str:
        """What determines this group's training (:func:`~switched_marl.training.checkpoint.
        fingerprint`), to match a checkpoint to it."""
        from switched_marl.training.checkpoint import fingerprint

        configs = [core.config for core in self.cores]
        options = (type(self).__name__, self.adam_impl, self.loss_impl)
        return fingerprint(self.system, self.cls, configs, self.train_cfg, self.seeds, options)

    def checkpoint_unsupported(self) -> str | None:
        """Why this group cannot be checkpointed, or None if it can."""
        if any(core.config.n_steps != 1 for core in self.cores):
            return (
                "checkpoints need n_steps = 1 (TorchRL's MultiStepTransform keeps the last "
                "steps of each env copy across batches)"
            )
        return None

    def checkpoint_state(self) -> dict[str, Any]:
        """Everything the rest of the run depends on (besides the loop's and the
        collector's own state): see :mod:`~switched_marl.training.checkpoint`."""
        return {
            "rng": [r.clone() for r in self.rng],
            "live": list(self.live),
            "cores": [core_state(core) for core in self.cores],
            "own": {
                s: [module_values(loss) for loss in self.cores[s].losses]
                for s, live in enumerate(self.live)
                if not live
            },
            "env_rngs": [g.get_state() for g in self._env.copy_rngs],
            "replay": self.replay.state_dict(),
            "learners": self.learner_state(),
            "elapsed": time.perf_counter() - self._start,
        }

    def restore_state(self, state: dict[str, Any]) -> None:
        """Load :meth:`checkpoint_state`'s ``state`` into this freshly built group (after
        :meth:`collector`)."""
        self.load_learner_state(state["learners"])
        self.replay.load_state_dict(state["replay"])
        self.rng = [r.clone() for r in state["rng"]]
        self._start = time.perf_counter() - state["elapsed"]
        for core, saved in zip(self.cores, state["cores"], strict=True):
            load_core_state(core, saved)
        for g, saved in zip(self._env.copy_rngs, state["env_rngs"], strict=True):
            g.set_state(saved)
        for s, values in state["own"].items():
            self.release(s)  # the stopped row's own copies, then its saved values
            for loss, saved in zip(self.cores[s].losses, values, strict=True):
                load_module_values(loss, saved)

    def learner_state(self) -> dict[str, Any]:
        """The stacked parameters and optimiser states (each subclass's own)."""
        raise NotImplementedError

    def load_learner_state(self, state: dict[str, Any]) -> None:
        """Load :meth:`learner_state`'s ``state``, in place."""
        raise NotImplementedError

    def observe(self, batch: TensorDictBase, stop: StopSlot) -> dict[str, float]:
        """The rows' schedules (as ``DDPGCore.observe``, before the batch's updates), then
        :meth:`learn`."""
        self._stop = stop
        for s in self.running():
            self.cores[s].apply_lr_schedule()
            self.cores[s].frames_seen += self.frames
            self.cores[s].apply_noise_schedule()
        self.learn(batch)
        return {}

    def learn(self, batch: TensorDictBase) -> None:
        """Store every running row's transitions and run its planned updates."""
        raise NotImplementedError


class StackedEngine(LockstepEngine):
    """One learner per row: parameters, Adam and replay stacked over the rows.

    Rows with the same Adam settings (every row, unless their learning rates or lr
    schedules differ) step as one ``torch.optim.Adam`` per network over the stacked
    tensors; otherwise each row steps with its own settings (:class:`RowAdam`). Soft
    targets: one foreach lerp over the stacked tensors, or per distinct ``tau``.
    """

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        config = self.config
        self.stacked = TensorDict.from_modules(*[c.losses[0] for c in self.cores], as_module=True)
        self._nets = ("actor_network_params", "value_network_params")
        uniform = len({_adam_settings(c.config) for c in self.cores}) == 1
        self.optimizers: tuple[torch.optim.Optimizer, ...] = ()
        self.row_adam: list[RowAdam] = []
        if uniform:
            flags = adam_flags(self.adam_impl)
            self.optimizers = tuple(
                torch.optim.Adam(self.stacked[net].values(True, True), lr=lr, **flags)
                for net, lr in zip(self._nets, (config.actor_lr, config.critic_lr), strict=True)
            )
        else:
            # the trainable entries (the networks' input maps are buffers, as Adam skips them)
            self.row_adam = [
                RowAdam(
                    [t for t in self.stacked[net].values(True, True) if t.requires_grad],
                    len(self.seeds),
                )
                for net in self._nets
            ]
        self._sources: list[torch.Tensor] = []
        self._targets: list[torch.Tensor] = []
        pairs: list[tuple[Any, Any]] = []
        for name in self._nets:
            src, tgt = self.stacked[name], self.stacked[f"target_{name}"]
            for key in src.keys(True, True):
                self._sources.append(src.get(key).data)
                self._targets.append(tgt.get(key).data)
                pairs.append(((name, *_key(key)), (f"target_{name}", *_key(key))))
        self._soft = soft_pairs(self.stacked, pairs, len(self.seeds))
        # each row's own modules view its slice: acting, evaluation and the returned
        # state dicts see every update without a copy
        alias_rows([c.losses[0] for c in self.cores], self.stacked)
        if BatchedActing.applies(self):
            rows = self.stacked["actor_network_params"].detach()
            self.batched_policy = BatchedActing(self, rows, per_region=False)
        capacity = min(int(config.buffer_size), self.total_frames)
        self.replay = StackedReplay(len(self.seeds), capacity)
        core = self.cores[0]
        self._loss = stacked_loss(core.losses[0], core.loss_terms, self.loss_impl)
        #: (rows, builder) per distinct gamma: the rows' transitions, built by the first
        #: such row's own builder (every builder sees every batch)
        self._builders = [
            (rows, self.cores[rows[0]].builder) for rows in rows_by(self.cores, "gamma")
        ]

    def learner_state(self) -> dict[str, Any]:
        """The stacked parameters (targets and buffers too) and the Adam states."""
        return {
            "params": module_values(self.stacked),
            "optimizers": [opt.state_dict() for opt in self.optimizers],
            "row_adam": [adam.state_dict() for adam in self.row_adam],
        }

    def load_learner_state(self, state: dict[str, Any]) -> None:
        """Load :meth:`learner_state`'s ``state`` in place (the rows' modules view it)."""
        load_module_values(self.stacked, state["params"])
        for opt, saved in zip(self.optimizers, state["optimizers"], strict=True):
            opt.load_state_dict(saved)
        for adam, saved in zip(self.row_adam, state["row_adam"], strict=True):
            adam.load_state_dict(saved)

    def learn(self, batch: TensorDictBase) -> None:
        """Store every copy's transitions, then run the planned updates of all rows."""
        if self.optimizers:
            # the learning rates the rows' own optimisers were given
            # (DDPGCore.apply_lr_schedule; the rows are in step, so one rate per network)
            rates = self.cores[self.running()[0]].optimizers[0]
            for opt, own in zip(self.optimizers, rates, strict=True):
                for group in opt.param_groups:
                    group["lr"] = own.param_groups[0]["lr"]
        steps = read_steps(batch, self.layout)
        n_seeds, frames = len(self.seeds), self.frames
        # "step" transitions, copy-major, so row s's are a block, in its own batched env's
        # order: one per step and copy, or with n_steps > 1 the same number per copy (the
        # copies step in time together), once n - 1 later steps are in
        td, per_seed = None, 0
        for rows, builder in self._builders:  # one builder per distinct gamma
            built, _, copy = builder.build(steps)
            if built is None:
                continue
            per_seed = built.shape[0] // n_seeds
            seed_of = copy.reshape(n_seeds, -1) // self.copies
            if per_seed * n_seeds != built.shape[0] or not bool(
                (seed_of == torch.arange(n_seeds)[:, None]).all()
            ):
                raise RuntimeError("lockstep: expected the same transitions per copy")
            built = built.reshape(n_seeds, per_seed)
            if td is None:
                td = built
            else:
                index = torch.tensor(rows)
                td[index] = built[index]
        if td is not None:
            self.replay.extend(td)
        counts = set()
        for s in self.running():
            self.cores[s].record_stored(0, frames, per_seed)
            counts.add(self.cores[s].planned_updates(0, frames, self.replay.length(s)))
        if len(counts) > 1:
            raise RuntimeError(f"lockstep: the rows planned different updates {counts}")
        for _ in range(counts.pop() if counts else 0):
            self.update()
            if not self.running():
                return

    def update(self) -> None:
        """One update of every running row: stacked DDPGLoss, Adam, soft targets."""
        batch_size = int(self.config.batch_size)
        index = torch.zeros(len(self.seeds), batch_size, dtype=torch.int64)
        live = self.running()
        for s in live:
            torch.set_rng_state(self.rng[s])
            index[s] = self.replay.draw(s, batch_size)
            self.rng[s] = torch.get_rng_state()
        sample = self.replay.gather(index)
        total = self._loss(self.stacked, sample)
        finite = torch.isfinite(total).tolist()
        for s in live:
            if not finite[s]:
                agent = self.cores[s].agent_names[0]
                message = f"agent {agent}: non-finite loss {float(total[s])}"
                self.stop(s, "nan_loss", message)
        for opt in self.optimizers:
            opt.zero_grad(set_to_none=True)
        for adam in self.row_adam:
            for tensor in adam.tensors:
                tensor.grad = None
        total.sum().backward()
        live = self.running()
        if self.optimizers:
            for opt in self.optimizers:
                opt.step()
        else:
            with torch.no_grad():
                for g, adam in enumerate(self.row_adam):
                    hypers = [
                        adam_hyper(self.cores[s].optimizers[0][g].param_groups[0], self.adam_impl)
                        for s in live
                    ]
                    adam.step(live, [adam.grads(s) for s in live], hypers)
        if len(set(self.lerp_weights)) == 1:
            torch._foreach_lerp_(self._targets, self._sources, self.lerp_weights[0])
        else:
            lerp_rows(self._soft, self.lerp_weights, live)
        for s in self.running():
            self.cores[s].record_update(0)


def _key(key: Any) -> tuple[Any, ...]:
    return key if isinstance(key, tuple) else (key,)


def rows_by(cores: Sequence[DDPGCore], field: str) -> list[list[int]]:
    """The row indices of ``cores`` grouped by their config's ``field``, in first-seen order."""
    groups: dict[Any, list[int]] = {}
    for s, core in enumerate(cores):
        groups.setdefault(getattr(core.config, field), []).append(s)
    return list(groups.values())


def _adam_settings(config: DDPGConfig) -> tuple[Any, ...]:
    """The config fields that set a learner's Adam steps (its rates and their schedule)."""
    return (config.actor_lr, config.critic_lr, config.lr_schedule, config.lr_final)


def engine_class(config: DDPGConfig) -> type[LockstepEngine]:
    """The lockstep engine for ``config``: :class:`StackedEngine` for one learner with step
    transitions, else :class:`PerLearnerEngine`."""
    from switched_marl.training.per_learner import PerLearnerEngine

    stacked = config.agents == "single" and config.transitions == "step"
    return StackedEngine if stacked else PerLearnerEngine

"""The plug-in interface: the :class:`Algorithm` protocol the training loop drives.

Built-in algorithms (DDPG, SMADDPG, IDDPG, TD3, ...) implement this protocol exactly as a
third-party algorithm would; nothing in the training loop, the evaluation or the CLI knows more about them.

How the training loop drives an algorithm (``switched_marl.training``, plain engine)::

    config = Algo.config_class(**preset_overrides)        # a dataclass, defaults documented
    algo = Algo(system, config, seed=seed)                # torch is seeded before this call
    env = make_env(id, group_map=Algo.group_map)          # optional class attribute, default
                                                          #   "one_group_per_agent"
    env = TransformedEnv(env, *algo.env_transforms())     # optional (if defined and non-empty)
    algo.set_training_budget(total_frames)                # optional (if defined): the run's
                                                          #   env frames, for schedules
    policy = algo.exploration_policy(env)                 # goes into torchrl's Collector
    for batch in Collector(env, policy, frames_per_batch=config.frames_per_batch, ...):
        metrics = algo.observe(batch)                     # store transitions and update
        ...                                               # every N episodes:
        u = algo.act(observation, region)                 #   deterministic evaluation
    algo.agent_stats(); algo.state_dicts()                # reported and saved

The env is any TorchRL env with the layout of ``PettingZooWrapper(aec_env(id),
use_mask=True, categorical_actions=False, group_map=...)``. With the default group map
(``"one_group_per_agent"``): one group per region (named as the region),
``(g, "observation")`` = float32 ``[x, t]``, ``(g, "mask")`` marking the acting region,
``(g, "action")`` written by the policy for every group, ``("next", g, "reward")`` the team
reward ``-L dt``, and root ``("next", "done")`` at the horizon. With
``group_map = "all_in_one_group"`` (TorchRL's ``MarlGroupMapType.ALL_IN_ONE_GROUP``, which
the built-in algorithms ask for) the same entries live in one group with an agent
dimension, agent i = region i (:class:`EnvLayout` reads either).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:  # annotations only: the configs and presets load without torch
    import torch
    from tensordict import TensorDictBase
    from tensordict.nn import TensorDictModuleBase

__all__ = [
    "KINDS",
    "LEARNER",
    "MODEL_BASED",
    "Algorithm",
    "AlgorithmConfig",
    "EnvLayout",
    "RowAlgorithm",
    "TrainConfig",
    "TrainingStopped",
    "algorithm_kind",
    "check_rows",
    "is_row_native",
    "row_mismatch",
]

#: ``kind`` of an algorithm that learns from collected experience (the default)
LEARNER = "learner"
#: ``kind`` of a controller that knows the card's dynamics and never trains (zero control,
#: LQR, MPC): ``switched-marl train`` and ``bench`` run one evaluation episode of it, and
#: every leaderboard shows it in its own block, outside the learners' statistics
MODEL_BASED = "model-based"
KINDS = (LEARNER, MODEL_BASED)


@dataclass
class AlgorithmConfig:
    """Fields every algorithm config has (subclass it and add your own).

    Attributes:
        frames_per_batch: environment steps collected between two calls of
            :meth:`Algorithm.observe`. 1 reproduces the paper's regime (update after every
            environment step); the horizon N gives a per-episode regime.
    """

    frames_per_batch: int = 1


@dataclass
class TrainConfig:
    """Settings of the training run itself (the ``[train]`` table of a preset).

    Attributes:
        episodes: training episodes (the paper: 1000).
        eval_every: evaluate the deterministic policy every this many episodes (and at
            the end); 0 evaluates only at the end.
        random_x0: train from random start states drawn from the card's
            ``x0_distribution`` (the paper trains from the fixed x0; evaluation always
            starts at the card's x0).
        x0_low, x0_high: with ``random_x0``, the corners of the uniform training-start box
            instead of the card's (either one alone replaces that corner). One number per
            state dimension; the box must lie inside the card's domain. The algorithm
            sees the system with this box as its ``x0_distribution`` (so its input
            normalisation follows it); evaluation and the reference are unchanged.
        max_abs_state: a collected state with a larger absolute entry (or a non-finite
            one) ends the run with reason ``"diverged"``.
        num_envs: independent env copies collected side by side (native backend only).
            Each collected batch then holds ``frames_per_batch`` steps of every copy and
            the updates for all of them (``updates_per_step`` per step and copy). 1 (the
            default) is the paper's single env; more copies cut the collection cost per
            env step, which dominates on CPU, in a per-episode-like regime.
    """

    episodes: int = 1000
    eval_every: int = 50
    random_x0: bool = False
    x0_low: tuple[float, ...] | None = None
    x0_high: tuple[float, ...] | None = None
    max_abs_state: float = 1e6
    num_envs: int = 1

    def __post_init__(self) -> None:
        if int(self.num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs!r}")
        for name in ("x0_low", "x0_high"):
            value = getattr(self, name)
            if value is None:
                continue
            if not self.random_x0:
                raise ValueError(f"{name} = {value!r} needs random_x0 = true")
            if (
                not isinstance(value, list | tuple)
                or not value
                or not all(
                    isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                    for v in value
                )
            ):
                raise ValueError(f"{name} must be a list of finite numbers, got {value!r}")
            setattr(self, name, tuple(float(v) for v in value))

    def training_system(self, system: Any) -> Any:
        """``system`` as training sees it: with the ``x0_low`` / ``x0_high`` box as its
        ``x0_distribution`` (the same object when neither is set).

        Raises ``ValueError`` naming the field and value when a corner has the wrong
        length, the box is empty or inverted, or it leaves the card's domain.
        """
        if self.x0_low is None and self.x0_high is None:
            return system
        if system.x0_distribution is None:
            raise ValueError(f"{system.id}: x0_low / x0_high need a card with x0_distribution")
        card_low, card_high = system.x0_distribution
        corners = []
        for name, given, card in (
            ("x0_low", self.x0_low, card_low),
            ("x0_high", self.x0_high, card_high),
        ):
            if given is not None and len(given) != system.state_dim:
                raise ValueError(
                    f"{system.id}: {name} must have {system.state_dim} entries (one per "
                    f"state dimension), got {list(given)!r}"
                )
            corners.append(np.asarray(card if given is None else given, dtype=np.float64))
        low, high = corners
        if not bool(np.all(low < high)):
            raise ValueError(
                f"{system.id}: x0_low {low.tolist()!r} must be below x0_high {high.tolist()!r} "
                "in every dimension"
            )
        if bool(np.any(low < system.domain_low) or np.any(high > system.domain_high)):
            raise ValueError(
                f"{system.id}: the box x0_low {low.tolist()!r}, x0_high {high.tolist()!r} "
                f"must lie inside the card's domain [{system.domain_low.tolist()!r}, "
                f"{system.domain_high.tolist()!r}]"
            )
        return dataclasses.replace(system, x0_distribution=(low, high))


class TrainingStopped(RuntimeError):
    """Raised by an algorithm (or the runner) to end a run early with a recorded reason.

    ``reason`` is a short machine-readable word (``"nan_loss"``, ``"diverged"``, ...);
    the message says what happened.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@runtime_checkable
class Algorithm(Protocol):
    """What the runner needs from an algorithm (see the module docstring for the loop).

    Class attributes:
        config_class: the config dataclass (a subclass of :class:`AlgorithmConfig`);
            presets are validated against its fields.
        kind: optional, :data:`LEARNER` (the default when absent) or :data:`MODEL_BASED`
            (see :func:`algorithm_kind`).

    The constructor is ``Algo(system, config, *, seed)``; the runner seeds torch's global
    generator with ``seed`` just before calling it.
    """

    config_class: ClassVar[type[AlgorithmConfig]]

    def exploration_policy(self, env: Any) -> TensorDictModuleBase:
        """The behaviour policy for the collector: writes ``(g, "action")`` for every group.

        Noise must be active under ``ExplorationType.RANDOM`` (the collector's default).
        """
        ...

    def observe(self, batch: TensorDictBase) -> dict[str, float]:
        """Consume a collected batch (shape ``[T]`` or ``[B, T]``): store, update.

        Returns scalar training metrics (e.g. mean losses) for the logger. Raise
        :class:`TrainingStopped` to end the run (e.g. a NaN loss).
        """
        ...

    def act(self, observation: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
        """Deterministic controls ``(B, m)`` for float32 observations ``(B, n+1)``.

        ``region`` ``(B,)`` is the index of the region each state lies in (the acting
        agent), so per-region algorithms need not recompute it.
        """
        ...

    def agent_stats(self) -> dict[str, dict[str, int]]:
        """Per agent (region name, or ``"all"`` for a single agent): counts such as
        ``turns``, ``transitions``, ``updates`` and ``skipped_updates``."""
        ...

    def state_dicts(self) -> dict[str, dict[str, torch.Tensor]]:
        """Plain tensor state dicts of the policy (loadable with ``weights_only=True``)."""
        ...


def algorithm_kind(cls: Any) -> str:
    """The ``kind`` class attribute of an algorithm class: :data:`LEARNER` when it has none.

    Raises ``ValueError`` naming the class and value when it is not one of :data:`KINDS`.
    """
    kind = getattr(cls, "kind", LEARNER)
    if kind not in KINDS:
        name = getattr(cls, "__qualname__", repr(cls))
        raise ValueError(f"algorithm {name}: kind must be one of {KINDS}, got {kind!r}")
    return str(kind)


_KINDS = ("one_group_per_agent", "all_in_one_group")


@dataclass(frozen=True)
class EnvLayout:
    """Where each region's entries live in a collected batch.

    Attributes:
        kind: ``"one_group_per_agent"`` (one group per region, in card order, each with a
            group dimension 1) or ``"all_in_one_group"`` (one stacked group whose agent
            dimension holds the regions, agent i = region i).
        groups: the group names: one per region in card order (per-agent), or the one
            stacked group's name (stacked).
        n_agents: number of regions (agents).

    Build one with :meth:`per_agent`, :meth:`stacked` or, from an env, :meth:`of`.
    """

    kind: str
    groups: tuple[str, ...]
    n_agents: int

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"EnvLayout kind must be one of {_KINDS}, got {self.kind!r}")
        if not isinstance(self.groups, tuple) or not all(isinstance(g, str) for g in self.groups):
            raise ValueError(f"EnvLayout groups must be a tuple of str, got {self.groups!r}")
        expected = self.n_agents if self.kind == "one_group_per_agent" else 1
        if self.n_agents < 1 or len(self.groups) != expected:
            raise ValueError(
                f"EnvLayout {self.kind!r} with {self.n_agents} agents needs {expected} "
                f"group name(s), got {self.groups!r}"
            )

    @classmethod
    def per_agent(cls, groups: Sequence[str]) -> EnvLayout:
        """One group per region; ``groups`` lists them in card (region index) order."""
        return cls("one_group_per_agent", tuple(groups), len(groups))

    @classmethod
    def stacked(cls, group: str, n_agents: int) -> EnvLayout:
        """One group ``group`` holding ``n_agents`` agents, agent i = region i."""
        return cls("all_in_one_group", (group,), int(n_agents))

    @property
    def is_stacked(self) -> bool:
        """True for the one-group (stacked) layout."""
        return self.kind == "all_in_one_group"

    @classmethod
    def of(cls, env: Any, region_names: Sequence[str]) -> EnvLayout:
        """The layout of ``env`` (``SwitchedTorchEnv``, ``PettingZooWrapper``,
        ``FastPettingZooWrapper``, or a transformed env forwarding ``group_map``).

        ``env.group_map`` must be either ``{r: [r] for r in region_names}`` (one group per
        agent) or one group listing exactly ``region_names`` in that order (all in one
        group). Anything else raises ``ValueError``.
        """
        names = [str(r) for r in region_names]
        group_map = getattr(env, "group_map", None)
        if not isinstance(group_map, dict) or not group_map:
            raise ValueError(f"env has no group_map dict to read a layout from: {group_map!r}")
        agents = {g: list(a) for g, a in group_map.items()}
        if agents == {r: [r] for r in names}:
            return cls.per_agent(names)
        if len(agents) == 1:
            ((group, members),) = agents.items()
            if members == names:
                return cls.stacked(group, len(names))
        raise ValueError(
            "env.group_map is neither one group per region nor one group of all regions "
            f"in card order {names}: {group_map!r}"
        )


@runtime_checkable
class RowAlgorithm(Protocol):
    """A row-native algorithm: one object trains R runs ("rows") side by side.

    What the built-in actor-critics implement (``switched_marl.algorithms.offpolicy``);
    the loop's row engine (``switched_marl.training.rows``) drives it::

        algo = Algo.from_rows(system, configs, seeds)     # row r: configs[r], seeds[r]
        algo.set_training_budget(total_frames)            # per row
        env = (R x num_envs env copies, row-major, group_map=Algo.group_map)
        policy = algo.exploration_policy(env)             # acts for every row
        for batch in Collector(env, policy, ...):
            algo.observe(batch)                           # every row learns
            algo.take_failures()                          # {row: message}: rows that
                                                          #   stopped (non-finite loss)
            algo.stop_row(r)                              # the loop ended row r
        algo.row(r).act(obs, region); algo.row(r).agent_stats(); algo.row(r).state_dicts()

    Row ``r`` must train as ``Algo(system, configs[r], seed=seeds[r])`` alone would.
    ``row_fields`` names the config fields in which rows may differ. The class is also a
    plain :class:`Algorithm` (R = 1).
    """

    row_fields: ClassVar[tuple[str, ...]]

    @classmethod
    def from_rows(cls, system: Any, configs: Sequence[Any], seeds: Sequence[int]) -> Any:
        """R rows of this algorithm."""
        ...

    def take_failures(self) -> dict[int, str]:
        """Rows stopped by the algorithm since the last call, with a message."""
        ...

    def stop_row(self, row: int) -> None:
        """Row ``row`` has ended: it must not change any more."""
        ...

    def row(self, r: int) -> Any:
        """Row ``r`` as a run: an object with ``act``, ``agent_stats``, ``state_dicts``."""
        ...


def is_row_native(cls: Any) -> bool:
    """Whether ``cls`` trains stacked rows itself (:class:`RowAlgorithm`'s methods)."""
    return isinstance(cls, type) and all(
        callable(getattr(cls, name, None))
        for name in ("from_rows", "take_failures", "stop_row", "row")
    )


def row_mismatch(configs: Sequence[Any], row_fields: Sequence[str]) -> str | None:
    """Why ``configs`` cannot be the rows of one stacked group (they may differ only in
    ``row_fields`` and must be of one class), or None if they can."""
    first = configs[0]
    for config in configs[1:]:
        if type(config) is not type(first):
            return f"rows mix {type(first).__name__} and {type(config).__name__} configs"
    for f in dataclasses.fields(first):
        if f.name in row_fields:
            continue
        values = {repr(getattr(c, f.name)) for c in configs}
        if len(values) > 1:
            return (
                f"rows differ in {f.name!r} ({', '.join(sorted(values))}); rows of one "
                f"stacked group may differ only in {', '.join(row_fields)}"
            )
    return None


def check_rows(
    system: Any,
    configs: Sequence[Any],
    seeds: Sequence[int],
    config_class: type,
    row_fields: Sequence[str],
) -> None:
    """Raise unless ``configs`` and ``seeds`` can be one stacked group of a row-native
    class: one ``config_class`` instance per seed, differing only in ``row_fields``."""
    if not configs or len(configs) != len(seeds):
        raise ValueError(f"need one config per seed, got {len(configs)} and {len(seeds)}")
    for config in configs:
        if not isinstance(config, config_class):
            raise TypeError(f"expected a {config_class.__name__}, got {type(config).__name__}")
    reason = row_mismatch(configs, row_fields)
    if reason is not None:
        raise ValueError(f"{system.id}: {reason}")

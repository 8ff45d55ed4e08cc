"""The training env of a run: the native batched env or the PettingZoo AEC env, with the
algorithm's transforms; the env of a lockstep group (:class:`SeedCopiesEnv`); and reading a
collected batch's next observations."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from switched_marl.algorithms.base import EnvLayout
from switched_marl.envs.torchrl_env import SwitchedTorchEnv
from switched_marl.systems.system import SwitchedSystem

__all__ = ["SeedCopiesEnv", "make_env", "next_observations", "with_env_transforms"]


def make_env(
    env_id: str | SwitchedSystem,
    backend: str = "native",
    *,
    random_x0: bool = False,
    batch_size: tuple[int, ...] = (),
    seed: int | None = None,
    group_map: Any = "one_group_per_agent",
) -> Any:
    """The TorchRL env of ``env_id``: the fast native env or the PettingZoo AEC env.

    ``backend="pettingzoo"`` wraps the real AEC env in TorchRL's ``PettingZooWrapper``
    (through :class:`~switched_marl.envs.torchrl_wrap.FastPettingZooWrapper`, its drop-in
    with the same outputs, 2.6x the steps per second; same key layout, unbatched only). ``"native"`` falls back to it, with a
    warning, while the native env module is not available.

    ``group_map`` picks the key layout of either backend: ``"one_group_per_agent"``
    (default: one group per region) or ``"all_in_one_group"`` (one group ``"agents"`` with
    an agent dimension, agent i = region i), or the ``torchrl.envs.utils.MarlGroupMapType``
    member of that name (passed to the wrapper as that member). Anything else raises
    ``ValueError``. ``EnvLayout.of(env, region_names)`` reads the layout back.
    """
    if backend not in ("native", "pettingzoo"):
        raise ValueError(f"backend must be 'native' or 'pettingzoo', got {backend!r}")
    from torchrl.envs.utils import MarlGroupMapType

    if isinstance(group_map, MarlGroupMapType):
        group_map = group_map.name.lower()
    if group_map not in ("one_group_per_agent", "all_in_one_group"):
        raise ValueError(
            f"{getattr(env_id, 'id', env_id)}: group_map must be 'one_group_per_agent', "
            f"'all_in_one_group' or a MarlGroupMapType member, got {group_map!r}"
        )
    env: Any = None
    if backend == "native":
        try:
            from switched_marl.envs.torchrl_env import SwitchedTorchEnv
        except ImportError as exc:
            warnings.warn(
                f"native TorchRL env unavailable ({exc}); using the PettingZoo backend",
                stacklevel=2,
            )
        else:
            env = SwitchedTorchEnv(
                env_id, batch_size=batch_size, random_x0=random_x0, group_map=group_map
            )
    if env is None:
        if batch_size:
            raise ValueError("the PettingZoo backend is unbatched; use batch_size=()")
        from switched_marl.envs import SwitchedAECEnv
        from switched_marl.envs.torchrl_wrap import FastPettingZooWrapper

        env = FastPettingZooWrapper(  # the raw env: the wrapper resets before it steps
            SwitchedAECEnv(env_id, random_x0=random_x0),
            use_mask=True,
            categorical_actions=False,
            group_map=MarlGroupMapType[group_map.upper()],
        )
    if seed is not None:
        env.set_seed(seed)
    return env


def with_env_transforms(env: Any, algorithm: Any) -> Any:
    """``env`` with the algorithm's ``env_transforms()`` appended (an optional protocol
    method, e.g. TorchRL's ``InitTracker`` for OU noise), or ``env`` itself if none."""
    transforms = algorithm.env_transforms() if hasattr(algorithm, "env_transforms") else []
    if not transforms:
        return env
    from torchrl.envs import Compose, TransformedEnv

    return TransformedEnv(env, Compose(*transforms))


def next_observations(batch: TensorDictBase, layout: EnvLayout) -> torch.Tensor:
    """The next observations of every group (one per region) or agent (stacked) of a
    collected batch, stacked (the divergence check reads them all)."""
    if layout.is_stacked:
        return batch["next", layout.groups[0], "observation"]
    return torch.stack([batch["next", g, "observation"] for g in layout.groups], 1)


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

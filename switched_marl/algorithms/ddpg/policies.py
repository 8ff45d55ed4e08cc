"""Collection policies of the DDPG core: only the active groups' actors run, with TorchRL's
exploration modules (:class:`ActiveGroupPolicy`, :class:`StackedGroupPolicy`)."""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule

__all__ = ["ActiveGroupPolicy", "CollectionPolicy", "StackedGroupPolicy", "noise_scale"]

#: The TorchRL exploration modules whose draws the lockstep engine reproduces row by row.
BATCHED_NOISE = (AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule)


def noise_scale(module: nn.Module) -> torch.Tensor:
    """The scalar multiplier buffer of a TorchRL exploration module: ``sigma`` of
    ``AdditiveGaussianModule`` (its noise is ``N(mean, std) * sigma``), ``eps`` of
    ``OrnsteinUhlenbeckProcessModule`` (its noise is ``eps`` times the OU state). These
    are the buffers TorchRL's own annealing (``module.step(frames)``) writes."""
    if isinstance(module, AdditiveGaussianModule):
        return module.sigma
    if isinstance(module, OrnsteinUhlenbeckProcessModule):
        return module.eps
    raise TypeError(f"not a TorchRL exploration module: {type(module).__name__}")


class CollectionPolicy(TensorDictModuleBase):
    """Base of the core's collection policies; :attr:`batched_form` declares the capability
    the lockstep engine reads (``switched_marl.training.acting.BatchedActing``).

    ``batched_form`` names the stacked computation that reproduces :meth:`forward` draw for
    draw (``"groups"``: one group per region; ``"stacked"``: one group of all regions), or
    is None. A subclass that overrides ``forward`` without declaring its own
    ``batched_form`` gets None: the engine then calls its ``forward`` per row.
    """

    batched_form: ClassVar[str | None] = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "forward" in cls.__dict__ and "batched_form" not in cls.__dict__:
            cls.batched_form = None

    def batched(self) -> bool:
        """Whether the lockstep engine may act for this policy in one stacked call."""
        return self.batched_form is not None


class ActiveGroupPolicy(CollectionPolicy):
    """Collection policy that runs only the groups active in some env copy.

    ``per_group[g]`` computes group ``g``'s action (its actor, then TorchRL's
    ``AdditiveGaussianModule``) for every env copy; it runs only when ``(g, "mask")`` is
    set in at least one copy. Other groups get a zero action of the right shape: the env
    moves the state with the active group's action alone, and the transition builders read
    only the active group's action, so the algorithm is unchanged. To keep the random
    stream of the all-groups policy (and so bitwise the same runs for the same seed), an
    inactive group still draws its exploration noise, with the same ``torch.normal`` call
    on the same shapes as ``AdditiveGaussianModule``; the draw is discarded.
    ``tests/test_algorithms.py`` checks the equality against the stock policy.
    """

    batched_form: ClassVar[str | None] = "groups"

    def __init__(
        self, groups: list[str], per_group: list[TensorDictSequential], control_dim: int
    ) -> None:
        super().__init__()
        self.groups = list(groups)
        self.per_group = nn.ModuleList(per_group)
        self.noise = [
            next((m for m in seq.module if isinstance(m, AdditiveGaussianModule)), None)
            for seq in per_group
        ]
        self.control_dim = int(control_dim)
        self.in_keys = [(g, k) for g in self.groups for k in ("observation", "mask")]
        self.out_keys = [(g, "action") for g in self.groups]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write every group's ``(group, "action")`` into ``tensordict``."""
        for group, module, noise in zip(self.groups, self.per_group, self.noise, strict=True):
            if bool(tensordict.get((group, "mask")).any()):
                module(tensordict)
                continue
            obs = tensordict.get((group, "observation"))
            action = obs.new_zeros((*obs.shape[:-1], self.control_dim))
            if noise is not None and exploration_type() in (ExplorationType.RANDOM, None):
                torch.normal(
                    mean=noise.mean.expand(action.shape).to(action.dtype),
                    std=noise.std.expand(action.shape).to(action.dtype),
                )
            tensordict.set((group, "action"), action)
        return tensordict


class StackedGroupPolicy(CollectionPolicy):
    """Collection policy for the stacked layout: one group of every region's agent.

    The env's group ``group`` holds agent ``i`` = region ``i`` on an agent dimension
    (``(group, "observation")`` of shape ``(*B, N, n+1)``, ``(group, "mask")`` ``(*B, N)``;
    TorchRL's ``MarlGroupMapType.ALL_IN_ONE_GROUP``). ``actors[i]`` computes agent ``i``'s
    action (the same module for every ``i`` for a single learner). With
    ``active_only`` (``policy_groups = "active"``) only the agents active in some env copy
    run their actor, over every copy's observation, and the other agents' columns stay 0
    (the env moves the state with the active agent's action alone); otherwise every
    agent's actor runs (the stock TorchRL policy). The cost per step is then that of the
    active agents, whatever the number of regions. ``noise`` (TorchRL's
    ``AdditiveGaussianModule`` or ``OrnsteinUhlenbeckProcessModule`` on the group's
    action) then perturbs the whole ``(*B, N, m)`` action in one draw, as it does for the
    stock policy, so both settings give the same random stream and the same run.
    """

    batched_form: ClassVar[str | None] = "stacked"

    def __init__(
        self,
        group: str,
        actors: list[nn.Module],
        control_dim: int,
        noise: TensorDictModuleBase | None,
        active_only: bool = True,
    ) -> None:
        super().__init__()
        self.group = group
        self.actors = nn.ModuleList(actors)
        self.single = all(a is actors[0] for a in actors)
        self.noise = noise
        self.control_dim = int(control_dim)
        self.active_only = bool(active_only)
        self.in_keys = [(group, "observation"), (group, "mask")]
        self.out_keys = [(group, "action")]
        #: entries the noise module carries from step to step (the OU process's state)
        self.state_keys: list[Any] = []
        if noise is not None:
            self.state_keys = [k for k in noise.out_keys if k not in self.out_keys]
            self.out_keys += self.state_keys
            if isinstance(noise, OrnsteinUhlenbeckProcessModule):
                self.in_keys.append(noise.is_init_key)

    def batched(self) -> bool:
        """Stacked acting reproduces this policy when it runs the active agents only and
        its noise is one of :data:`BATCHED_NOISE` (exactly: a subclass may draw otherwise)."""
        noise_ok = self.noise is None or type(self.noise) in BATCHED_NOISE
        return super().batched() and self.active_only and noise_ok

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``(group, "action")`` (and the noise module's state entries)."""
        obs = tensordict.get((self.group, "observation"))
        n_agents = obs.shape[-2]
        flat = obs.reshape(-1, n_agents, obs.shape[-1])
        if self.active_only:
            mask = tensordict.get((self.group, "mask")).reshape(-1, n_agents)
            agents = mask.any(0).nonzero().flatten().tolist()
        else:
            agents = list(range(n_agents))
        outs: dict[int, torch.Tensor] = {}
        for i in agents:
            if self.single and outs:  # one actor, and every agent sees the same observation
                outs[i] = next(iter(outs.values()))
            else:
                outs[i] = self.actors[i](flat[:, i])
        dtype = next(iter(outs.values())).dtype if outs else obs.dtype  # the actors' dtype
        action = flat.new_zeros(flat.shape[0], n_agents, self.control_dim, dtype=dtype)
        for i, out in outs.items():
            action[:, i] = out
        tensordict.set((self.group, "action"), action.reshape(*obs.shape[:-1], self.control_dim))
        if self.noise is not None:
            self.noise(tensordict)
        return tensordict

"""A uniform random policy for switched-marl, written from scratch: the plug-in protocol of
``switched_marl.algorithms.base.Algorithm`` with no code of the library's algorithms.

Every control is drawn uniformly from a box around the centre of the card's control box
(``spread`` = 1: the whole box). It learns nothing; it is the smallest complete algorithm
(what a plug-in must write) and a floor for a leaderboard. Works in either env layout the
runner may give (one group per region, or one group of all regions).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from switched_marl.algorithms.base import AlgorithmConfig

__all__ = ["RandomConfig", "RandomPolicy"]


@dataclass
class RandomConfig(AlgorithmConfig):
    """Configuration of the random policy.

    Attributes:
        spread: the draws cover this fraction of the control box, centred (1 = all of it).
    """

    spread: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.spread <= 1.0:
            raise ValueError(f"spread must be in (0, 1], got {self.spread!r}")


class _Uniform(TensorDictModuleBase):
    """Writes a uniform control into every group's ``action`` entry."""

    def __init__(self, algo: RandomPolicy, groups: list[str]) -> None:
        super().__init__()
        self.algo, self.groups = algo, groups
        self.in_keys = [(g, "observation") for g in groups]
        self.out_keys = [(g, "action") for g in groups]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for group in self.groups:
            obs = tensordict.get((group, "observation"))
            shape = (*obs.shape[:-1], self.algo.low.numel())
            tensordict.set((group, "action"), self.algo.draw(shape))
        return tensordict


class RandomPolicy:
    """The uniform random policy (module docstring)."""

    config_class: ClassVar[type[AlgorithmConfig]] = RandomConfig

    def __init__(self, system: Any, config: RandomConfig, *, seed: int = 0) -> None:
        self.system, self.config = system, config
        low = torch.as_tensor(system.u_low, dtype=torch.float32)
        high = torch.as_tensor(system.u_high, dtype=torch.float32)
        centre, half = (high + low) / 2, (high - low) / 2 * config.spread
        self.low, self.high = centre - half, centre + half
        self.generator = torch.Generator().manual_seed(int(seed))
        self.steps = 0

    def draw(self, shape: tuple[int, ...]) -> torch.Tensor:
        """Uniform controls of ``shape`` (last axis: the control dimension)."""
        u = torch.rand(shape, generator=self.generator)
        return self.low + (self.high - self.low) * u

    def exploration_policy(self, env: Any) -> TensorDictModuleBase:
        """A uniform control for every group of ``env``."""
        return _Uniform(self, list(env.group_map))

    def observe(self, batch: TensorDictBase) -> dict[str, float]:
        """Nothing to learn: count the steps."""
        self.steps += batch.numel()
        return {}

    def act(self, observation: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
        """Uniform controls, one per state (the evaluation's "policy")."""
        return self.draw((observation.shape[0], self.low.numel()))

    def agent_stats(self) -> dict[str, dict[str, int]]:
        """One agent over the whole state space: its env steps."""
        return {"all": {"turns": self.steps, "transitions": 0, "updates": 0}}

    def state_dicts(self) -> dict[str, dict[str, torch.Tensor]]:
        """The policy's only state: its control box."""
        return {"all/box": {"low": self.low.clone(), "high": self.high.clone()}}

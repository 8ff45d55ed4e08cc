"""Actor and critic networks of the DDPG agents (the paper's Section V architecture).

- Actor: ReLU hidden layers, tanh output scaled affinely to the card's control bounds.
- Critic: ReLU hidden layers on ``[observation, action]`` and a **linear** output. The
  paper's Table I gives the critic a ReLU output, but every return here is negative
  (reward = -L dt), which a ReLU output cannot represent; this is a documented deviation.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP

__all__ = ["Critic", "ScaledTanh", "make_actor", "make_critic"]


class ScaledTanh(nn.Module):
    """``low + (tanh(z) + 1) / 2 * (high - low)``: an output always inside the bounds."""

    def __init__(self, low: Sequence[float], high: Sequence[float]) -> None:
        super().__init__()
        low_t = torch.as_tensor(low, dtype=torch.float32)
        high_t = torch.as_tensor(high, dtype=torch.float32)
        self.register_buffer("center", (high_t + low_t) / 2)
        self.register_buffer("half_range", (high_t - low_t) / 2)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Squash ``z`` into the bounds."""
        return self.center + self.half_range * torch.tanh(z)


class Critic(nn.Module):
    """Q(observation, action): an MLP on the concatenation, linear scalar output."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.net = MLP(
            in_features=obs_dim + action_dim,
            out_features=1,
            num_cells=list(hidden),
            activation_class=nn.ReLU,
        )

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The Q-value, shape ``(..., 1)``."""
        return self.net(torch.cat([observation, action], dim=-1))


def make_actor(
    obs_dim: int,
    low: Sequence[float],
    high: Sequence[float],
    hidden: Sequence[int],
) -> TensorDictModule:
    """Actor ``"observation" -> "action"`` with a tanh output scaled to ``[low, high]``."""
    net = nn.Sequential(
        MLP(
            in_features=obs_dim,
            out_features=len(low),
            num_cells=list(hidden),
            activation_class=nn.ReLU,
        ),
        ScaledTanh(low, high),
    )
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"])


def make_critic(obs_dim: int, action_dim: int, hidden: Sequence[int]) -> TensorDictModule:
    """Critic ``("observation", "action") -> "state_action_value"`` (linear output)."""
    return TensorDictModule(
        Critic(obs_dim, action_dim, hidden),
        in_keys=["observation", "action"],
        out_keys=["state_action_value"],
    )

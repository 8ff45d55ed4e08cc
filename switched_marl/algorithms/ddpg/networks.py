"""Actor and critic networks of the DDPG agents (the paper's Section V architecture).

- Actor: ReLU hidden layers, tanh output scaled affinely to the card's control bounds.
- Critic: ReLU hidden layers (Table I; ``critic_activation`` offers smooth ones) on
  ``[observation, action]`` and a **linear** output. The
  paper's Table I gives the critic a ReLU output, but every return here is negative
  (reward = -L dt), which a ReLU output cannot represent; this is a documented deviation.

Scaling (not in the paper, which gives none; see :class:`~switched_marl.algorithms.ddpg.
DDPGConfig` for the reasons): both networks may see the observation through a fixed affine
map (:class:`Affine`, from the card: ``x`` centred on the training-start box, ``t`` mapped
to ``[-1, 1]``), the critic sees the action mapped to ``[-1, 1]``, and the critic's linear
output is multiplied by a fixed ``value_scale``. The last is return normalisation done in
the network: ``Q = value_scale * f`` with Adam is the same learning problem as fitting
``f`` to returns divided by ``value_scale`` (Adam is invariant to the loss's scale), yet
``Q`` stays in the env's units, so every target, loss and printed value is a real cost.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP

__all__ = ["ACTIVATIONS", "Affine", "Critic", "ScaledTanh", "make_actor", "make_critic"]

#: The module of each hidden activation a critic may use: one per name in
#: ``config.CRITIC_ACTIVATIONS`` (a test keeps the two equal).
ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "elu": nn.ELU,
    "silu": nn.SiLU,
    "tanh": nn.Tanh,
    "softplus": nn.Softplus,
}


def activation_class(name: str) -> type[nn.Module]:
    """The ``nn.Module`` class of the activation ``name`` (a key of :data:`ACTIVATIONS`)."""
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"activation must be one of {tuple(ACTIVATIONS)}, got {name!r}") from None


class ScaledTanh(nn.Module):
    """``low + (tanh(z) + 1) / 2 * (high - low)``: an output always inside the bounds."""

    def __init__(self, low: Sequence[float], high: Sequence[float]) -> None:
        super().__init__()
        dtype = torch.get_default_dtype()  # float32 unless a caller (a test) changed it
        low_t = torch.as_tensor(low, dtype=dtype)
        high_t = torch.as_tensor(high, dtype=dtype)
        self.register_buffer("center", (high_t + low_t) / 2)
        self.register_buffer("half_range", (high_t - low_t) / 2)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Squash ``z`` into the bounds."""
        return self.center + self.half_range * torch.tanh(z)


class Affine(nn.Module):
    """The fixed map ``(v - loc) / scale`` (buffers, not parameters: never trained)."""

    def __init__(self, loc: Sequence[float], scale: Sequence[float]) -> None:
        super().__init__()
        dtype = torch.get_default_dtype()  # float32 unless a caller (a test) changed it
        scale_t = torch.as_tensor(scale, dtype=dtype)
        if not bool((scale_t > 0).all()):
            raise ValueError(f"scales must be positive, got {list(scale)}")
        self.register_buffer("loc", torch.as_tensor(loc, dtype=dtype))
        self.register_buffer("scale", scale_t)

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        """Normalise ``v``."""
        return (v - self.loc) / self.scale


class Critic(nn.Module):
    """Q(observation, action): an MLP on the (normalised) concatenation, linear output.

    Args:
        obs_dim, action_dim: input sizes.
        hidden: hidden layer widths.
        obs_norm, action_norm: fixed input maps (identity when None).
        value_scale: the linear output is multiplied by this constant.
        advantage_scale: 0 (default): one MLP on ``[o, u]`` (Table I). ``c > 0``:
            ``Q = value_scale * (V(o) + c * A(o, u))`` with a second MLP ``V`` of the same
            widths on the observation alone (an advantage decomposition; see DDPGConfig).
        activation: the hidden activation of both MLPs, a key of :data:`ACTIVATIONS`
            (default ``"relu"``, Table I).
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden: Sequence[int],
        obs_norm: Affine | None = None,
        action_norm: Affine | None = None,
        value_scale: float = 1.0,
        advantage_scale: float = 0.0,
        activation: str = "relu",
    ) -> None:
        super().__init__()
        act = activation_class(activation)
        self.activation = activation
        self.net = MLP(
            in_features=obs_dim + action_dim,
            out_features=1,
            num_cells=list(hidden),
            activation_class=act,
        )
        self.obs_norm = obs_norm if obs_norm is not None else nn.Identity()
        self.action_norm = action_norm if action_norm is not None else nn.Identity()
        # a buffer, not a float: it travels with the parameters, so stacked rows (the
        # lockstep engine) may each have their own
        scale = torch.full((1,), float(value_scale), dtype=torch.get_default_dtype())
        self.register_buffer("output_scale", scale)
        self.advantage_scale = float(advantage_scale)
        self.value_net: nn.Module | None = None
        if advantage_scale > 0:
            self.value_net = MLP(
                in_features=obs_dim,
                out_features=1,
                num_cells=list(hidden),
                activation_class=act,
            )

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The Q-value in the env's units, shape ``(..., 1)``."""
        o = self.obs_norm(observation)
        z = self.net(torch.cat([o, self.action_norm(action)], dim=-1))
        if self.value_net is not None:
            z = self.value_net(o) + self.advantage_scale * z
        return self.output_scale * z

    @property
    def value_scale(self) -> float:
        """The constant the linear output is multiplied by."""
        return float(self.output_scale)


def make_actor(
    obs_dim: int,
    low: Sequence[float],
    high: Sequence[float],
    hidden: Sequence[int],
    obs_norm: Affine | None = None,
) -> TensorDictModule:
    """Actor ``"observation" -> "action"`` with a tanh output scaled to ``[low, high]``.

    The module is ``Sequential(obs_norm or Identity, MLP, ScaledTanh)``.
    """
    net = nn.Sequential(
        obs_norm if obs_norm is not None else nn.Identity(),
        MLP(
            in_features=obs_dim,
            out_features=len(low),
            num_cells=list(hidden),
            activation_class=nn.ReLU,
        ),
        ScaledTanh(low, high),
    )
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"])


def make_critic(*args: Any, **kwargs: Any) -> TensorDictModule:
    """Critic ``("observation", "action") -> "state_action_value"`` (linear output); the
    arguments are :class:`Critic`'s."""
    return TensorDictModule(
        Critic(*args, **kwargs),
        in_keys=["observation", "action"],
        out_keys=["state_action_value"],
    )

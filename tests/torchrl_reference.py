"""TorchRL modules holding a row-native core's learner: the reference networks the loss
parity tests hand to TorchRL's own objectives (``DDPGLoss``, ``TD3Loss``)."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP

from switched_marl.algorithms.offpolicy.stacked import ACTIVATIONS

#: the ``nn.Module`` of each hidden activation the core offers (one per name)
MODULES = {
    "relu": nn.ReLU,
    "elu": nn.ELU,
    "silu": nn.SiLU,
    "tanh": nn.Tanh,
    "softplus": nn.Softplus,
}
assert set(MODULES) == set(ACTIVATIONS)


class _Affine(nn.Module):
    def __init__(self, loc: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("loc", loc.clone())
        self.register_buffer("scale", scale.clone())

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        return (v - self.loc) / self.scale


class _ScaledTanh(nn.Module):
    def __init__(self, center: torch.Tensor, half: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("center", center.clone())
        self.register_buffer("half_range", half.clone())

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.center + self.half_range * torch.tanh(z)


class _Critic(nn.Module):
    def __init__(self, core, hidden, activation: str, scale: float) -> None:
        super().__init__()
        self.obs_norm = _Affine(core.obs_loc, core.obs_scale)
        self.act_norm = _Affine(core.act_loc, core.act_scale)
        self.net = MLP(
            in_features=core.obs_dim + core.m,
            out_features=1,
            num_cells=list(hidden),
            activation_class=MODULES[activation],
        )
        self.scale = scale

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        z = torch.cat([self.obs_norm(observation), self.act_norm(action)], -1)
        return self.scale * self.net(z)


def _load(module: nn.Module, params: list[torch.Tensor], j: int) -> None:
    linears = [m for m in module.modules() if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for k, linear in enumerate(linears):
            linear.weight.copy_(params[2 * k][j])
            linear.bias.copy_(params[2 * k + 1][j])


def torchrl_networks(core, critic: int = 0, j: int = 0) -> tuple[TensorDictModule, ...]:
    """TorchRL actor ``"observation" -> "action"`` and critic ``("observation", "action")
    -> "state_action_value"`` modules holding learner ``j`` of ``core`` (its critic
    ``critic``): the same maps, MLPs (``nn.Linear`` layers) and output scaling."""
    cfg = core.config
    actor = nn.Sequential(
        _Affine(core.obs_loc, core.obs_scale),
        MLP(
            in_features=core.obs_dim,
            out_features=core.m,
            num_cells=list(cfg.actor_hidden),
            activation_class=nn.ReLU,
        ),
        _ScaledTanh(core.u_center, core.u_half),
    )
    value = _Critic(core, cfg.critic_hidden, cfg.critic_activation, float(core.value_scale[j]))
    _load(actor, core.actor, j)
    _load(value, core.critics[critic], j)
    return (
        TensorDictModule(actor, in_keys=["observation"], out_keys=["action"]),
        TensorDictModule(value, in_keys=["observation", "action"], out_keys=["state_action_value"]),
    )

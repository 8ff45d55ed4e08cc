"""The collection policy of the row-native PPO core on the stacked env layout."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

if TYPE_CHECKING:
    from switched_marl.algorithms.onpolicy.core import RowPPO

__all__ = ["SAMPLE_KEY", "PPOPolicy"]

#: The root entry of a collected batch holding the Gaussian sample behind each action
#: (in the normalised action space, before the clip to the control box): the log-prob
#: of the behaviour policy is taken of it, as in SB3's and CleanRL's clipped Gaussian.
SAMPLE_KEY = "ppo_sample"


class PPOPolicy(TensorDictModuleBase):
    """Reads ``(group, "observation")`` and ``(group, "mask")``; writes
    ``(group, "action")`` (the active agent's column; the others 0, which the env
    ignores) and :data:`SAMPLE_KEY` (the unclipped sample, shape ``(*batch, m)``)."""

    def __init__(self, core: RowPPO, group: str) -> None:
        super().__init__()
        self.core, self.group = core, group
        self.in_keys = [(group, "observation"), (group, "mask")]
        self.out_keys = [(group, "action"), SAMPLE_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the controls and samples of every env copy."""
        obs = tensordict.get((self.group, "observation"))
        n_agents, dim = obs.shape[-2], obs.shape[-1]
        flat = obs.reshape(-1, n_agents, dim)[:, 0]
        mask = tensordict.get((self.group, "mask")).reshape(-1, n_agents)
        active = mask.to(torch.int64).argmax(-1)
        sample, u = self.core.collect(flat, active)
        m = u.shape[-1]
        action = u.new_zeros(flat.shape[0], n_agents, m)
        action[torch.arange(flat.shape[0]), active] = u
        batch = obs.shape[:-2]
        tensordict.set((self.group, "action"), action.reshape(*batch, n_agents, m))
        tensordict.set(SAMPLE_KEY, sample.to(obs.dtype).reshape(*batch, m))
        return tensordict

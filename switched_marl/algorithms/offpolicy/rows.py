"""A row-native core's rows as the training loop sees runs (:class:`RowView`) and its
collection policy over every row's env copies (:class:`RowPolicy`); which configs may share
a group is :func:`~switched_marl.algorithms.base.row_mismatch` (re-exported here)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from switched_marl.algorithms.base import row_mismatch
from switched_marl.algorithms.offpolicy.stacked import select

if TYPE_CHECKING:
    from switched_marl.algorithms.offpolicy.core import RowActorCritic

__all__ = ["RowPolicy", "RowRuns", "RowView", "linear_state", "row_mismatch"]


def linear_state(params: list[torch.Tensor], j: int) -> dict[str, torch.Tensor]:
    """Learner ``j`` of the stacked layers ``params`` (weight, bias, weight, ...) as plain
    tensors in ``nn.Linear``'s layout with ``nn.Sequential`` names (``0.weight``,
    ``0.bias``, ``1.weight``, ...)."""
    out = {}
    for i, p in enumerate(params):
        name = f"{i // 2}.{'weight' if i % 2 == 0 else 'bias'}"
        out[name] = p[j].detach().clone(memory_format=torch.contiguous_format)
    return out


class RowRuns:
    """What every row-native core shares: ``from_rows`` builds R rows through the class's
    ``_build(system, configs, seeds)``, and a single run (the :class:`Algorithm` protocol)
    is row 0 of its ``*_row`` methods. Subclasses set ``counts`` (per learner, rows x
    ``A`` learners in ``agent_names``)."""

    @classmethod
    def from_rows(cls, system: Any, configs: Sequence[Any], seeds: Sequence[int]) -> Any:
        """R rows: row ``r`` is the run of ``configs[r]`` with ``seeds[r]``."""
        core = cls.__new__(cls)
        core._build(system, list(configs), [int(s) for s in seeds])
        return core

    def stats_row(self, r: int) -> dict[str, dict[str, int]]:
        """Per learner of row ``r``: its counts (``self.counts``)."""
        return {
            name: {k: int(v[r * self.A + a]) for k, v in self.counts.items()}
            for a, name in enumerate(self.agent_names)
        }

    @torch.no_grad()
    def act_rows(
        self, rows: Sequence[int], observation: torch.Tensor, region: torch.Tensor
    ) -> torch.Tensor:
        """Deterministic controls ``(k, m)`` of rows ``rows``, ``observation[k]`` and
        ``region[k]`` being row ``rows[k]``'s (one state each), as :meth:`act_row` gives
        them (a core overrides this with one stacked forward pass)."""
        return torch.cat(
            [
                self.act_row(r, observation[k : k + 1], region[k : k + 1]).reshape(1, -1)
                for k, r in enumerate(rows)
            ]
        )

    def rows_forward(
        self,
        forward: Callable[[list[torch.Tensor], torch.Tensor], torch.Tensor],
        params: list[torch.Tensor],
        rows: Sequence[int],
        observation: torch.Tensor,
        region: torch.Tensor,
    ) -> torch.Tensor:
        """``forward`` of the learners of rows ``rows`` (of the stacked ``params``, ``A``
        per row) on one state each (``observation (k, n+1)``): each state's region's
        learner's output, ``(k, out)``."""
        x = observation.to(self.u_low.dtype)[:, None]
        learners = torch.tensor([r * self.A + a for r in rows for a in range(self.A)])
        out = forward(select(params, learners), x.repeat_interleave(self.A, 0))
        if self.A == 1:
            return out[:, 0]
        pick = region.reshape(-1, 1, 1).expand(len(rows), 1, out.shape[-1])
        return out.reshape(len(rows), self.A, -1).gather(1, pick)[:, 0]

    def act(self, observation: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
        """Deterministic controls (row 0)."""
        return self.act_row(0, observation, region)

    def agent_stats(self) -> dict[str, dict[str, int]]:
        """Per learner counts (row 0)."""
        return self.stats_row(0)

    def state_dicts(self) -> dict[str, dict[str, torch.Tensor]]:
        """The networks of row 0 (plain tensors, loadable with ``weights_only=True``)."""
        return self.state_dicts_row(0)


class RowView:
    """One row of a :class:`RowActorCritic`, as the training loop sees a run."""

    def __init__(self, core: RowActorCritic, r: int) -> None:
        self.core, self.r = core, r
        #: the row's config and the system it trains on (as a single run's algorithm has)
        self.config, self.system = core.configs[r], core.system

    def act(self, observation: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
        """Deterministic controls of this row."""
        return self.core.act_row(self.r, observation, region)

    def agent_stats(self) -> dict[str, dict[str, int]]:
        """This row's per learner counts."""
        return self.core.stats_row(self.r)

    def state_dicts(self) -> dict[str, dict[str, torch.Tensor]]:
        """This row's networks."""
        return self.core.state_dicts_row(self.r)


class RowPolicy(TensorDictModuleBase):
    """The collection policy of a :class:`RowActorCritic` on the stacked env layout:
    reads ``(group, "observation")`` and ``(group, "mask")``, writes ``(group, "action")``
    (the active agent's column; the others 0, which the env ignores)."""

    def __init__(self, core: RowActorCritic, group: str) -> None:
        super().__init__()
        self.core, self.group = core, group
        self.in_keys = [(group, "observation"), (group, "mask")]
        self.out_keys = [(group, "action")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``(group, "action")`` for every env copy."""
        obs = tensordict.get((self.group, "observation"))
        n_agents, dim = obs.shape[-2], obs.shape[-1]
        flat = obs.reshape(-1, n_agents, dim)[:, 0]
        mask = tensordict.get((self.group, "mask")).reshape(-1, n_agents)
        active = mask.to(torch.int64).argmax(-1)
        u = self.core.collect(flat, active)
        action = u.new_zeros(flat.shape[0], n_agents, u.shape[-1])
        action[torch.arange(flat.shape[0]), active] = u
        tensordict.set((self.group, "action"), action.reshape(*obs.shape[:-1], u.shape[-1]))
        return tensordict

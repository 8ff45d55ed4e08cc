"""The collection policy of the row-native PPO core on the stacked env layout: the
off-policy core's :class:`~switched_marl.algorithms.offpolicy.rows.RowPolicy`, which also
writes the Gaussian sample behind each control."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from tensordict import TensorDictBase

from switched_marl.algorithms.offpolicy.rows import RowPolicy

if TYPE_CHECKING:
    from switched_marl.algorithms.onpolicy.core import RowPPO

__all__ = ["SAMPLE_KEY", "PPOPolicy"]

#: The root entry of a collected batch holding the Gaussian sample behind each action
#: (in the normalised action space, before the clip to the control box): the log-prob
#: of the behaviour policy is taken of it, as in SB3's and CleanRL's clipped Gaussian.
SAMPLE_KEY = "ppo_sample"


class PPOPolicy(RowPolicy):
    """Reads ``(group, "observation")`` and ``(group, "mask")``; writes
    ``(group, "action")`` (the active agent's column; the others 0, which the env
    ignores) and :data:`SAMPLE_KEY` (the unclipped sample, shape ``(*batch, m)``)."""

    def __init__(self, core: RowPPO, group: str) -> None:
        super().__init__(core, group)  # type: ignore[arg-type]
        self.out_keys = [(group, "action"), SAMPLE_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the controls (``core.collect``) and the samples behind them."""
        tensordict = super().forward(tensordict)
        core: Any = self.core
        batch = tensordict.get((self.group, "observation")).shape[:-2]
        tensordict.set(SAMPLE_KEY, core.last_sample.reshape(*batch, -1))
        return tensordict

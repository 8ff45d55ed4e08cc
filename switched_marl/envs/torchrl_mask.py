"""Keep a group's transitions only where it acted: a replay-buffer transform for TorchRL.

On the suite's envs (``SwitchedTorchEnv`` and ``PettingZooWrapper(aec_env(...),
use_mask=True)``, one group per region) every step carries every group's entries, but only
the group whose ``(group, "mask")`` is True acted; the others' actions did nothing. A
learner per group that trains on all steps learns from actions without effect.
:class:`ActedTransitions` drops those rows when data enters a replay buffer (its inverse
transform, as TorchRL's ``MultiStepTransform``), so the buffer holds the group's own
transitions ``(x_k, u_k, r_k, x_{k+1})`` (what SMADDPG stores) and any TorchRL loss
(``DDPGLoss``, ``TD3Loss``, ...) reads them through its usual keys::

    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100_000), batch_size=256,
        transform=ActedTransitions("R1"),
    )
    rb.extend(collected_batch)   # keeps only the steps where region R1 acted

:func:`acted_steps` is the same selection as a plain function (e.g. a collector's
``postproc``).
"""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

__all__ = ["ActedTransitions", "acted_steps"]


def acted_steps(tensordict: TensorDictBase, group: str) -> TensorDictBase:
    """The steps of ``tensordict`` (any batch shape, flattened) where ``group`` acted.

    ``group`` must hold one agent (the one-group-per-region layout): its mask then has
    shape ``(*B, 1)``. Raises ``KeyError`` if ``(group, "mask")`` is missing and
    ``ValueError`` for a group of several agents (mask those per agent in the loss).
    """
    key: NestedKey = (group, "mask")
    mask = tensordict.get(key, None)
    if mask is None:
        groups = sorted(k for k in tensordict.keys() if k != "next")  # noqa: SIM118
        raise KeyError(f"no {key!r} entry: the mask of group {group!r} (entries: {groups})")
    extra = tuple(mask.shape[tensordict.ndim :])
    if mask.shape[: tensordict.ndim] != tensordict.batch_size or extra not in ((), (1,)):
        raise ValueError(
            f"group {group!r} has mask shape {tuple(mask.shape)} for batch "
            f"{tuple(tensordict.batch_size)}: ActedTransitions needs a group of one agent "
            "(group_map='one_group_per_agent'); for a stacked group weight the loss per agent"
        )
    flat = tensordict.reshape(-1)
    return flat[mask.reshape(-1).to(bool)]


class ActedTransitions(Transform):
    """Replay-buffer transform keeping the rows where ``group`` acted (see the module).

    Args:
        group: the group (region) whose transitions the buffer keeps.

    Applied on ``extend`` (the inverse transform; a batch in which the group never acted
    adds nothing); sampling returns the kept rows unchanged.
    """

    def __init__(self, group: str) -> None:
        super().__init__()
        self.group = group

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase | None:
        # None (as MultiStepTransform returns) makes the buffer skip an empty extend.
        kept = acted_steps(tensordict, self.group)
        return kept if kept.shape[0] else None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Sampled data passes unchanged."""
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # Inside an env the transform does nothing: it filters only what enters a buffer.
        return next_tensordict

"""The DDPG core's targets: the finite-horizon TD(0) target plugged into ``DDPGLoss`` and the
soft target update as one foreach call."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import DDPGLoss, SoftUpdate

if TYPE_CHECKING:
    from switched_marl.algorithms.ddpg.core import DDPGCore

__all__ = ["FiniteHorizonTarget", "ListSoftUpdate"]


class FiniteHorizonTarget:
    """TD(0) target with a terminal horizon, per-sample discount and a choice of bootstrap.

    ``y = r + discount * (1 - terminated) * Q'_j(x', mu'_j(x'))`` with ``j`` the learner
    itself (``bootstrap="own"``) or the region of ``x'`` (``"next_region"``). Plugged into
    ``DDPGLoss`` through its ``value_estimator`` property; it only implements what
    ``DDPGLoss`` calls (``set_keys`` and ``value_estimate``). Deliberately not an
    ``nn.Module``: assigning a module to ``loss.value_estimator`` would register it as a
    submodule and bypass the property (TorchRL's TD0 would silently be used instead), and
    it holds no parameters of its own.
    """

    def __init__(self, core: DDPGCore, index: int, bootstrap: str) -> None:
        self._core = core
        self.index, self.bootstrap = index, bootstrap

    def set_keys(self, **kwargs: Any) -> None:
        """Accepted for ``DDPGLoss``'s key forwarding; the keys here are fixed."""

    @torch.no_grad()
    def value_estimate(self, tensordict: TensorDictBase, **kwargs: Any) -> torch.Tensor:
        """The target ``y`` of each transition, shape ``(B, 1)``."""
        nxt = tensordict["next"]
        next_obs = nxt["observation"]
        losses = self._core.losses
        if self.bootstrap == "own":
            value = _target_q(losses[self.index], next_obs)
        else:
            value = torch.zeros(next_obs.shape[0], 1)
            region = nxt["region"]
            for j in region.unique().tolist():
                sel = region == j
                value[sel] = _target_q(losses[j], next_obs[sel])
        value = value.clamp(max=self._core.config.value_max)
        live = (~nxt["terminated"]).to(value.dtype)
        return nxt["reward"] + nxt["discount"] * live * value


class ListSoftUpdate(SoftUpdate):
    """TorchRL's ``SoftUpdate`` whose ``step`` is one ``torch._foreach_lerp_`` call.

    ``SoftUpdate.step`` walks its TensorDicts of source and target parameters by key on
    every call and then runs the same foreach lerp (``target += (1 - eps) (source -
    target)``). Here the two lists of tensors are collected once, at the first step (the
    parameters are updated in place by the optimisers and by ``load_state_dict``, so the
    tensors stay the same objects), so the results are bitwise those of ``SoftUpdate``
    (``tests/test_train_throughput.py``) at a fraction of the overhead. Call
    :meth:`refresh` after replacing a parameter tensor of the loss module.
    """

    _lists: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None

    def refresh(self) -> None:
        """Forget the cached tensor lists (rebuilt at the next :meth:`step`)."""
        self._lists = None

    def _collect(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        sources: list[torch.Tensor] = []
        targets: list[torch.Tensor] = []
        for key, source in self._sources.items():
            target = self._targets.get(f"target_{key}")
            leaves = source.keys(True, True) if isinstance(source, TensorDictBase) else [None]
            for leaf in leaves:
                src = source if leaf is None else source.get(leaf)
                tgt = target if leaf is None else target.get(leaf)
                if tgt.requires_grad:
                    raise RuntimeError("the target parameter is part of a graph.")
                sources.append(src.data)
                targets.append(tgt.data)
        return sources, targets

    def step(self) -> None:
        """``target <- lerp(target, source, 1 - eps)`` for every parameter pair."""
        if not self.initialized:
            raise RuntimeError("ListSoftUpdate must be initialized (init_()) before step()")
        if self._lists is None:
            self._lists = self._collect()
        sources, targets = self._lists
        torch._foreach_lerp_(targets, sources, 1 - self.eps)


def _target_q(loss: DDPGLoss, observation: torch.Tensor) -> torch.Tensor:
    # DDPGLoss caches this TensorDict of target parameters (same tensors, updated in place
    # by SoftUpdate); building it anew for every minibatch cost a tenth of an update.
    params = getattr(loss, "_cached_target_params", None)
    if params is None:  # pragma: no cover - a DDPGLoss without the cache
        params = TensorDict(
            {
                "module": {
                    "0": loss.target_actor_network_params,
                    "1": loss.target_value_network_params,
                }
            },
            batch_size=[],
        )
    td = TensorDict({"observation": observation}, batch_size=[observation.shape[0]])
    with params.to_module(loss.actor_critic):
        loss.actor_critic(td)
    return td["state_action_value"]

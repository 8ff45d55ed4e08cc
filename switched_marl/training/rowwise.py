"""Stacked rows of learners: the loss over all rows in one call, parameters as row views,
and torch's Adam on the rows.

The row-wise loss (:func:`batched_loss`) is a copy of TorchRL's ``DDPGLoss`` whose linear
layers multiply all rows' weights at once (``bmm``); :func:`vmapped_loss` is the
``torch.vmap`` fallback for networks the copy does not know. Both are the same products
(``tests/test_train_throughput.py`` checks them bitwise).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torch.optim.adam import adam as torch_adam

from switched_marl.algorithms.ddpg import FiniteHorizonTarget, adam_flags

__all__ = [
    "LOSS_IMPLS",
    "RowAdam",
    "adam_hyper",
    "adam_step",
    "adam_step_dtype",
    "alias_rows",
    "batched_loss",
    "lerp_rows",
    "own_rows",
    "rowwise_copy",
    "soft_pairs",
    "stacked_loss",
    "to_rowwise",
    "vmapped_loss",
]


class GivenTarget:
    """A ``DDPGLoss`` value estimator returning the targets stored in the sample under
    ``"given_target"`` (computed beforehand by the learner's own
    :class:`~switched_marl.algorithms.ddpg.FiniteHorizonTarget`)."""

    def set_keys(self, **kwargs: Any) -> None:
        """Accepted for ``DDPGLoss``'s key forwarding."""

    def value_estimate(self, tensordict: TensorDictBase, **kwargs: Any) -> torch.Tensor:
        """The stored targets, shape ``(B, 1)``."""
        return tensordict.get("given_target")


def vmapped_loss(template: Any, terms: Sequence[str], given_target: bool = False) -> Any:
    """``vmap`` over ``(params, sample)`` of the loss module ``template``'s total loss.

    ``given_target``: the targets come with the sample (:class:`GivenTarget`) instead of
    from the template's own value estimator.
    """
    estimator = GivenTarget() if given_target else None

    def total_loss(params: TensorDictBase, sample: TensorDictBase) -> torch.Tensor:
        # DDPGLoss caches views of its parameters (detached critic, target params):
        # cleared so that the swapped-in parameters are the ones used.
        own = template.value_estimator
        try:
            if estimator is not None:
                template.value_estimator = estimator
            with params.to_module(template):
                template.__dict__.pop("_cache", None)
                out = template(sample)
                return sum(out[k] for k in terms)
        finally:
            template.value_estimator = own
            template.__dict__.pop("_cache", None)

    return torch.vmap(total_loss, (0, 0))


class RowLinear(nn.Module):
    """``nn.Linear`` over stacked rows: ``x`` of shape ``(R, B, in)``, ``weight`` and
    ``bias`` of shapes ``(R, out, in)`` and ``(R, out)`` (swapped in with ``to_module``).

    The same products as ``torch.vmap`` of ``nn.Linear`` (``bmm`` with the transposed
    weight, then the bias), without vmap's per-operation batching."""

    def __init__(self, linear: nn.Linear) -> None:
        super().__init__()
        self.weight = linear.weight
        self.bias = linear.bias

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x @ weight^T + bias`` per row."""
        out = torch.bmm(x, self.weight.transpose(-1, -2))
        return out if self.bias is None else out + self.bias.unsqueeze(-2)


class RowBuffers:
    """Mixin for a module whose own buffers act elementwise on the last axis
    (:class:`~switched_marl.algorithms.ddpg.networks.Affine`,
    :class:`~switched_marl.algorithms.ddpg.networks.ScaledTanh`, the
    :class:`~switched_marl.algorithms.ddpg.networks.Critic`'s output scale) over stacked
    rows: its ``(R, d)`` buffers are broadcast over the batch of ``(R, B, d)`` inputs, by
    the module's own ``forward`` (the buffer names, so the stacked keys, stay the same)."""

    _buffers: dict[str, torch.Tensor | None]

    def forward(self, *args: torch.Tensor) -> torch.Tensor:
        """The module's own ``forward`` with every buffer given a batch axis."""
        saved = dict(self._buffers)
        try:
            for name, value in saved.items():
                if value is not None:
                    self._buffers[name] = value.unsqueeze(-2)
            return super().forward(*args)  # type: ignore[misc]
        finally:
            self._buffers.update(saved)


#: Modules without parameters or buffers that act elementwise on the last axis (or not at
#: all): the same on ``(R, B, d)`` inputs as on each row's ``(B, d)``.
_ROWWISE = (nn.Identity, nn.ReLU, nn.ELU, nn.SiLU, nn.Tanh, nn.Softplus)


def rowwise_copy(template: Any) -> Any | None:
    """A copy of the loss module ``template`` whose networks run on stacked rows
    (:func:`to_rowwise`), or None when a submodule is not one known to be row-safe (the
    caller then uses :func:`vmapped_loss`)."""

    estimator = template.value_estimator
    try:
        template.value_estimator = None
        clone = copy.deepcopy(template)
    finally:
        template.value_estimator = estimator
    # DDPGLoss keeps its networks outside its registered submodules (in __dict__)
    nets = [v for v in vars(clone).values() if isinstance(v, nn.Module)]
    return clone if to_rowwise(nets) else None


def to_rowwise(nets: Sequence[nn.Module]) -> bool:
    """Make the modules ``nets`` run on stacked rows, in place: each ``nn.Linear`` becomes a
    :class:`RowLinear`, each :class:`~switched_marl.algorithms.ddpg.networks.Affine` and
    :class:`~switched_marl.algorithms.ddpg.networks.ScaledTanh` and
    :class:`~switched_marl.algorithms.ddpg.networks.Critic` gets the :class:`RowBuffers`
    mixin (the parameter and buffer names stay, so ``to_module`` of the stacked rows
    fits). False when some module is not one known to be row-safe."""
    from switched_marl.algorithms.ddpg.networks import Affine, Critic, ScaledTanh

    for net in nets:
        for module in list(net.modules()):
            for name, child in list(module._modules.items()):
                if type(child) is nn.Linear:
                    module._modules[name] = RowLinear(child)
                elif type(child) in (Affine, ScaledTanh, Critic):
                    cls = type(child)
                    child.__class__ = type(f"Row{cls.__name__}", (RowBuffers, cls), {})
    # exact classes: a subclass may compute something else in its own forward
    known = (RowLinear, nn.Sequential, nn.ModuleList, *_ROWWISE, *_wrappers())
    for net in nets:
        for module in net.modules():
            if not (type(module) in known or isinstance(module, RowBuffers)):
                return False
    return True


def _wrappers() -> tuple[type, ...]:
    """TorchRL / tensordict classes that only route keys to the modules they hold, and
    TorchRL's ``MLP`` (a ``Sequential`` of linear layers and activations)."""
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.modules import MLP, Actor, ActorCriticWrapper, ValueOperator

    return (TensorDictModule, TensorDictSequential, ActorCriticWrapper, Actor, ValueOperator, MLP)


def batched_loss(template: Any, terms: Sequence[str], given_target: bool = False) -> Any:
    """The per-row total loss of ``template`` over stacked rows, without ``vmap``: TorchRL's
    ``DDPGLoss`` (a row-wise copy, :func:`rowwise_copy`) on a ``(R, B)`` sample with
    ``reduction="none"``, each term averaged over its row's batch. None when the template
    has a module the copy does not support."""
    clone = rowwise_copy(template)
    if clone is None:
        return None

    estimator = template.value_estimator
    if given_target:
        clone.value_estimator = GivenTarget()
    elif isinstance(estimator, FiniteHorizonTarget) and estimator.bootstrap == "own":
        clone.value_estimator = FiniteHorizonTarget(_OneLoss(clone, estimator), 0, "own")
    else:
        return None
    clone.reduction = "none"

    def total_loss(params: TensorDictBase, sample: TensorDictBase) -> torch.Tensor:
        with params.to_module(clone):
            clone.__dict__.pop("_cache", None)
            try:
                out = clone(sample)
            finally:
                clone.__dict__.pop("_cache", None)
            return sum(out[k].reshape(out[k].shape[0], -1).mean(-1) for k in terms)

    return total_loss


class _OneLoss:
    """What :class:`~switched_marl.algorithms.ddpg.FiniteHorizonTarget` reads of its core
    (``losses`` and ``config``), for the row-wise copy's own target."""

    def __init__(self, loss: Any, estimator: Any) -> None:
        self.losses = [loss]
        self.config = estimator._core.config


#: How the lockstep trainer runs the stacked loss (``train_lockstep``'s ``loss``).
LOSS_IMPLS = ("rowwise", "vmap")


def stacked_loss(template: Any, terms: Sequence[str], impl: str, given_target: bool = False) -> Any:
    """The per-row total loss over stacked rows: :func:`batched_loss` (``"rowwise"``,
    where the networks allow it) or :func:`vmapped_loss`."""
    if impl == "rowwise":
        loss = batched_loss(template, terms, given_target)
        if loss is not None:
            return loss
    return vmapped_loss(template, terms, given_target)


@torch.no_grad()
def alias_rows(losses: Sequence[Any], master: TensorDictBase) -> None:
    """Make every tensor of ``losses[j]`` (parameters, targets, buffers) a view of row
    ``j`` of the matching entry of ``master`` (in place: the modules keep their tensor
    objects, so every holder of them, the exploration policy included, sees the rows)."""
    keys = list(master.keys(True, True))
    for j, loss in enumerate(losses):
        own = TensorDict.from_module(loss)
        for key in keys:
            own.get(key).data = master.get(key).data[j]
        loss.__dict__.pop("_cache", None)  # DDPGLoss's cached detached views of the old ones


@torch.no_grad()
@torch.no_grad()
def own_rows(loss: Any) -> None:
    """Give every tensor of ``loss`` its own copy of its data (undo :func:`alias_rows`)."""
    for value in TensorDict.from_module(loss).values(True, True):
        value.data = value.data.clone()
    loss.__dict__.pop("_cache", None)


def adam_step_dtype() -> torch.dtype:
    # torch.optim.Adam's CPU step counter: float64 under a float64 default dtype, else float32
    return torch.float64 if torch.get_default_dtype() == torch.float64 else torch.float32


_ADAM_FLAGS = (
    "lr",
    "betas",
    "eps",
    "weight_decay",
    "amsgrad",
    "maximize",
    "foreach",
    "fused",
    "differentiable",
    "decoupled_weight_decay",
)


def adam_hyper(group: dict[str, Any], impl: str) -> tuple[Any, ...]:
    """The settings of a ``torch.optim.Adam`` param group that its step uses, run with
    the implementation ``impl``."""
    if group.get("amsgrad") or group.get("capturable") or group.get("differentiable"):
        raise ValueError("lockstep: Adam with amsgrad, capturable or differentiable")
    return tuple({**group, **adam_flags(impl)}.get(k) for k in _ADAM_FLAGS)


def adam_step(lists: dict[str, list[torch.Tensor]], hyper: tuple[Any, ...]) -> None:
    """torch's Adam step (``torch.optim.adam.adam``) on the tensors of ``lists``."""
    hp = dict(zip(_ADAM_FLAGS, hyper, strict=True))
    beta1, beta2 = hp["betas"]
    torch_adam(
        lists["params"],
        lists["grads"],
        lists["exp_avgs"],
        lists["exp_avg_sqs"],
        [],
        lists["state_steps"],
        foreach=hp["foreach"],
        fused=hp["fused"],
        decoupled_weight_decay=bool(hp["decoupled_weight_decay"]),
        amsgrad=False,
        beta1=beta1,
        beta2=beta2,
        lr=hp["lr"],
        weight_decay=hp["weight_decay"],
        eps=hp["eps"],
        maximize=hp["maximize"],
    )


class RowAdam:
    """torch's Adam on the rows of stacked parameters ``tensors`` (one row per learner),
    each row with its own moments and step counts: the arithmetic of one
    ``torch.optim.Adam`` per row. Rows with the same settings step in one call."""

    def __init__(self, tensors: Sequence[torch.Tensor], n_rows: int) -> None:
        self.tensors = list(tensors)
        views = [t.detach().unbind(0) for t in self.tensors]
        avg = [torch.zeros_like(t).unbind(0) for t in self.tensors]
        sq = [torch.zeros_like(t).unbind(0) for t in self.tensors]
        steps = torch.zeros(n_rows, len(self.tensors), dtype=adam_step_dtype()).unbind(0)
        #: per row, the lists torch's functional Adam takes
        self.state = [
            {
                "params": [v[j] for v in views],
                "exp_avgs": [m[j] for m in avg],
                "exp_avg_sqs": [m[j] for m in sq],
                "state_steps": list(steps[j].unbind(0)),
            }
            for j in range(n_rows)
        ]

    def state_dict(self) -> list[dict[str, list[torch.Tensor]]]:
        """Per row, copies of its moments and step counts (for a checkpoint)."""
        return [
            {k: [t.clone() for t in v] for k, v in row.items() if k != "params"}
            for row in self.state
        ]

    @torch.no_grad()
    def load_state_dict(self, state: list[dict[str, list[torch.Tensor]]]) -> None:
        """Copy :meth:`state_dict`'s ``state`` into the moments and step counts, in place."""
        for row, saved in zip(self.state, state, strict=True):
            for key, values in saved.items():
                for dst, src in zip(row[key], values, strict=True):
                    dst.copy_(src)

    def grads(self, row: int) -> list[torch.Tensor]:
        """Row ``row`` of the gradients accumulated on ``tensors``."""
        return [t.grad[row] for t in self.tensors]

    def step(
        self,
        rows: Sequence[int],
        grads: Sequence[Sequence[torch.Tensor]],
        hypers: Sequence[tuple[Any, ...]],
    ) -> None:
        """One Adam step of each row ``rows[k]``, with gradients ``grads[k]`` (one per key)
        and the settings ``hypers[k]`` (:func:`adam_hyper`)."""
        by_hyper: dict[tuple[Any, ...], list[int]] = {}
        for k, hyper in enumerate(hypers):
            by_hyper.setdefault(hyper, []).append(k)
        for hyper, ks in by_hyper.items():
            lists: dict[str, list[torch.Tensor]] = {
                "params": [],
                "grads": [],
                "exp_avgs": [],
                "exp_avg_sqs": [],
                "state_steps": [],
            }
            for k in ks:
                for name, values in self.state[rows[k]].items():
                    lists[name] += values
                lists["grads"] += list(grads[k])
            adam_step(lists, hyper)


def soft_pairs(
    params: TensorDictBase, pairs: Sequence[tuple[Any, Any]], n_rows: int
) -> list[tuple[list[torch.Tensor], list[torch.Tensor]]]:
    """Per row, its ``(targets, sources)`` tensors for the soft update: the rows of the
    ``(source key, target key)`` entries ``pairs`` of ``params``."""
    views = {k: params.get(k).data.unbind(0) for pair in pairs for k in pair}
    return [
        ([views[t][j] for _, t in pairs], [views[s][j] for s, _ in pairs]) for j in range(n_rows)
    ]


def lerp_rows(
    soft: Sequence[tuple[list[torch.Tensor], list[torch.Tensor]]],
    weights: Sequence[float],
    rows: Sequence[int],
) -> None:
    """``target <- lerp(target, source, weights[j])`` for each row ``j`` of ``rows``
    (``soft[j]``: its targets and sources), one foreach call per distinct weight (as
    ``ListSoftUpdate.step``)."""
    by_weight: dict[float, list[int]] = {}
    for j in rows:
        by_weight.setdefault(weights[j], []).append(j)
    for weight, js in by_weight.items():
        targets = [t for j in js for t in soft[j][0]]
        sources = [s for j in js for s in soft[j][1]]
        if targets:
            torch._foreach_lerp_(targets, sources, weight)

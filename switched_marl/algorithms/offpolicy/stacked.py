"""The pieces of a learner kept over L stacked learners (rows x agents): MLP parameters,
Adam and the replay ring buffer, each a tensor with a leading learner axis.

Every operation acts on the learners given by an index (all of them, or the subset that
updates now) and is the same arithmetic for each learner as for that learner alone, so a
row of a stacked group trains as it would by itself.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch.nn import functional as F

__all__ = [
    "ACTIVATIONS",
    "MLP",
    "RowAdam",
    "RowReplay",
    "SoftUpdate",
    "input_maps",
    "mlp_forward",
    "row_randn",
    "take",
]

#: The hidden activations by name (``config.ACTIVATIONS``).
ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "relu": F.relu,
    "elu": F.elu,
    "silu": F.silu,
    "tanh": torch.tanh,
    "softplus": F.softplus,
}

#: One MLP over stacked learners: ``[W1, b1, W2, b2, ...]`` with ``W (L, out, in)`` and
#: ``b (L, out)``, the shapes and memory layout of ``torch.nn.Linear`` per learner.
MLP = list[torch.Tensor]


def input_maps(system: Any) -> tuple[torch.Tensor, ...]:
    """DDPG's fixed input maps (``normalize_inputs``): observation and action
    ``(loc, scale)``: ``x`` on the training-start box (the domain without one), ``t`` on
    ``[0, tf]``, the action on the control box, each to ``[-1, 1]``."""
    if system.x0_distribution is not None:
        lo, hi = (torch.as_tensor(v, dtype=torch.float64) for v in system.x0_distribution)
    else:
        lo = torch.as_tensor(system.domain_low, dtype=torch.float64)
        hi = torch.as_tensor(system.domain_high, dtype=torch.float64)
    obs_loc = torch.cat([(hi + lo) / 2, torch.tensor([system.tf / 2])])
    obs_scale = torch.cat([((hi - lo) / 2).clamp_min(1e-3), torch.tensor([system.tf / 2])])
    u_lo = torch.as_tensor(system.u_low, dtype=torch.float64)
    u_hi = torch.as_tensor(system.u_high, dtype=torch.float64)
    dtype = torch.get_default_dtype()
    return tuple(
        t.to(dtype)
        for t in (obs_loc, obs_scale, (u_hi + u_lo) / 2, ((u_hi - u_lo) / 2).clamp_min(1e-6))
    )


def init_mlp(
    sizes: Sequence[int], generators: Sequence[torch.Generator], per_generator: int
) -> MLP:
    """A fresh MLP per learner, ``per_generator`` consecutive learners from each generator,
    drawn as ``torch.nn.Linear`` initialises (weight and bias uniform in
    ``+-1/sqrt(fan_in)``), layer by layer, learner by learner."""
    out: MLP = []
    for fan_in, fan_out in itertools.pairwise(sizes):
        bound = 1.0 / math.sqrt(fan_in)
        weights, biases = [], []
        for gen in generators:
            for _ in range(per_generator):
                weights.append(torch.empty(fan_out, fan_in).uniform_(-bound, bound, generator=gen))
                biases.append(torch.empty(fan_out).uniform_(-bound, bound, generator=gen))
        out += [torch.stack(weights), torch.stack(biases)]
    return out


def take(param: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """The learners ``index`` of a stacked parameter, a new tensor in ``param``'s layout
    (so a subset computes as the whole does)."""
    if param.dim() == 3 and param.transpose(-1, -2).is_contiguous():
        return param.transpose(-1, -2).index_select(0, index).transpose(-1, -2)
    return param.index_select(0, index)


def mlp_forward(params: MLP, x: torch.Tensor, activation: str = "relu") -> torch.Tensor:
    """The MLP of each learner on its own inputs: ``x (L, B, in) -> (L, B, out)``; hidden
    layers with ``activation``, a linear output."""
    act = ACTIVATIONS[activation]
    n = len(params) // 2
    for i in range(n):
        weight, bias = params[2 * i], params[2 * i + 1]
        x = torch.baddbmm(bias.unsqueeze(-2), x, weight.transpose(-1, -2))
        if i < n - 1:
            x = act(x)
    return x


def row_randn(
    generators: Sequence[torch.Generator], rows: Sequence[int], shape: Sequence[int], dtype: Any
) -> torch.Tensor:
    """Standard normal draws ``(len(rows), *shape)``: row ``rows[k]``'s from its own
    generator, in that order (so each row draws as it would alone)."""
    return torch.stack([torch.randn(shape, generator=generators[r], dtype=dtype) for r in rows])


def select(params: MLP, index: torch.Tensor | None) -> MLP:
    """The learners ``index`` of ``params`` (all of them, as views, for None or an
    ``index`` naming every learner in order: a read never copies the whole stack)."""
    n = params[0].shape[0]
    if index is None or (index.numel() == n and bool((index == torch.arange(n)).all())):
        return list(params)
    return [take(p, index) for p in params]


def _by_value(values: torch.Tensor, index: torch.Tensor | None) -> dict[float, list[int]]:
    """The learners ``index`` (None: all) grouped by their entry of ``values``."""
    flat = values.tolist()
    learners = range(len(flat)) if index is None else index.tolist()
    groups: dict[float, list[int]] = {}
    for j in learners:
        groups.setdefault(flat[j], []).append(j)
    return groups


class SoftUpdate:
    """``target <- target + tau (source - target)`` for chosen learners, each with its own
    ``tau`` (shape ``(L,)``): one ``torch._foreach_lerp_`` per distinct ``tau`` over the
    learners' rows (views made once, updated in place)."""

    def __init__(self, targets: MLP, sources: MLP, tau: torch.Tensor) -> None:
        self.targets, self.sources, self.tau = list(targets), list(sources), tau
        self.rows = [([t[j] for t in targets], [s[j] for s in sources]) for j in range(len(tau))]

    @torch.no_grad()
    def step(self, index: torch.Tensor | None) -> None:
        """Update the learners ``index`` (None: all)."""
        for weight, learners in _by_value(self.tau, index).items():
            if len(learners) == len(self.tau):
                torch._foreach_lerp_(self.targets, self.sources, weight)
                continue
            targets = [t for j in learners for t in self.rows[j][0]]
            sources = [s for j in learners for s in self.rows[j][1]]
            torch._foreach_lerp_(targets, sources, weight)


#: torch's fused Adam as ``torch.optim.Adam(fused=True)`` without weight decay calls it
_FUSED = {"fused": True, "amsgrad": False, "weight_decay": 0.0, "maximize": False}

#: a learner's row of a tensor holding a multiple of this many numbers fills whole vector
#: registers of any width up to 64 numbers (RowAdam steps such tensors whole)
WHOLE_ROWS = 64


class RowAdam:
    """Adam over stacked learners, each with its own learning rate and step counts.

    torch's functional Adam (``torch.optim.adam.adam``, fused) on each learner's rows of
    the stacked tensors (views, stepped in place), one call per distinct learning rate:
    for every learner the arithmetic of its own ``torch.optim.Adam(fused=True)``, which
    takes one scalar rate (``tests`` check it against torch's optimiser). When every
    learner steps at one rate and one step count, a tensor whose rows hold a multiple of
    :data:`WHOLE_ROWS` numbers is stepped whole: the kernel's vector body is the same
    arithmetic per number, and only its scalar tail (a row's last few numbers when
    stepped alone) differs, which such rows never reach.
    """

    def __init__(
        self, params: MLP, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8
    ) -> None:
        self.params = params
        self.betas, self.eps = betas, eps
        self.exp_avg = [torch.zeros_like(p) for p in params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in params]
        # torch's Adam keeps one step count per parameter tensor: here per (learner, tensor)
        step_dtype = torch.float64 if params[0].dtype == torch.float64 else torch.float32
        self.steps = torch.zeros(params[0].shape[0], len(params), dtype=step_dtype)
        #: per learner, views of its rows (made once: the tensors are updated in place)
        self.rows = [
            (
                [p[j] for p in params],
                [a[j] for a in self.exp_avg],
                [q[j] for q in self.exp_avg_sq],
                list(self.steps[j].unbind(0)),
            )
            for j in range(params[0].shape[0])
        ]
        #: the tensors that can be stepped whole (rows of a multiple of WHOLE_ROWS numbers)
        self.whole = [p[0].numel() % WHOLE_ROWS == 0 for p in params]

    @torch.no_grad()
    def step(self, grads: MLP, lr: torch.Tensor, index: torch.Tensor | None) -> None:
        """One step of the learners ``index`` (None: all) with gradients ``grads`` (of
        those learners, in ``index`` order) and learning rates ``lr`` (of every learner,
        shape ``(L,)``). Gradients of any memory layout are accepted: the fused kernel
        reads a gradient as flat memory in its parameter's layout, so a gradient in another
        layout (a weight's from ``baddbmm`` is transposed) is copied into it first."""
        grads = [_in_layout(g, p) for g, p in zip(grads, self.params, strict=True)]
        position = {j: k for k, j in enumerate(range(len(lr)) if index is None else index.tolist())}
        groups = _by_value(lr, index)
        whole = self._whole(index, len(groups))
        for rate, learners in groups.items():
            lists: dict[str, list[torch.Tensor]] = {
                "params": [self.params[k] for k in whole],
                "grads": [grads[k] for k in whole],
                "avg": [self.exp_avg[k] for k in whole],
                "sq": [self.exp_avg_sq[k] for k in whole],
                "steps": [self.rows[0][3][k] for k in whole],
            }
            rest = [k for k in range(len(self.params)) if k not in whole]
            for j in learners:
                params, avg, sq, steps = self.rows[j]
                lists["params"] += [params[k] for k in rest]
                lists["grads"] += [grads[k][position[j]] for k in rest]
                lists["avg"] += [avg[k] for k in rest]
                lists["sq"] += [sq[k] for k in rest]
                lists["steps"] += [steps[k] for k in rest]
            self._adam(lists, rate)
        if whole:  # the call counted row 0's steps of the whole tensors: every row's
            self.steps[1:, whole] = self.steps[0, whole]

    def _whole(self, index: torch.Tensor | None, n_rates: int) -> list[int]:
        """The tensors :meth:`step` steps whole: all learners, one rate, one step count."""
        if index is not None or n_rates != 1 or not any(self.whole):
            return []
        same = (self.steps == self.steps[:1]).all(0).tolist()
        return [k for k, ok in enumerate(self.whole) if ok and same[k]]

    def _adam(self, lists: dict[str, list[torch.Tensor]], rate: float) -> None:
        from torch.optim.adam import adam

        tensors = [lists[k] for k in ("params", "grads", "avg", "sq")]
        beta1, beta2 = self.betas
        adam(
            *tensors, [], lists["steps"], lr=rate, beta1=beta1, beta2=beta2, eps=self.eps, **_FUSED
        )

    def state_dict(self) -> dict[str, list[torch.Tensor] | torch.Tensor]:
        """Moments and step counts (plain tensors)."""
        return {
            "exp_avg": [t.clone() for t in self.exp_avg],
            "exp_avg_sq": [t.clone() for t in self.exp_avg_sq],
            "steps": self.steps.clone(),
        }

    @torch.no_grad()
    def load_state_dict(self, state: dict[str, list[torch.Tensor] | torch.Tensor]) -> None:
        """Copy :meth:`state_dict`'s ``state`` in, in place."""
        for dst, src in zip(self.exp_avg, state["exp_avg"], strict=True):
            dst.copy_(src)
        for dst, src in zip(self.exp_avg_sq, state["exp_avg_sq"], strict=True):
            dst.copy_(src)
        self.steps.copy_(state["steps"])  # type: ignore[arg-type]


def _in_layout(grad: torch.Tensor, param: torch.Tensor) -> torch.Tensor:
    """``grad`` (a few learners of ``param``) laid out as ``param`` is (itself when it
    already is)."""
    same = all(
        n == 1 or a == b for n, a, b in zip(grad.shape, grad.stride(), param.stride(), strict=True)
    )
    if same:
        return grad
    out = torch.empty_like(param[: grad.shape[0]])
    if grad.dim() == 3 and grad[0].numel() >= _BLOCKED_COPY and grad[0].t().is_contiguous():
        # a weight's gradient from ``baddbmm`` is each learner's matrix transposed: torch
        # copies a 2-D transpose block by block, a batch of them element by element
        for dst, src in zip(out, grad, strict=True):
            dst.copy_(src)
        return out
    return out.copy_(grad)


#: the size from which torch copies a transposed 2-D matrix block by block
#: (``copy_transpose_valid`` in ATen's ``Copy.cpp``: 60 x 60 numbers)
_BLOCKED_COPY = 60 * 60


class RowReplay:
    """One ring buffer per learner, as one tensor ``(L, capacity, d)`` holding every field
    side by side (``widths``: each field's width, in order).

    The capacity grows by doubling up to ``buffer_size`` (a buffer never wraps before it
    is full, so growing keeps every position); each learner's transitions land in the
    order they arrive, as in its own ``LazyTensorStorage``. Sampling draws uniform
    positions of each learner's filled part from the generator given for it.
    """

    def __init__(self, n_learners: int, buffer_size: int, widths: dict[str, int]) -> None:
        self.n, self.buffer_size, self.widths = n_learners, int(buffer_size), dict(widths)
        self.capacity = min(self.buffer_size, 1024)
        self.slices: dict[str, slice] = {}
        start = 0
        for key, width in widths.items():
            self.slices[key] = slice(start, start + width)
            start += width
        self.data = torch.zeros(n_learners, self.capacity, start)
        self.size = torch.zeros(n_learners, dtype=torch.int64)
        self.ptr = torch.zeros(n_learners, dtype=torch.int64)

    def _grow(self, needed: int) -> None:
        capacity = self.capacity
        while capacity < min(needed, self.buffer_size):
            capacity *= 2
        capacity = min(capacity, self.buffer_size)
        if capacity == self.capacity:
            return
        new = self.data.new_zeros(self.n, capacity, self.data.shape[-1])
        new[:, : self.capacity] = self.data
        self.data, self.capacity = new, capacity

    def extend(self, learner: torch.Tensor, fields: dict[str, torch.Tensor]) -> None:
        """Append transition ``j`` (``fields[k][j]``) to learner ``learner[j]``'s buffer,
        in order (a learner given more than its capacity keeps its latest)."""
        if learner.numel() == 0:
            return
        counts = torch.bincount(learner, minlength=self.n)
        self._grow(int((self.size + counts).max()))
        order = torch.argsort(learner, stable=True)
        owner = learner[order]
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.arange(len(owner)) - starts[owner]
        keep = rank >= counts[owner] - self.capacity
        owner, rank, order = owner[keep], rank[keep], order[keep]
        pos = (self.ptr[owner] + rank) % self.capacity
        rows = torch.cat([fields[k].to(self.data.dtype) for k in self.widths], -1)
        self.data[owner, pos] = rows[order]
        self.ptr = (self.ptr + counts) % self.capacity
        self.size = torch.minimum(self.size + counts, torch.tensor(self.capacity))

    def sample(
        self, index: torch.Tensor, batch: int, generators: Sequence[torch.Generator]
    ) -> dict[str, torch.Tensor]:
        """A minibatch of ``batch`` transitions of each learner ``index[k]`` (positions
        drawn from ``generators[k]``): every field of shape ``(len(index), batch, d)``."""
        sizes = self.size[index].tolist()
        picks = [
            torch.randint(size, (batch,), generator=gen)
            for size, gen in zip(sizes, generators, strict=True)
        ]
        flat = (index[:, None] * self.capacity + torch.stack(picks)).reshape(-1)
        rows = self.data.reshape(-1, self.data.shape[-1]).index_select(0, flat)
        rows = rows.reshape(len(index), batch, -1)
        return {k: rows[..., sl] for k, sl in self.slices.items()}

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The filled part of every buffer and its pointers (plain tensors)."""
        filled = int(self.size.max()) if self.n else 0
        return {
            "data": self.data[:, :filled].clone(),
            "size": self.size.clone(),
            "ptr": self.ptr.clone(),
            "capacity": torch.tensor(self.capacity),
        }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Load :meth:`state_dict`'s ``state``."""
        self.capacity = int(state["capacity"])
        saved = state["data"]
        self.data = saved.new_zeros(self.n, self.capacity, saved.shape[-1])
        self.data[:, : saved.shape[1]] = saved
        self.size, self.ptr = state["size"].clone(), state["ptr"].clone()

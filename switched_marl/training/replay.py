"""R replay buffers in one stacked TensorDict (one row per learner), written and sampled
together with TorchRL's ``LazyTensorStorage`` + ``RandomSampler`` semantics per row."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase

__all__ = ["StackedReplay"]


class StackedReplay:
    """R replay buffers in one ``(R, capacity)`` TensorDict, written and sampled together.

    Row ``r`` is one learner's buffer (a seed's, or one region learner of a seed), with the
    semantics of ``TensorDictReplayBuffer(LazyTensorStorage(capacity))``: a round-robin
    write cursor, ``len = min(written, capacity)``, and uniform indices ``torch.randint(0,
    len, (batch_size,))`` from torch's generator (TorchRL's ``RandomSampler``; the caller
    swaps in the seed's generator state). The storage is allocated uninitialised, like
    ``LazyTensorStorage``'s: slots that were never written are never sampled, and untouched
    memory pages stay virtual.
    """

    def __init__(self, n_rows: int, capacity: int) -> None:
        if n_rows < 1 or capacity < 1:
            raise ValueError(f"n_rows and capacity must be >= 1, got {n_rows}, {capacity}")
        self.n_rows, self.capacity = n_rows, capacity
        self.data: TensorDictBase | None = None
        self.cursor = torch.zeros(n_rows, dtype=torch.int64)
        self.lengths = [0] * n_rows
        self._rows: torch.Tensor | None = None

    def length(self, row: int) -> int:
        """How many transitions row ``row`` holds."""
        return self.lengths[row]

    def extend(self, td: TensorDictBase) -> None:
        """Append ``td`` of shape ``(R, F)``: F transitions to every row."""
        r, f = td.shape
        if r != self.n_rows:
            raise ValueError(f"expected {self.n_rows} rows in dim 0, got shape {td.shape}")
        self.add(torch.arange(r).repeat_interleave(f), td.reshape(r * f))

    def add(self, rows: torch.Tensor, td: TensorDictBase) -> None:
        """Append transition ``td[m]`` to row ``rows[m]``, in order (``td`` of shape (M,))."""
        if td.ndim != 1 or rows.shape != td.shape:
            raise ValueError(f"rows {tuple(rows.shape)} and td {tuple(td.shape)} must be (M,)")
        if self.data is None:
            cap, n = self.capacity, self.n_rows
            self.data = td[0].apply(lambda t: t.new_empty((n, cap, *t.shape)), batch_size=[n, cap])
        counts = torch.bincount(rows, minlength=self.n_rows)
        if int(counts.max()) > self.capacity:
            raise ValueError(f"more than capacity={self.capacity} transitions for one row")
        # rank of each transition among those of its row, in order
        order = torch.argsort(rows, stable=True)
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.empty_like(rows)
        rank[order] = torch.arange(rows.numel()) - starts[rows[order]]
        self.data[rows, (self.cursor[rows] + rank) % self.capacity] = td
        self.cursor = (self.cursor + counts) % self.capacity
        for row, c in enumerate(counts.tolist()):
            if c:
                self.lengths[row] = min(self.lengths[row] + c, self.capacity)

    def state_dict(self) -> dict[str, Any]:
        """The written transitions, cursors and lengths (for a checkpoint)."""
        n = max(self.lengths)
        data = None if self.data is None else self.data[:, :n].clone()
        return {"data": data, "cursor": self.cursor.clone(), "lengths": list(self.lengths)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load :meth:`state_dict`'s ``state`` into this (empty) buffer."""
        data = state["data"]
        if data is not None:
            cap, n = self.capacity, self.n_rows
            self.data = data[0, 0].apply(
                lambda t: t.new_empty((n, cap, *t.shape)), batch_size=[n, cap]
            )
            self.data[:, : data.shape[1]] = data
        self.cursor = state["cursor"].clone()
        self.lengths = list(state["lengths"])

    def draw(self, row: int, batch_size: int) -> torch.Tensor:
        """Sample indices for row ``row``, from torch's (swapped-in) generator."""
        return torch.randint(0, self.lengths[row], (batch_size,))

    def gather(self, index: torch.Tensor, rows: torch.Tensor | None = None) -> TensorDictBase:
        """The transitions at ``index`` ``(L, B)``: row ``l`` of the result from buffer row
        ``rows[l]`` (default: every row, in order)."""
        if self.data is None:
            raise RuntimeError("StackedReplay.gather before any add")
        if rows is not None:
            return self.data[rows[:, None].expand(index.shape), index]
        if self._rows is None or self._rows.shape != index.shape:
            self._rows = torch.arange(self.n_rows)[:, None].expand(index.shape)
        return self.data[self._rows, index]

"""The one simulator: region lookup, Euler step and costs, batched, for numpy and torch.

Every adapter (PettingZoo, Gymnasium, TorchRL) and every solver steps systems through
:class:`Simulator`; the dynamics and costs are written once, in :meth:`Simulator.step`,
against a five-function backend namespace, so numpy (fast for one environment) and torch
(fast for batches, on any device) run the same lines.

All regions are evaluated with one matrix product and the active one is selected, which
costs ``O(regions)`` flops per state but keeps a step to a dozen array operations.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np

__all__ = ["Simulator"]


def _numpy_backend() -> SimpleNamespace:
    return SimpleNamespace(
        name="numpy",
        asarray=lambda a: np.asarray(a, dtype=np.float64),
        concat=lambda parts: np.concatenate(parts, axis=-1),
        amax=lambda a: a.max(axis=-1),
        amin=lambda a: a.min(axis=-1),
        argmin=lambda a: a.argmin(axis=-1),
        clip=np.clip,
        clip_min0=lambda a: np.maximum(a, 0.0),
        arange=lambda k: np.arange(k),
        ones=lambda k: np.ones((k, 1)),
    )


def _torch_backend(device: Any, dtype: Any) -> SimpleNamespace:
    import torch

    return SimpleNamespace(
        name="torch",
        asarray=lambda a: torch.as_tensor(np.asarray(a), dtype=dtype, device=device),
        concat=lambda parts: torch.cat(parts, dim=-1),
        amax=lambda a: a.amax(dim=-1),
        amin=lambda a: a.amin(dim=-1),
        argmin=lambda a: a.argmin(dim=-1),
        clip=torch.clamp,
        clip_min0=lambda a: a.clamp_min(0.0),
        arange=lambda k: torch.arange(k, device=device),
        ones=lambda k: torch.ones((k, 1), dtype=dtype, device=device),
    )


class Simulator:
    """Batched region lookup, forward-Euler step and costs of one ``SwitchedSystem``.

    Args:
        system: the validated system.
        backend: ``"numpy"`` (float64 arrays) or ``"torch"``.
        device: torch device (torch backend only).
        dtype: torch dtype (torch backend only; default ``torch.float64``).

    All methods take batches: states ``x`` of shape ``(B, n)``, controls ``u`` of shape
    ``(B, m)``; they return arrays of the same backend.
    """

    def __init__(
        self, system: Any, backend: str = "numpy", device: Any = None, dtype: Any = None
    ) -> None:
        if backend == "numpy":
            xp = _numpy_backend()
        elif backend == "torch":
            import torch

            xp = _torch_backend(device, dtype or torch.float64)
        else:
            raise ValueError(f"backend must be 'numpy' or 'torch', got {backend!r}")
        self.system = system
        self.backend = backend
        self.xp = xp
        n, m, regions = system.state_dim, system.control_dim, system.regions
        n_regions = len(regions)
        self.n, self.m, self.n_regions = n, m, n_regions

        # Cells padded to a common row count by repeating a row (max is unchanged), and
        # regions padded to a common cell count by repeating a cell (min is unchanged).
        cells = [cell for r in regions for cell in r.cells]
        rows = max(c.G.shape[0] for c in cells)
        g_all = np.stack([np.vstack([c.G] + [c.G[-1:]] * (rows - c.G.shape[0])) for c in cells])
        h_all = np.stack([np.concatenate([c.h, [c.h[-1]] * (rows - c.h.shape[0])]) for c in cells])
        self._rows = rows
        self._g = xp.asarray(g_all.reshape(-1, n).T)  # (n, cells*rows)
        self._h = xp.asarray(h_all.reshape(-1))
        self._n_cells = len(cells)
        counts = [len(r.cells) for r in regions]
        self._single_cell = max(counts) == 1
        idx, start = [], 0
        for k in counts:
            idx.append(list(range(start, start + k)) + [start + k - 1] * (max(counts) - k))
            start += k
        self._cell_index: Any = np.asarray(idx)
        if backend == "torch":
            import torch

            self._cell_index = torch.as_tensor(self._cell_index, device=device)

        # One product z @ K with z = [x, u, 1] gives, for every region, f_q = A x + B u + c
        # and W_q z with W = blockdiag(Q, R, 0), so the stage cost is 0.5 * z' W_q z.
        width = n + m + 1
        k_mat = np.zeros((width, n_regions, n + width))
        for i, r in enumerate(regions):
            k_mat[:, i, :n] = np.hstack([r.A, r.B, r.c[:, None]]).T
            w = np.zeros((width, width))
            w[:n, :n], w[n : n + m, n : n + m] = r.Q, r.R
            k_mat[:, i, n:] = w
        self._k = xp.asarray(k_mat.reshape(width, -1))
        p = system.terminal_P if system.terminal_P is not None else np.zeros((n, n))
        self._p = xp.asarray(p)
        self._has_terminal = system.terminal_P is not None
        self._u_low = xp.asarray(system.u_low)
        self._u_high = xp.asarray(system.u_high)
        self._dt = float(system.dt)
        self._batch_cache: dict[int, tuple[Any, Any]] = {}

    def asarray(self, a: Any) -> Any:
        """Convert ``a`` to this backend's float array (float64 unless set otherwise)."""
        return self.xp.asarray(a)

    def _batch_constants(self, batch: int) -> tuple[Any, Any]:
        out = self._batch_cache.get(batch)
        if out is None:
            out = self._batch_cache[batch] = (self.xp.arange(batch), self.xp.ones(batch))
        return out

    def violation(self, x: Any) -> Any:
        """Per-region violation ``min_cells max_rows (G x - h)``, shape ``(B, regions)``."""
        xp = self.xp
        s = (x @ self._g - self._h).reshape(x.shape[0], self._n_cells, self._rows)
        cell_v = xp.amax(s) if self._rows > 1 else s[..., 0]
        if self._single_cell:
            return cell_v
        return xp.amin(cell_v[:, self._cell_index])

    def region(self, x: Any) -> Any:
        """Region index of each state (see the ownership rule in ``systems.system``)."""
        return self.xp.argmin(self.xp.clip_min0(self.violation(x)))

    def clip(self, u: Any) -> Any:
        """Clip controls to the card's bounds (the documented treatment of out-of-range u)."""
        return self.xp.clip(u, self._u_low, self._u_high)

    def step(self, x: Any, u: Any, q: Any = None) -> tuple[Any, Any, Any]:
        """One Euler step of the batch: returns ``(x_next, cost, region)``.

        ``cost`` is the stage cost times dt, ``L_q(x, u) * dt``, so a rollout's summed cost
        plus :meth:`terminal_cost` is J; ``region`` is q(x), the region that acted. ``u``
        must already be within bounds (see :meth:`clip`). ``q`` may pass ``region(x)`` when
        the caller already has it.
        """
        xp, n, batch = self.xp, self.n, x.shape[0]
        rows, ones = self._batch_constants(batch)
        if q is None:
            q = self.region(x)
        z = xp.concat([x, u, ones])
        y = (z @ self._k).reshape(batch, self.n_regions, -1)[rows, q]
        x_next = x + self._dt * y[:, :n]
        cost = (0.5 * self._dt) * (y[:, n:] * z).sum(-1)
        return x_next, cost, q

    def terminal_cost(self, x: Any) -> Any:
        """Terminal cost ``0.5 x' P x`` of each state (zeros when the card has none)."""
        if not self._has_terminal:
            return (x * 0.0).sum(-1)
        return 0.5 * ((x @ self._p) * x).sum(-1)

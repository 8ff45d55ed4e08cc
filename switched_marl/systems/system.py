"""The switched-system model: regions, per-region affine dynamics and quadratic costs.

A :class:`SwitchedSystem` is immutable data loaded from a card. The dynamics and costs are
evaluated only by :class:`~switched_marl.systems.simulator.Simulator` (one implementation,
run by numpy for single environments and by torch for batches).

Problem posed (forward Euler, as the paper)::

    x_{k+1} = x_k + dt * (A_q x_k + B_q u_k + c_q),      q = q(x_k)
    J       = sum_k dt * 0.5 * (x_k' Q_q x_k + u_k' R_q u_k) + 0.5 * x_N' P x_N

Region rule q(x): every region is a union of closed convex cells {x : G x <= h}. The
violation of a cell is max_j (G x - h)_j and of a region the minimum over its cells;
q(x) = argmin_i max(violation_i(x), 0), ties going to the region listed first. So a state
inside exactly one region gets that region; a state on a shared boundary belongs to the
region listed first in the card; a state outside every region (only possible outside the
domain box when the cells are bounded) belongs to the least violated region.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Cell", "Region", "SwitchedSystem"]


@dataclass(frozen=True)
class Cell:
    """A closed convex polyhedron {x : G x <= h}."""

    G: np.ndarray
    h: np.ndarray

    def contains(self, x: np.ndarray, tol: float = 0.0) -> bool:
        """Whether ``x`` satisfies every inequality up to ``tol``."""
        return bool(np.all(self.G @ np.asarray(x, dtype=np.float64) - self.h <= tol))


@dataclass(frozen=True)
class Region:
    """One region: its cells, affine dynamics x' = A x + B u + c, and stage-cost weights."""

    name: str
    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    cells: tuple[Cell, ...]
    description: str = ""


@dataclass(frozen=True, eq=False)
class SwitchedSystem:
    """A validated, versioned piecewise-affine switched system (see the module docstring)."""

    id: str
    version: int
    name: str
    summary: str
    state_dim: int
    control_dim: int
    dt: float
    tf: float
    horizon: int
    x0: np.ndarray
    x0_distribution: tuple[np.ndarray, np.ndarray] | None
    u_low: np.ndarray
    u_high: np.ndarray
    domain_low: np.ndarray
    domain_high: np.ndarray
    regions: tuple[Region, ...]
    terminal_P: np.ndarray | None
    card: dict[str, Any] = field(repr=False)
    card_path: Path = field(repr=False)

    @property
    def n_regions(self) -> int:
        """Number of regions (= agents in the multi-agent views)."""
        return len(self.regions)

    @property
    def region_names(self) -> list[str]:
        """Region names in card order (this order breaks ties on shared boundaries)."""
        return [r.name for r in self.regions]

    @property
    def reference(self) -> dict[str, Any]:
        """The card's ``reference`` table (the optimum, once computed)."""
        return self.card.get("reference", {})

    def simulator(self, backend: str = "numpy", **kwargs: Any) -> Any:
        """Return a :class:`~switched_marl.systems.simulator.Simulator` over this system."""
        from switched_marl.systems.simulator import Simulator

        return Simulator(self, backend=backend, **kwargs)

    def region_of(self, x: np.ndarray) -> np.ndarray:
        """Region index of each state in ``x`` (shape ``(..., n)``), by the documented rule."""
        return self.simulator("numpy").region(np.asarray(x, dtype=np.float64))

    def rollout(self, controls: np.ndarray, x0: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Apply an open-loop control sequence (shape ``(N, m)``) in float64.

        Returns a dict with ``x`` (N+1, n), ``u`` (N, m, after clipping), ``region`` (N,),
        ``stage_cost`` (N,), ``terminal_cost`` (scalar) and ``J`` (scalar).
        """
        sim = self.simulator("numpy")
        u = np.asarray(controls, dtype=np.float64).reshape(self.horizon, self.control_dim)
        x = np.empty((self.horizon + 1, self.state_dim))
        x[0] = self.x0 if x0 is None else np.asarray(x0, dtype=np.float64)
        costs = np.empty(self.horizon)
        regions = np.empty(self.horizon, dtype=np.int64)
        u_applied = np.empty_like(u)
        for k in range(self.horizon):
            u_applied[k] = sim.clip(u[k : k + 1])[0]
            nxt, cost, q = sim.step(x[k : k + 1], u_applied[k : k + 1])
            x[k + 1], costs[k], regions[k] = nxt[0], cost[0], q[0]
        terminal = float(sim.terminal_cost(x[-1:])[0])
        return {
            "x": x,
            "u": u_applied,
            "region": regions,
            "stage_cost": costs,
            "terminal_cost": np.float64(terminal),
            "J": np.float64(costs.sum() + terminal),
        }

    def zero_control_cost(self) -> float:
        """J of u = 0 from x0 (the zero point of the normalised score)."""
        return float(self.rollout(np.zeros((self.horizon, self.control_dim)))["J"])

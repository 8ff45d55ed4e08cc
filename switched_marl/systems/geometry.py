"""Exact checks that a card's regions partition its domain box.

Every cell, cut to the domain box, must have an interior; no two cells may share interior
points; and the cells' volumes must add up to the box's volume (so, with no overlap, they
cover it up to a set of measure zero). Interiors and overlaps are decided by Chebyshev-ball
linear programs (SciPy's HiGHS), volumes by exact convex hulls of the cell vertices.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection

__all__ = ["cell_polytope", "chebyshev_ball", "check_partition"]

_REL_TOL = 1e-9


def cell_polytope(
    g: np.ndarray, h: np.ndarray, low: np.ndarray, high: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The cell {G x <= h} cut to the box [low, high], as unit-norm rows ``(A, b)``."""
    n = g.shape[1]
    a = np.vstack([g, np.eye(n), -np.eye(n)])
    b = np.concatenate([h, high, -low])
    norms = np.linalg.norm(a, axis=1)
    return a / norms[:, None], b / norms


def chebyshev_ball(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the largest ball in {A x <= b} (rows of unit norm).

    The radius is negative when the polytope is empty.
    """
    n = a.shape[1]
    cost = np.zeros(n + 1)
    cost[-1] = -1.0
    a_ub = np.hstack([a, np.ones((a.shape[0], 1))])
    res = linprog(cost, A_ub=a_ub, b_ub=b, bounds=[(None, None)] * n + [(None, 1e6)])
    if res.status == 2:  # infeasible even with a negative radius cannot happen; be safe
        return np.zeros(n), -np.inf
    if res.status != 0:
        raise RuntimeError(f"Chebyshev-ball LP failed: {res.message}")
    return res.x[:n], float(res.x[-1])


def _volume_and_box(
    a: np.ndarray, b: np.ndarray, centre: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    if a.shape[1] == 1:
        col = a[:, 0]
        upper = np.min(b[col > 0] / col[col > 0])
        lower = np.max(b[col < 0] / col[col < 0])
        return float(upper - lower), np.array([lower]), np.array([upper])
    hs = HalfspaceIntersection(np.hstack([a, -b[:, None]]), centre)
    pts = hs.intersections
    return float(ConvexHull(pts).volume), pts.min(axis=0), pts.max(axis=0)


def check_partition(system: Any, error: Callable[[str, str], Exception]) -> None:
    """Raise ``error(field, message)`` unless the regions partition the domain box.

    Args:
        system: the ``SwitchedSystem`` being built.
        error: factory of the exception to raise (names the card file).
    """
    low, high = system.domain_low, system.domain_high
    scale = float(np.max(high - low))
    box_volume = float(np.prod(high - low))
    cells: list[tuple[str, str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    total = 0.0
    for i, region in enumerate(system.regions):
        for j, cell in enumerate(region.cells):
            field = f"regions[{i}].cells[{j}]"
            a, b = cell_polytope(cell.G, cell.h, low, high)
            centre, radius = chebyshev_ball(a, b)
            if radius <= _REL_TOL * scale:
                raise error(
                    field,
                    f"cell of region {region.name!r} has no interior inside the domain box "
                    f"(G={cell.G.tolist()}, h={cell.h.tolist()})",
                )
            volume, lo, hi = _volume_and_box(a, b, centre)
            total += volume
            cells.append((field, region.name, a, b, lo, hi))

    for p, (f1, r1, a1, b1, lo1, hi1) in enumerate(cells):
        for f2, r2, a2, b2, lo2, hi2 in cells[p + 1 :]:
            if np.any(np.minimum(hi1, hi2) - np.maximum(lo1, lo2) <= _REL_TOL * scale):
                continue  # bounding boxes share no interior
            centre, radius = chebyshev_ball(np.vstack([a1, a2]), np.concatenate([b1, b2]))
            if radius > _REL_TOL * scale:
                raise error(
                    "regions",
                    f"{f1} (region {r1!r}) and {f2} (region {r2!r}) overlap: both contain "
                    f"x = {np.round(centre, 9).tolist()} in their interiors",
                )

    if total < box_volume * (1.0 - 1e-7):
        witness = _uncovered_point(system)
        where = f"; e.g. x = {witness.tolist()} is in no region" if witness is not None else ""
        raise error(
            "regions",
            f"the regions cover only {100.0 * total / box_volume:.4f}% of the domain box "
            f"[{low.tolist()}, {high.tolist()}]{where}",
        )


def _uncovered_point(system: Any) -> np.ndarray | None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(system.domain_low, system.domain_high, size=(20000, system.state_dim))
    sim = system.simulator("numpy")
    bad = np.nonzero(sim.violation(pts).min(axis=-1) > 0)[0]
    return np.round(pts[bad[0]], 6) if bad.size else None

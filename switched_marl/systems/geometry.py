"""Checks that a card's regions partition its domain box.

Every cell, cut to the domain box, must have an interior; no two cells may share interior
points; and the cells must cover the box. Interiors and overlaps are decided by
Chebyshev-ball linear programs (SciPy's HiGHS), polynomial in the dimension.

Coverage is exact up to ``EXACT_PARTITION_MAX_DIM`` state dimensions
(:mod:`switched_marl.limits`, default 6): the cells' volumes, from exact convex hulls of
their vertices, must add up to the box's volume. The number of vertices grows
exponentially with the dimension (8-D took 4 s, 10-D over 5 minutes), so above that
limit coverage is checked by sampling :data:`COVERAGE_SAMPLES` points of the box (a fixed
generator, so the check is reproducible): a gap smaller than about 1 / COVERAGE_SAMPLES
of the box's volume can pass unseen there. Either way a gap is reported with a point that
no region covers.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection

from switched_marl.limits import hint, limit

__all__ = ["COVERAGE_SAMPLES", "cell_polytope", "chebyshev_ball", "check_partition"]

_REL_TOL = 1e-9
COVERAGE_SAMPLES = 20000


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
    """Raise ``error(field, message)`` unless the regions partition the domain box
    (exactly up to ``EXACT_PARTITION_MAX_DIM`` dimensions, else by sampling).

    Args:
        system: the ``SwitchedSystem`` being built.
        error: factory of the exception to raise (names the card file).
    """
    low, high = system.domain_low, system.domain_high
    scale = float(np.max(high - low))
    exact = system.state_dim <= limit("EXACT_PARTITION_MAX_DIM")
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
            if exact:
                volume, lo, hi = _volume_and_box(a, b, centre)
                total += volume
            else:  # the bounding box by 2n LPs (no vertex enumeration)
                lo, hi = _bounding_box(a, b)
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

    if exact and total >= box_volume * (1.0 - 1e-7):
        return
    witness = _uncovered_point(system, [(a, b) for _, _, a, b, _, _ in cells], scale)
    if witness is None:
        if exact:  # the volumes say there is a gap, though no probe found a point of it
            raise error(
                "regions",
                f"the regions cover only {100.0 * total / box_volume:.6f}% of the domain box "
                f"[{low.tolist()}, {high.tolist()}] (volume {box_volume - total:.3g} uncovered)",
            )
        return
    how = (
        f"the regions cover only {100.0 * total / box_volume:.6f}% of"
        if exact
        else "the regions do not cover"
    )
    method = (
        ""
        if exact
        else f" (sampled check above {system.state_dim - 1}-D "
        + hint("EXACT_PARTITION_MAX_DIM")
        + ")"
    )
    raise error(
        "regions",
        f"{how} the domain box [{low.tolist()}, {high.tolist()}]: x = {witness.tolist()} "
        f"is in no region{method}",
    )


def _bounding_box(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = a.shape[1]
    lo, hi = np.empty(n), np.empty(n)
    for k in range(n):
        for sign, out in ((1.0, lo), (-1.0, hi)):
            cost = np.zeros(n)
            cost[k] = sign
            res = linprog(cost, A_ub=a, b_ub=b, bounds=[(None, None)] * n)
            if res.status != 0:
                raise RuntimeError(f"bounding-box LP failed: {res.message}")
            out[k] = res.x[k]
    return lo, hi


def _covered(cells: list[tuple[np.ndarray, np.ndarray]], pts: np.ndarray, tol: float) -> np.ndarray:
    """Which of ``pts`` lie in some cell (``tol``: slack on each inequality)."""
    covered = np.zeros(len(pts), dtype=bool)
    for a, b in cells:
        covered |= np.all(pts @ a.T <= b + tol, axis=1)
    return covered


def _uncovered_point(
    system: Any, cells: list[tuple[np.ndarray, np.ndarray]], scale: float
) -> np.ndarray | None:
    """A point of the domain box in no cell, or None: first just outside the centre of
    each cell's facets (a gap, however thin, borders some facet), then random samples."""
    low, high = system.domain_low, system.domain_high
    tol = 1e-12 * scale
    candidates = []
    for a, b in cells:
        for k in range(len(b)):
            # the facet's Chebyshev centre within the cell, nudged outward along its normal
            others = np.delete(np.arange(len(b)), k)
            n = a.shape[1]
            cost = np.zeros(n + 1)
            cost[-1] = -1.0
            a_ub = np.hstack([a[others], np.ones((len(others), 1))])
            res = linprog(
                cost,
                A_ub=a_ub,
                b_ub=b[others],
                A_eq=np.append(a[k], 0.0)[None, :],
                b_eq=b[k : k + 1],
                bounds=[(None, None)] * n + [(0.0, 1e6)],
            )
            if res.status == 0 and res.x[-1] > 0:
                step = min(1e-9 * scale, 0.5 * res.x[-1])
                candidates.append(res.x[:n] + step * a[k])
    rng = np.random.default_rng(0)
    samples = rng.uniform(low, high, size=(COVERAGE_SAMPLES, system.state_dim))
    pts = np.vstack([np.array(candidates).reshape(-1, system.state_dim), samples])
    inside = np.all((pts >= low) & (pts <= high), axis=1)
    bad = np.nonzero(inside & ~_covered(cells, pts, tol))[0]
    return np.round(pts[bad[0]], 12) if bad.size else None

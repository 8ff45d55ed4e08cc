"""The optimisers' view of a card: its modes (convex cells), the search box, box exit bound.

Shared by the fixed-sequence QP and hull relaxation (:mod:`~switched_marl.optimal.qp`), the
reachable polygons (:mod:`~switched_marl.optimal.reach`) and the MIQP
(:mod:`~switched_marl.optimal.miqp`); it imports none of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from switched_marl.systems import SwitchedSystem

__all__ = [
    "Mode",
    "box_exit_cost",
    "euler_growth",
    "modes_of",
    "reachable_boxes",
    "search_box",
    "search_pad",
]

#: pads tried by :func:`search_pad`, in units of the card's domain size per side
PADS = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0)


@dataclass(frozen=True)
class Mode:
    """One convex cell ``{G x <= h}`` of region ``region`` (index in card order)."""

    region: int
    cell: int
    G: np.ndarray
    h: np.ndarray


def modes_of(system: SwitchedSystem) -> list[Mode]:
    """Every (region, cell) pair of ``system``, in card order."""
    return [
        Mode(i, j, np.asarray(c.G, float), np.asarray(c.h, float))
        for i, r in enumerate(system.regions)
        for j, c in enumerate(r.cells)
    ]


def _box(system: SwitchedSystem, pad: float) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(system.domain_low, float), np.asarray(system.domain_high, float)
    size = hi - lo
    return lo - pad * size, hi + pad * size


_PAD_CACHE: dict[int, tuple[SwitchedSystem, float]] = {}


def search_pad(system: SwitchedSystem) -> float:
    """The pad of :func:`search_box`: the first of :data:`PADS` whose exit bound beats J_zero.

    The zero control is feasible, so ``J* <= J_zero``; once :func:`box_exit_cost` of the box
    exceeds J_zero, no trajectory that leaves the box can be optimal and the box restriction
    is justified whatever the incumbent. Cards whose bound never exceeds it get the largest.
    """
    hit = _PAD_CACHE.get(id(system))
    if hit is not None and hit[0] is system:
        return hit[1]
    j_zero = system.zero_control_cost()
    pad = PADS[-1]
    for p in PADS:
        if box_exit_cost(system, _box(system, p)) > j_zero:
            pad = p
            break
    _PAD_CACHE[id(system)] = (system, pad)
    return pad


def search_box(system: SwitchedSystem) -> tuple[np.ndarray, np.ndarray]:
    """The state box the solvers search in: the card's domain widened by :func:`search_pad`.

    The env does not bound the state, but the optimisers need bounded cells for the hull
    relaxation; the restriction is justified by :func:`box_exit_cost` (see the searches).
    """
    return _box(system, search_pad(system))


def reachable_boxes(system: SwitchedSystem) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boxes ``[lo_k, hi_k]`` containing every state reachable at step k (k = 0..N).

    Interval arithmetic over every mode whose cell meets the previous box, intersected
    with :func:`search_box`; a valid over-approximation of the reachable sets.
    """
    s = system
    slo, shi = search_box(s)
    lo = hi = np.asarray(s.x0, float)
    out = [(lo.copy(), hi.copy())]
    n, dt = s.state_dim, s.dt
    for _ in range(s.horizon):
        nlo, nhi = np.full(n, np.inf), np.full(n, -np.inf)
        for md in modes_of(s):
            reg = s.regions[md.region]
            F = np.eye(n) + dt * reg.A
            Bd = dt * reg.B
            # crude cell intersection: skip modes whose cell misses the box
            cmin = np.minimum(md.G * lo, md.G * hi).sum(axis=1)
            if np.any(cmin > md.h + 1e-12):
                continue
            mid, rad = 0.5 * (lo + hi), 0.5 * (hi - lo)
            umid, urad = 0.5 * (s.u_low + s.u_high), 0.5 * (s.u_high - s.u_low)
            c = F @ mid + Bd @ umid + dt * reg.c
            r = np.abs(F) @ rad + np.abs(Bd) @ urad
            nlo, nhi = np.minimum(nlo, c - r), np.maximum(nhi, c + r)
        lo, hi = np.maximum(nlo, slo), np.minimum(nhi, shi)
        out.append((lo.copy(), hi.copy()))
    return out


def euler_growth(system: SwitchedSystem) -> tuple[float, float]:
    """``(f, beta)`` with ``|x_{k+1}|_2 <= f |x_k|_2 + dt beta`` for every mode and control.

    ``f = max_i ||I + dt A_i||_2`` and ``beta = max_i (||B_i||_2 |u|_max + |c_i|)``, with
    ``|u|_max`` the norm of the largest control in bounds (``beta = inf`` if unbounded).
    """
    s = system
    u_abs = np.maximum(np.abs(np.asarray(s.u_low, float)), np.abs(np.asarray(s.u_high, float)))
    n, dt = s.state_dim, s.dt
    f, beta = 0.0, 0.0
    for reg in s.regions:
        F = np.eye(n) + dt * np.asarray(reg.A, float)
        f = max(f, float(np.linalg.norm(F, 2)))
        bnorm = float(np.linalg.norm(np.atleast_2d(np.asarray(reg.B, float)), 2))
        beta = max(beta, bnorm * float(np.linalg.norm(u_abs)) + float(np.linalg.norm(reg.c)))
    return f, beta


def box_exit_cost(
    system: SwitchedSystem, box: tuple[np.ndarray, np.ndarray] | None = None
) -> float:
    """A lower bound on J of every trajectory (any controls in bounds) leaving :func:`search_box`.

    The searches restrict ``x_1..x_N`` to the search box; this bound is what makes that
    restriction harmless. A state outside the box has ``|x|_2 >= rho``, the distance from the
    origin to the box's nearest face. Every Euler step satisfies
    ``|x_{k+1}| <= f |x_k| + dt beta`` with ``f = max_i ||I + dt A_i||_2`` and
    ``beta = max_i (||B_i||_2 |u|_max + |c_i|)`` over all modes, so the first step K at
    which the state can reach ``rho`` from ``x0`` is bounded below, and the states before
    it satisfy ``|x_{K-j}| >= s_j`` with ``s_0 = rho``, ``s_j = (s_{j-1} - dt beta) / f``.
    Their stage costs give ``J >= dt/2 * lambda * sum_{j=1}^{K-1} s_j^2`` with ``lambda``
    the smallest eigenvalue of every mode's Q. The global lower bound over the
    unrestricted problem is ``min(bound in the box, this)``; when this exceeds the best J
    found, the box cannot exclude a better solution. Returns ``inf`` when the box cannot be
    left within the horizon and 0 when no bound holds (origin outside the box, unbounded
    controls or a singular Q). ``box`` defaults to :func:`search_box`.
    """
    s = system
    lo, hi = search_box(s) if box is None else box
    if not (np.all(lo < 0.0) and np.all(hi > 0.0)):
        return 0.0
    u_abs = np.maximum(np.abs(np.asarray(s.u_low, float)), np.abs(np.asarray(s.u_high, float)))
    if not np.all(np.isfinite(u_abs)):
        return 0.0
    rho = float(min((-lo).min(), hi.min()))
    dt = s.dt
    f, beta = euler_growth(s)
    lam = min(
        float(np.linalg.eigvalsh(0.5 * (np.asarray(r.Q, float) + np.asarray(r.Q, float).T)).min())
        for r in s.regions
    )
    if lam <= 0.0 or f <= 0.0:
        return 0.0
    r = float(np.linalg.norm(np.asarray(s.x0, float)))
    K = None
    for k in range(1, s.horizon + 1):
        r = f * r + dt * beta
        if r >= rho:
            K = k
            break
    if K is None:
        return np.inf
    total, sj = 0.0, rho
    for _ in range(1, K):
        sj = max(0.0, (sj - dt * beta) / f)
        total += sj * sj
    return 0.5 * dt * lam * total

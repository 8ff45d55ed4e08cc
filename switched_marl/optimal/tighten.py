"""Bound tightening for the branch and bound: reachable sets and cell-facet cuts.

For states of two or more dimensions the tree runs on a tightened relaxation
(:func:`tightened_relaxation`): reachable sets of the trajectories with J <= the first
incumbent (exact polygons in 2-D, template polyhedra in higher dimensions), sharpened by
optimisation-based cell-facet cuts (:func:`_sweep_cuts`). Every cut and exclusion holds for
each trajectory with J <= the cap, so a bound over the tightened relaxation, taken with the
cap (min of both), bounds every trajectory.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from switched_marl.optimal.hull import HullRelaxation
from switched_marl.optimal.qp import QPResult
from switched_marl.optimal.reach import ReachPolygons, reachable_polygons
from switched_marl.optimal.template import ReachTemplates, reachable_templates
from switched_marl.systems import SwitchedSystem

__all__ = ["reachable_sets", "tightened_relaxation"]


def reachable_sets(system: SwitchedSystem, J_max: float) -> ReachPolygons | ReachTemplates:
    """The reachable sets of the trajectories with J <= ``J_max``: exact polygons for 2-D
    states (:mod:`~switched_marl.optimal.reach`), template polyhedra in any other dimension
    (:mod:`~switched_marl.optimal.template`)."""
    if system.state_dim == 2:
        return reachable_polygons(system, J_max=J_max)
    return reachable_templates(system, J_max=J_max)


def _sweep_cuts(
    system: SwitchedSystem,
    reach: ReachPolygons | ReachTemplates,
    hull: HullRelaxation,
    root: QPResult,
    lb: np.ndarray,
    ub: np.ndarray,
    used: np.ndarray,
    deadline: float,
    window: int = 8,
) -> tuple[int, int, int]:
    """Optimisation-based bound tightening of ``reach`` by cell-facet cuts.

    For a step-mode pair (k, i) that the incumbent does not use and whose cell does not
    contain the root relaxation's state ``x_k``, the facet ``g' x <= h`` of mode i's cell
    most violated by that state gives the convex program: minimise ``g' x_k`` over the
    relaxation with the stage costs capped at ``reach.J_max``. Every trajectory with
    J <= J_max is feasible for it, so its certified lower bound ``v`` gives the valid cut
    ``g' x_k >= v`` (:meth:`ReachPolygons.add_cut`), applied to every mode's set at step k;
    when ``v > h`` no such trajectory is in mode i at step k (the pair is excluded). The
    cut is then propagated ``window`` steps ahead (the later sets shrink, often emptying
    further pairs). A mode whose attempt fails is tried again after a doubling stride.
    Returns (solves, cuts, pairs excluded).
    """
    s = system
    N, M = s.horizon, hull.n_modes
    x_root = root.x
    stride = np.ones(M, dtype=np.int64)
    next_try = np.ones(M, dtype=np.int64)
    solves = cuts = excluded = 0
    cap = reach.J_max
    for k in range(1, N):
        if time.process_time() > deadline:
            break
        open_modes = [i for i in range(M) if reach.active(k, i) and ub[k, i] > 0.0]
        if len(open_modes) <= 1:
            continue
        changed = False
        for i in open_modes:
            if used[k, i] or k < next_try[i] or not reach.active(k, i):
                continue
            md = hull.modes[i]
            viol = md.G @ x_root[k] - md.h
            j = int(np.argmax(viol))
            if viol[j] <= 0.0:
                continue
            g = md.G[j]
            res = hull.solve(lb, ub, state_objective=(k, g), cost_cap=cap)
            solves += 1
            if not res.ok:  # no cut (an infeasible verdict is not trusted either)
                continue
            reach.add_cut(k, g, res.lower)
            cuts += 1
            changed = True
            if res.lower > md.h[j]:
                stride[i] = 1
            else:
                next_try[i] = k + stride[i]
                stride[i] *= 2
        if changed:
            reach.propagate(k + 1, k + 1 + window)
            for kk in range(k, min(k + 1 + window, N)):
                for i in range(M):
                    if ub[kk, i] > 0.0 and not reach.active(kk, i):
                        ub[kk, i] = 0.0
                        excluded += 1
    return solves, cuts, excluded


def tightened_relaxation(
    system: SwitchedSystem,
    J_max: float,
    lb: np.ndarray,
    ub: np.ndarray,
    used: np.ndarray | None = None,
    sweeps: int = 2,
    deadline: float = np.inf,
    log: list[str] | None = None,
    on_root: Callable[[QPResult], None] | None = None,
) -> tuple[ReachPolygons | ReachTemplates, HullRelaxation | None, QPResult | None, np.ndarray]:
    """Bound tightening for the trajectories with J <= ``J_max`` (states of 2-D and up).

    Reachable sets (:func:`reachable_sets`), then
    ``sweeps`` rounds of cell-facet cuts (:func:`_sweep_cuts`), each followed by a full
    propagation and a rebuilt relaxation. Every cut and every excluded pair holds for each
    trajectory with J <= J_max, so a lower bound over the tightened relaxation, taken
    together with ``J_max`` (min of both), bounds every trajectory. ``used`` marks the
    incumbent's pairs (never tried); ``ub`` comes back with the inactive pairs set to 0;
    ``on_root`` sees every root solution (incumbent heuristics). Returns (polygons,
    relaxation, its root solution, ub), with the last relaxation whose root solved (a
    later one that fails numerically is dropped), or ``None, None`` if the first failed.
    """
    s = system
    t0 = time.process_time()
    N = s.horizon
    reach = reachable_sets(s, J_max)
    M = len(reach.modes)
    used = np.zeros((N, M), dtype=bool) if used is None else used
    log = [] if log is None else log
    fixed0 = lb[0] > 0.0
    if s.terminal_P is not None:
        P = np.asarray(s.terminal_P, float)
        if float(np.linalg.eigvalsh(0.5 * (P + P.T)).min()) < 0.0:
            # the cuts cap the stage costs at J_max, implied by J <= J_max only when the
            # terminal cost is nonnegative
            sweeps = 0
    best: tuple[HullRelaxation, QPResult, np.ndarray] | None = None
    for rnd in range(sweeps + 1):
        hull = HullRelaxation(s, reach)
        ub_r = np.where(hull.active, ub if best is None else best[2], 0.0)
        if fixed0.any():
            ub_r[0] = np.where(fixed0, 1.0, 0.0)
        root = hull.solve(lb, ub_r)
        if not root.ok or root.u is None:
            # keep the previous round's relaxation: its root bound ignores the later cuts
            # (a weaker, still valid bound), and the exclusions in ub stay valid
            log.append(
                f"tightened relaxation {rnd} failed numerically ({root.status}); "
                "the previous one is kept"
            )
            break
        best = (hull, root, ub_r)
        log.append(
            f"tightened root bound {root.lower:.10g} ({int(hull.active.sum())} of "
            f"{hull.active.size} step-mode pairs reachable, {time.process_time() - t0:.1f} s)"
        )
        if on_root is not None:
            on_root(root)
        if rnd == sweeps or time.process_time() > deadline:
            break
        solves, n_cuts, n_excl = _sweep_cuts(s, reach, hull, root, lb, ub_r, used, deadline)
        reach.propagate()
        log.append(f"cut sweep {rnd + 1}: {solves} solves, {n_cuts} cuts, {n_excl} pairs out")
    if best is None:
        return reach, None, None, ub
    return reach, *best

"""Global discrete-time optimum: branch and bound over mode sequences.

Every node of the tree fixes some entries of the mode indicators ``lambda_{k,i}`` (mode i
at step k: forced on, or excluded); its bound is the sharp convex-hull relaxation
(:class:`~switched_marl.optimal.qp.HullRelaxation`), a certified lower bound on J over
every mode sequence compatible with the fixings. Nodes are explored best-bound first and
branched on the most fractional step. Upper bounds come from rounding relaxations into
mode sequences, solving their QP (:class:`~switched_marl.optimal.qp.SequenceQP`), and a
local search that moves each switch one step at a time. The search ends when the best
bound is within ``rel_tol`` of the incumbent or when the node or time budget is spent.

States are searched in :func:`~switched_marl.optimal.qp.search_box`; the bound found there
holds for the env's (unrestricted) problem only together with
:func:`~switched_marl.optimal.qp.box_exit_cost`, the least cost of leaving the box. The
certified lower bound is ``min(bound in the box, exit cost)``, and the status is
``"optimal"`` only when that closes the gap (otherwise ``"upper_bound"``).

Closed cells give the infimum; :func:`interior_solution` re-solves the incumbent's mode
sequence with the cells shrunk by a margin so the stored controls, replayed through the
simulator, follow exactly that sequence under the region rule.
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass, field

import numpy as np

from switched_marl.optimal.qp import (
    HullRelaxation,
    QPResult,
    SequenceQP,
    box_exit_cost,
    modes_of,
)
from switched_marl.optimal.reach import reachable_polygons
from switched_marl.systems import SwitchedSystem

__all__ = ["DiscreteOptimum", "interior_solution", "runs", "solve_discrete"]


@dataclass
class DiscreteOptimum:
    """Result of :func:`solve_discrete` (closed-cell infimum and its certificate)."""

    env_id: str
    status: str  # "optimal" | "upper_bound"
    J_upper: float
    J_lower: float
    sequence: np.ndarray  # mode index per step 0..N-1
    u: np.ndarray
    x: np.ndarray
    nodes: int
    seconds: float
    rel_tol: float
    log: list[str] = field(default_factory=list)
    #: certified lower bound over trajectories inside the search box (conditional on it)
    J_lower_box: float = np.nan
    #: lower bound on J of every trajectory leaving the search box (:func:`box_exit_cost`)
    exit_cost: float = np.nan


def runs(labels: list[str]) -> list[list]:
    """Run-length encoding ``[[label, count], ...]`` of a label per step."""
    out: list[list] = []
    for lab in labels:
        if out and out[-1][0] == lab:
            out[-1][1] += 1
        else:
            out.append([lab, 1])
    return out


class _Incumbent:
    def __init__(self, system: SwitchedSystem) -> None:
        self.system = system
        self.qp = SequenceQP(system)
        self.modes = modes_of(system)
        self.best: QPResult | None = None
        self.seq: np.ndarray | None = None
        self.tried: dict[bytes, float] = {}

    @property
    def J(self) -> float:
        return np.inf if self.best is None else self.best.J

    def evaluate(self, seq: np.ndarray) -> float:
        key = seq.astype(np.int16).tobytes()
        if key in self.tried:
            return self.tried[key]
        res = self.qp.solve(seq)
        self.tried[key] = res.J if res.ok else np.inf
        if res.ok and res.J < self.J:
            self.best, self.seq = res, seq.copy()
        return self.tried[key]

    def sequence_of_states(self, x: np.ndarray) -> np.ndarray:
        """Mode of each state x_0..x_{N-1} by the region rule (first cell containing it)."""
        regions = self.system.region_of(x[:-1])
        seq = np.empty(len(regions), dtype=np.int64)
        for k, (q, xk) in enumerate(zip(regions, x[:-1], strict=True)):
            cands = [j for j, md in enumerate(self.modes) if md.region == q]
            viol = [float(np.max(self.modes[j].G @ xk - self.modes[j].h)) for j in cands]
            seq[k] = cands[int(np.argmin(viol))]
        return seq

    def from_controls(self, u: np.ndarray, rounds: int = 5) -> None:
        """Roll ``u`` out in the simulator and iterate sequence -> QP -> rollout."""
        for _ in range(rounds):
            roll = self.system.rollout(u)
            seq = self.sequence_of_states(roll["x"])
            key = seq.astype(np.int16).tobytes()
            if key in self.tried:
                break
            self.evaluate(seq)
            res = self.qp.solve(seq)
            if not res.ok or res.u is None:
                break
            u = res.u

    def local_search(self, deadline: float) -> None:
        """Move every switch of the incumbent by 8, 4, 2, 1 steps while J improves."""
        for step in (8, 4, 2, 1):
            improved = True
            while improved and self.seq is not None and time.perf_counter() < deadline:
                improved = False
                seq = self.seq
                switches = np.nonzero(seq[1:] != seq[:-1])[0] + 1
                for s_ in switches:
                    base = self.J
                    early, late = seq.copy(), seq.copy()
                    early[max(s_ - step, 1) : s_] = seq[s_]  # switch earlier
                    late[s_ : s_ + step] = seq[s_ - 1]  # switch later
                    for cand in (early, late):
                        if self.evaluate(cand) < base - 1e-12:
                            improved = True
                    if improved:
                        break


def solve_discrete(
    system: SwitchedSystem,
    rel_tol: float = 1e-6,
    time_limit: float = 60.0,
    node_limit: int = 20000,
    verbose: bool = False,
    tighten: bool = True,
) -> DiscreteOptimum:
    """Branch and bound for the global discrete-time optimum of ``system`` (closed cells).

    With ``tighten`` (2-D states), the tree runs on the relaxation tightened by
    :func:`~switched_marl.optimal.reach.reachable_polygons` for trajectories with J at most
    the first incumbent's.
    """
    t0 = time.perf_counter()
    deadline = t0 + time_limit
    s = system
    N = s.horizon
    hull = HullRelaxation(s)
    M = hull.n_modes
    inc = _Incumbent(s)
    log: list[str] = []
    lb = np.zeros((N, M))
    ub = np.ones((N, M))
    seq0 = inc.sequence_of_states(np.vstack([s.x0, s.x0]))[0]
    lb[0, seq0], ub[0, :], ub[0, seq0] = 1.0, 0.0, 1.0
    # step 0's mode is fixed by x0; modes whose cell misses step k's reachable box are out
    for k in range(1, N):
        lo, hi = hull.boxes[k]
        for i, md in enumerate(hull.modes):
            if np.any(np.minimum(md.G * lo, md.G * hi).sum(axis=1) > md.h + 1e-12):
                ub[k, i] = 0.0
    inc.evaluate(np.full(N, seq0))
    root = hull.solve(lb, ub)
    if not root.ok or root.u is None:
        raise RuntimeError(f"{s.id}: the root relaxation failed ({root.status})")
    inc.from_controls(root.u)
    inc.from_controls(np.zeros((N, s.control_dim)))
    if M <= 4:  # one switch from the start mode to each other mode, every 4 steps
        for j in range(M):
            for ks in range(4, N, 4):
                if j != seq0:
                    inc.evaluate(np.array([seq0] * ks + [j] * (N - ks)))
    inc.local_search(deadline)
    log.append(f"root bound {root.lower:.10g}, first incumbent {inc.J:.10g}")
    if s.state_dim == 2 and tighten:
        # bound tightening: per-step, per-mode reachable polygons of the trajectories with
        # J <= incumbent (the others cannot improve on it; the final lower bound is
        # min(tree bound, incumbent), so it stays valid for every trajectory)
        reach = reachable_polygons(s, J_max=inc.J * (1.0 + 1e-9))
        hull = HullRelaxation(s, reach)
        ub = np.where(hull.active, ub, 0.0)
        ub[0, :], ub[0, seq0] = 0.0, 1.0
        tight = hull.solve(lb, ub)
        if not tight.ok or tight.u is None:
            raise RuntimeError(f"{s.id}: the tightened root relaxation failed ({tight.status})")
        log.append(
            f"tightened root bound {tight.lower:.10g} ({int(hull.active.sum())} of "
            f"{hull.active.size} step-mode pairs reachable)"
        )
        root = tight
    heap: list = [(root.lower, 0, lb, ub, root)]
    counter, nodes = 1, 0
    global_lower = root.lower
    pruned_min = np.inf  # smallest bound of a node discarded by the bound test
    uncertified = 0
    failed_min = np.inf  # parent bound of children whose relaxation failed numerically

    def gap_closed(bound: float) -> bool:
        return bound >= inc.J - rel_tol * max(1.0, abs(inc.J))

    while heap:
        bound, _, lb, ub, res = heap[0]
        global_lower = bound
        if gap_closed(bound):
            pruned_min = min(pruned_min, bound)
            heap.clear()
            break
        if nodes >= node_limit or time.perf_counter() > deadline:
            break
        heapq.heappop(heap)
        nodes += 1
        lam = res.lam
        top = lam.max(axis=1)
        frac = top < 1.0 - 1e-6
        if not frac.any():
            inc.evaluate(lam.argmax(axis=1))
            continue
        if nodes % 25 == 1 and res.u is not None:
            inc.from_controls(res.u, rounds=2)
            inc.evaluate(lam.argmax(axis=1))
        k = int(np.argmin(np.where(frac, top, np.inf)))
        i = int(np.argmax(lam[k]))
        for fix in (True, False):
            l2, u2 = lb.copy(), ub.copy()
            if fix:
                u2[k, :] = 0.0
                l2[k, i] = u2[k, i] = 1.0
            else:
                u2[k, i] = 0.0
            if u2[k].sum() == 0.0:
                continue
            child = hull.solve(l2, u2)
            if not child.ok:
                if "Infeasible" not in child.status:
                    # a solver failure is never counted as pruned: the child's subtree
                    # keeps its parent's bound in the lower bound
                    uncertified += 1
                    failed_min = min(failed_min, bound)
                continue
            if gap_closed(child.lower):
                pruned_min = min(pruned_min, child.lower)
            else:
                counter += 1
                heapq.heappush(heap, (child.lower, counter, l2, u2, child))
        if verbose and nodes % 100 == 0:
            print(f"{s.id}: {nodes} nodes, bound {bound:.8g}, incumbent {inc.J:.8g}")
    inc.local_search(deadline + 5.0)
    open_min = heap[0][0] if heap else np.inf
    global_lower = min(inc.J, pruned_min, open_min, failed_min)
    if inc.best is None or inc.seq is None:
        raise RuntimeError(f"{s.id}: no feasible mode sequence found")
    # the box bound and the exit bound together bound the unrestricted problem
    box_lower = float(min(global_lower, inc.J))
    exit_cost = box_exit_cost(s)
    global_lower = min(box_lower, exit_cost)
    closed = gap_closed(global_lower)
    if uncertified:
        log.append(
            f"{uncertified} node relaxations failed numerically (their subtrees keep the "
            f"parent bound, min {failed_min:.10g})"
        )
    log.append(
        f"{nodes} nodes, lower {global_lower:.10g} (in box {box_lower:.10g}, "
        f"box exit {exit_cost:.6g}), upper {inc.J:.10g}"
    )
    return DiscreteOptimum(
        env_id=s.id,
        status="optimal" if closed else "upper_bound",
        J_upper=float(inc.J),
        J_lower=float(min(global_lower, inc.J)),
        sequence=inc.seq,
        u=inc.best.u,
        x=inc.best.x,
        nodes=nodes,
        seconds=time.perf_counter() - t0,
        rel_tol=rel_tol,
        log=log,
        J_lower_box=box_lower,
        exit_cost=float(exit_cost),
    )


def interior_solution(
    system: SwitchedSystem, sequence: np.ndarray, margins: tuple[float, ...] = (1e-7, 1e-6, 1e-5)
) -> tuple[dict, float]:
    """Controls for ``sequence`` whose rollout stays strictly inside the intended cells.

    Re-solves the sequence QP with cells shrunk by each margin in turn until the
    simulator's rollout (the env's exact semantics) visits exactly the intended regions.
    Returns the rollout dict and the margin used.
    """
    qp = SequenceQP(system)
    modes = modes_of(system)
    want = np.array([modes[i].region for i in sequence])
    for margin in margins:
        res = qp.solve(sequence, margin=margin)
        if not res.ok or res.u is None:
            continue
        roll = system.rollout(res.u)
        if np.array_equal(roll["region"], want):
            return roll, margin
    raise RuntimeError(
        f"{system.id}: no interior solution follows the optimal mode sequence "
        f"(margins tried: {margins})"
    )

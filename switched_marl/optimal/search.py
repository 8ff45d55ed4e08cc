"""Global discrete-time optimum: branch and bound over mode sequences.

Every node of the tree fixes some entries of the mode indicators ``lambda_{k,i}`` (mode i
at step k: forced on, or excluded); its bound is the sharp convex-hull relaxation
(:class:`~switched_marl.optimal.hull.HullRelaxation`), a certified lower bound on J over
every mode sequence compatible with the fixings. Nodes are explored best-bound first and
branched on the most fractional step (or, with ``branching="earliest"``, on the first
fractional one: the sequence is settled from the start, where a mode decides every later
state). Upper bounds come from rounding relaxations into
mode sequences, solving their QP (:class:`~switched_marl.optimal.qp.SequenceQP`), and a
local search that moves each switch and changes single steps near switches. The search
ends when the best bound is within ``rel_tol`` of the incumbent or when the node or time
budget is spent.

For states of two or more dimensions the tree runs on a tightened relaxation
(:func:`~switched_marl.optimal.tighten.tightened_relaxation`: reachable sets of the
trajectories with J <= the first incumbent, and cell-facet cuts). The trajectories it
removes all cost more than the incumbent, so the final lower bound ``min(tree bound,
incumbent)`` still holds for every trajectory in the box. There the tree is layered: the hull bounds the children, the transition relaxation
(:class:`~switched_marl.optimal.transition.TransitionRelaxation`: mode pairs of consecutive
steps, the same reachable sets) re-bounds each node that reaches the top of the heap.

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

import dataclasses
import heapq
import time
from dataclasses import dataclass, field

import numpy as np

from switched_marl.optimal.hull import HullRelaxation
from switched_marl.optimal.incumbent import Incumbents, improve, interior_solution, runs
from switched_marl.optimal.lqr import lqr_controls
from switched_marl.optimal.qp import QPResult, box_exit_cost
from switched_marl.optimal.reach import ReachPolygons
from switched_marl.optimal.template import ReachTemplates
from switched_marl.optimal.tighten import reachable_sets, tightened_relaxation
from switched_marl.optimal.transition import TransitionRelaxation
from switched_marl.systems import SwitchedSystem

__all__ = [
    "BRANCHING",
    "RELAXATIONS",
    "DiscreteOptimum",
    "interior_solution",
    "reachable_sets",
    "runs",
    "solve_discrete",
    "tightened_relaxation",
]  # interior_solution, runs: from optimal.incumbent; the tightening: from optimal.tighten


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
    #: where the best sequence came from (:attr:`Incumbents.source`)
    source: str = ""
    #: (polygons, excluded step-mode pairs, J_max) of the tightened relaxation, if any
    tightening: tuple | None = None
    #: lower bound on J of every trajectory leaving the search box (:func:`box_exit_cost`)
    exit_cost: float = np.nan
    #: the certified bounds before the tree: ``(name, value)`` (hull root, tightened root)
    roots: list = field(default_factory=list)
    #: the tree's ``(nodes, CPU s since the start, bound)`` at 1, 2, 4, ... nodes and the end
    history: list = field(default_factory=list)
    #: the incumbent's J before the tree (after the seeds and the tightening)
    first_J: float = np.nan


def solve_discrete(
    system: SwitchedSystem,
    rel_tol: float = 1e-6,
    time_limit: float = 60.0,
    node_limit: int = 20000,
    verbose: bool = False,
    tighten: bool = True,
    sweeps: int = 2,
    sweep_share: float = 0.6,
    seeds: list[tuple[np.ndarray, str]] | None = None,
    plain_share: float = 0.25,
    relaxation: str = "auto",
    hull_share: float = 0.5,
    branching: str = "fractional",
) -> DiscreteOptimum:
    """Branch and bound for the global discrete-time optimum of ``system`` (closed cells).

    ``time_limit`` is in CPU seconds of this process (``time.process_time``), so a loaded
    machine gives a solve the same work, only later.

    With ``tighten`` (states of 2-D and up), the tree runs on the relaxation tightened by
    :func:`tightened_relaxation` for trajectories with J at most the first incumbent's:
    reachable sets and ``sweeps`` rounds of cell-facet cuts, which stop at
    ``sweep_share`` of ``time_limit`` (the rest is left to the tree). ``seeds`` are
    ``(controls, provenance)`` pairs (e.g. learned runs' evaluations) that seed the
    incumbent (:class:`~switched_marl.optimal.incumbent.Incumbents`), beside the switching
    LQR's closed loop (:func:`~switched_marl.optimal.lqr.lqr_controls`).

    ``relaxation`` picks the node relaxation: ``"hull"`` (per-step convex hull),
    ``"transition"`` (mode pairs, :class:`~switched_marl.optimal.transition.
    TransitionRelaxation`, with the same reachable sets), ``"layered"`` (children bounded
    by the hull, each re-bounded by the transition relaxation when it reaches the top of
    the heap: only the nodes the cheap bound cannot prune pay for the tight one) or
    ``"auto"``: layered on states of 2-D and up, the hull tree on 1-D cards.
    ``hull_share`` is no longer read; it stays so that callers passing it keep working.

    ``branching`` picks a node's branching step: ``"fractional"`` (the step whose largest
    weight is least) or ``"earliest"`` (the first fractional step: the prefix of the mode
    sequence is settled first; better where the relaxation splits over a long tail, worse
    on EX1-v0 and MR-v0, see docs/optimum.md).

    In three or more dimensions the template tightening costs many linear programs and
    does not always pay: the tree first runs on the plain relaxation for ``plain_share`` of
    the budget, and only a card it leaves uncertified gets the tightened tree (seeded with
    its incumbent; both certified bounds are kept).
    """
    if relaxation not in RELAXATIONS:
        raise ValueError(f"relaxation {relaxation!r}: expected one of {', '.join(RELAXATIONS)}")
    if branching not in BRANCHING:
        raise ValueError(f"branching {branching!r}: expected one of {', '.join(BRANCHING)}")
    args = (rel_tol, node_limit, verbose, tighten, sweeps, sweep_share, relaxation)
    opts = _TreeOptions(*args, hull_share, branching)
    if not (tighten and system.state_dim >= 3 and plain_share > 0.0):
        return _solve_tree(system, time_limit, opts, seeds)
    plain = dataclasses.replace(opts, tighten=False, sweeps=0, sweep_share=0.0)
    first = _solve_tree(system, plain_share * time_limit, plain, seeds)
    first.log.insert(0, f"plain relaxation first ({plain_share:g} of the budget)")
    if first.status == "optimal":
        return first
    more = [*(seeds or []), (first.u, first.source or "plain tree")]
    rest = max(1.0, time_limit - first.seconds)
    opt = _solve_tree(system, rest, opts, more)
    opt.nodes += first.nodes
    opt.seconds += first.seconds
    opt.log = [*first.log, "then the tightened relaxation", *opt.log]
    if first.J_upper < opt.J_upper:  # the seed's rollout lost the plain tree's best sequence
        opt.J_upper, opt.sequence, opt.u, opt.x = first.J_upper, first.sequence, first.u, first.x
        opt.source = first.source
    # each stage's bound is certified for the whole problem: keep the larger
    opt.J_lower = float(min(max(opt.J_lower, first.J_lower), opt.J_upper))
    opt.J_lower_box = float(max(opt.J_lower_box, first.J_lower_box))
    if opt.J_lower >= opt.J_upper - rel_tol * max(1.0, abs(opt.J_upper)):
        opt.status = "optimal"
    return opt


RELAXATIONS = ("auto", "hull", "transition", "layered")  # solve_discrete's node relaxations
BRANCHING = ("earliest", "fractional")  # and its branching rules


@dataclass(frozen=True)
class _TreeOptions:
    """The settings of one branch and bound (see :func:`solve_discrete`)."""

    rel_tol: float
    node_limit: int
    verbose: bool
    tighten: bool
    sweeps: int
    sweep_share: float
    relaxation: str = "auto"
    hull_share: float = 0.5
    branching: str = "fractional"


def _branch_step(frac: np.ndarray, top: np.ndarray, rule: str) -> int:
    """The step a node branches on: the most fractional (``"fractional"``: least top
    weight) or the first fractional one (``"earliest"``)."""
    if rule == "earliest":
        return int(np.flatnonzero(frac)[0])
    return int(np.argmin(np.where(frac, top, np.inf)))


def _initial_bounds(s: SwitchedSystem, hull: HullRelaxation, seq0: int) -> tuple:
    """Node bounds of the root: step 0's mode fixed by x0, modes whose cell misses step
    k's reachable box out."""
    N, M = s.horizon, hull.n_modes
    lb, ub = np.zeros((N, M)), np.ones((N, M))
    lb[0, seq0], ub[0, :], ub[0, seq0] = 1.0, 0.0, 1.0
    for k in range(1, N):
        lo, hi = hull.boxes[k]
        for i, md in enumerate(hull.modes):
            if np.any(np.minimum(md.G * lo, md.G * hi).sum(axis=1) > md.h + 1e-12):
                ub[k, i] = 0.0
    return lb, ub


def _seed_incumbents(
    inc: Incumbents,
    root: QPResult,
    seq0: int,
    seeds: list[tuple[np.ndarray, str]] | None,
    time_limit: float,
    deadline: float,
) -> None:
    """The first incumbents: the root's rounding, the zero control, the switching LQR's
    closed loop, one-switch sweeps (few modes), the seeds; then local search."""
    s, N, M = inc.system, inc.system.horizon, len(inc.modes)
    inc.evaluate(np.full(N, seq0))
    if root.u is not None:
        inc.from_controls(root.u, source="root relaxation")
    inc.from_controls(np.zeros((N, s.control_dim)), source="zero control")
    inc.from_controls(lqr_controls(s), source="switching LQR rollout")
    if M <= 4:  # one switch from the start mode to each other mode, every 4 steps
        for j in range(M):
            for ks in range(4, N, 4):
                if j != seq0:
                    inc.evaluate(np.array([seq0] * ks + [j] * (N - ks)), "one-switch sweep")
    for u_seed, source in seeds or []:
        inc.from_controls(np.asarray(u_seed, float).reshape(N, s.control_dim), 5, source)
    inc.local_search(deadline)
    improve(inc, min(0.05 * time_limit, max(0.0, deadline - time.process_time())))


def _tighten(
    s: SwitchedSystem,
    inc: Incumbents,
    lb: np.ndarray,
    ub: np.ndarray,
    opts: _TreeOptions,
    deadline: float,
    log: list[str],
) -> tuple:
    """:func:`tightened_relaxation` at the incumbent's cost, its root solutions feeding the
    incumbent. Returns (reach, relaxation, root, ub, tightening) or Nones."""
    N, M = s.horizon, ub.shape[1]
    used = np.zeros((N, M), dtype=bool)
    if inc.seq is not None:
        used[np.arange(N), inc.seq] = True

    def on_root(res: QPResult) -> None:
        if res.u is not None:
            inc.from_controls(res.u, rounds=2)
        if res.lam is not None:
            inc.evaluate(res.lam.argmax(axis=1))

    cap = inc.J * (1.0 + 1e-9)
    reach, t_hull, t_root, t_ub = tightened_relaxation(
        s,
        cap,
        lb,
        ub.copy(),
        used=used,
        sweeps=opts.sweeps,
        deadline=deadline,
        log=log,
        on_root=on_root,
    )
    if t_hull is None or t_root is None:
        return reach, None, None, ub, None
    return reach, t_hull, t_root, t_ub, (reach, t_ub <= 0.0, cap)


def _transition_root(
    s: SwitchedSystem,
    reach: ReachPolygons | ReachTemplates | None,
    lb: np.ndarray,
    ub: np.ndarray,
    root: QPResult,
    opts: _TreeOptions,
    inc: Incumbents,
    log: list[str],
    deadline: float,
) -> tuple[TransitionRelaxation, QPResult] | None:
    """The transition relaxation (with the same reachable sets) and its root, when
    ``opts.relaxation`` asks for it and its root solves; else None."""
    if opts.relaxation == "hull" or (opts.relaxation == "auto" and s.state_dim < 2):
        return None  # (a layered tree whose transition root fails runs on the hull)
    t0 = time.process_time()
    try:
        tr = TransitionRelaxation(s, reach=reach, deadline=deadline)
    except TimeoutError:
        log.append(
            f"transition relaxation not built by the deadline ({time.process_time() - t0:.1f} s)"
        )
        return None
    t_root = tr.solve(lb, ub)
    log.append(
        f"transition root bound {t_root.lower:.10g} ({t_root.status}, {len(tr.edges)} "
        f"transitions, {time.process_time() - t0:.1f} s) against the hull's {root.lower:.10g}"
    )
    if not t_root.ok:
        return None
    if t_root.u is not None:
        inc.from_controls(t_root.u, rounds=2, source="transition root")
    if t_root.lam is not None:
        inc.evaluate(t_root.lam.argmax(axis=1), "transition root")
    return tr, t_root


@dataclass
class _Tree:
    """The state of one branch and bound's node loop."""

    #: open nodes ``(bound, counter, lb, ub, relaxation result, final)`` (``final``: the
    #: bound is the tree's last word; else the layered tree re-bounds the node first)
    heap: list
    nodes: int = 0
    counter: int = 1
    pruned_min: float = np.inf  # smallest bound of a node discarded by the bound test
    uncertified: int = 0
    failed_min: float = np.inf  # parent bound of children whose relaxation failed
    history: list = field(default_factory=list)  # (nodes, CPU time, bound) at 1, 2, 4, ...


def _branch(
    tree: _Tree,
    relax: HullRelaxation | TransitionRelaxation,
    inc: Incumbents,
    opts: _TreeOptions,
    deadline: float,
    name: str,
    upgrade: TransitionRelaxation | None = None,
) -> None:
    """Best-bound node loop: branch on a fractional step (``opts.branching``) until the
    gap closes or the node or time budget is spent (the open nodes stay in ``tree.heap``).

    Children are bounded by ``relax``; with ``upgrade`` (the layered tree), a child that
    reaches the top of the heap is first re-bounded by ``upgrade`` (tighter, dearer) and
    goes back into the heap, so only nodes that the cheap bound cannot prune pay for it."""
    heap = tree.heap
    while heap:
        bound, _, lb, ub, res, final = heap[0]
        if _closed(bound, inc, opts):
            tree.pruned_min = min(tree.pruned_min, bound)
            heap.clear()
            break
        if tree.nodes >= opts.node_limit or time.process_time() > deadline:
            break
        heapq.heappop(heap)
        tree.nodes += 1
        if tree.nodes & (tree.nodes - 1) == 0:
            low = min(bound, tree.pruned_min, tree.failed_min, inc.J)
            tree.history.append((tree.nodes, time.process_time(), low))
        if upgrade is not None and not final:
            _rebound(tree, upgrade, inc, opts, (bound, lb, ub, res))
            continue
        lam = res.lam
        top = lam.max(axis=1)
        frac = top < 1.0 - 1e-6
        if not frac.any():
            inc.evaluate(lam.argmax(axis=1))
            if res.status != "Solved":
                # an inexact solve (its bound from the dual, see HullRelaxation.solve) does
                # not show that the integral point is the node's optimum: the node keeps
                # its bound in the lower bound
                tree.uncertified += 1
                tree.failed_min = min(tree.failed_min, bound)
            continue
        if tree.nodes % 25 == 1 and res.u is not None:
            inc.from_controls(res.u, rounds=2)
            inc.evaluate(lam.argmax(axis=1))
        k = _branch_step(frac, top, opts.branching)
        _children(tree, relax, inc, opts, (bound, lb, ub), k, int(np.argmax(lam[k])), upgrade)
        if opts.verbose and tree.nodes % 100 == 0:
            print(f"{name}: {tree.nodes} nodes, bound {bound:.8g}, incumbent {inc.J:.8g}")


def _children(
    tree: _Tree,
    relax: HullRelaxation | TransitionRelaxation,
    inc: Incumbents,
    opts: _TreeOptions,
    node: tuple,
    k: int,
    i: int,
    upgrade: TransitionRelaxation | None,
) -> None:
    """The two children of ``node = (bound, lb, ub)``: mode i forced at step k, and mode i
    excluded there. A child's bound is at least its parent's (its set is a subset)."""
    bound, lb, ub = node
    for fix in (True, False):
        l2, u2 = lb.copy(), ub.copy()
        if fix:
            u2[k, :] = 0.0
            l2[k, i] = u2[k, i] = 1.0
        else:
            u2[k, i] = 0.0
        if u2[k].sum() == 0.0:
            continue
        child = relax.solve(l2, u2)
        if not child.ok:
            if "Infeasible" not in child.status:
                # a solver failure is never counted as pruned: the child's subtree keeps
                # its parent's bound in the lower bound
                tree.uncertified += 1
                tree.failed_min = min(tree.failed_min, bound)
            continue
        value = max(bound, child.lower)
        if _closed(value, inc, opts):
            tree.pruned_min = min(tree.pruned_min, value)
        else:
            tree.counter += 1
            heapq.heappush(tree.heap, (value, tree.counter, l2, u2, child, upgrade is None))


def _rebound(
    tree: _Tree, upgrade: TransitionRelaxation, inc: Incumbents, opts: _TreeOptions, node: tuple
) -> None:
    """Re-bound ``node = (bound, lb, ub, res)`` by the tighter relaxation and put it back
    (pruned when that closes the gap, dropped when it shows the node empty; a failed solve
    keeps the cheap bound and result)."""
    bound, lb, ub, res = node
    better = upgrade.solve(lb, ub)
    if not better.ok and "Infeasible" in better.status:
        return
    if better.ok:
        bound, res = max(bound, better.lower), better
    if _closed(bound, inc, opts):
        tree.pruned_min = min(tree.pruned_min, bound)
        return
    tree.counter += 1
    heapq.heappush(tree.heap, (bound, tree.counter, lb, ub, res, True))


def _closed(bound: float, inc: Incumbents, opts: _TreeOptions) -> bool:
    """Whether ``bound`` certifies the incumbent to ``opts.rel_tol``."""
    return bound >= inc.J - opts.rel_tol * max(1.0, abs(inc.J))


def _tree_lower(tree: _Tree, inc: Incumbents) -> float:
    """The certified bound of a (finished or stopped) tree: its open, pruned and failed
    nodes' least bound, or the incumbent."""
    open_min = tree.heap[0][0] if tree.heap else np.inf
    return float(min(inc.J, tree.pruned_min, open_min, tree.failed_min))


def _solve_tree(
    system: SwitchedSystem,
    time_limit: float,
    opts: _TreeOptions,
    seeds: list[tuple[np.ndarray, str]] | None,
) -> DiscreteOptimum:
    """One branch and bound (see :func:`solve_discrete`), tightened or not."""
    t0 = time.process_time()
    deadline = t0 + time_limit
    s = system
    hull = HullRelaxation(s)
    inc = Incumbents(s)
    log: list[str] = []
    seq0 = int(inc.sequence_of_states(np.vstack([s.x0, s.x0]))[0])
    lb, ub = _initial_bounds(s, hull, seq0)
    root = hull.solve(lb, ub)
    if not root.ok or root.u is None:
        raise RuntimeError(f"{s.id}: the root relaxation failed ({root.status})")
    _seed_incumbents(inc, root, seq0, seeds, time_limit, deadline)
    log.append(f"root bound {root.lower:.10g}, first incumbent {inc.J:.10g}")
    roots = [("hull root", float(root.lower))]
    tightening, reach = None, None
    relax: HullRelaxation | TransitionRelaxation = hull
    if s.state_dim >= 2 and opts.tighten:
        # bound tightening: per-step, per-mode reachable sets of the trajectories with
        # J <= incumbent (the others cannot improve on it; the final lower bound is
        # min(tree bound, incumbent), so it stays valid for every trajectory)
        sweep_end = min(deadline, t0 + opts.sweep_share * time_limit)
        reach, t_hull, t_root, t_ub, t_info = _tighten(s, inc, lb, ub, opts, sweep_end, log)
        if t_hull is not None and t_root is not None:
            relax, root, ub, tightening = t_hull, t_root, t_ub, t_info
            roots.append(("tightened hull root", float(root.lower)))
        else:
            reach = None
    first_J = float(inc.J)
    trees = _run_trees(s, relax, reach, lb, ub, root, inc, opts, log, deadline)
    # the final polish gets a share of the budget (past the deadline, as solves in flight)
    improve(inc, max(1.0, 0.05 * time_limit))
    opt = _finish(s, inc, trees, opts, log, t0, tightening)
    opt.roots, opt.first_J = roots, first_J
    return opt


def _run_trees(
    s: SwitchedSystem,
    relax: HullRelaxation,
    reach: ReachPolygons | ReachTemplates | None,
    lb: np.ndarray,
    ub: np.ndarray,
    root: QPResult,
    inc: Incumbents,
    opts: _TreeOptions,
    log: list[str],
    deadline: float,
) -> list[_Tree]:
    """The trees ``opts.relaxation`` asks for, from the (tightened) hull ``relax`` and its
    ``root``: hull, transition, both in turn (auto) or one layered tree."""
    trees: list[_Tree] = []
    layered = opts.relaxation == "layered" or (opts.relaxation == "auto" and s.state_dim >= 2)
    if layered and not _closed(root.lower, inc, opts):  # (else the hull root certifies)
        picked = _transition_root(s, reach, lb, ub, root, opts, inc, log, deadline)
        if picked is not None:
            tree = _Tree(heap=[_root_node(root, picked[1], lb, ub)])
            _branch(tree, relax, inc, opts, deadline, s.id, upgrade=picked[0])
            log.append(f"layered tree: {tree.nodes} nodes, bound {_tree_lower(tree, inc):.10g}")
            return [tree]
    elif opts.relaxation != "transition" or s.state_dim < 2:  # hull (1-D: the only one)
        tree = _Tree(heap=[(root.lower, 0, lb, ub, root, True)])
        _branch(tree, relax, inc, opts, deadline, s.id)
        trees.append(tree)
        log.append(f"hull tree: {tree.nodes} nodes, bound {_tree_lower(tree, inc):.10g}")
    if opts.relaxation == "transition" and (
        not trees
        or not (_closed(_tree_lower(trees[0], inc), inc, opts) or time.process_time() > deadline)
    ):
        picked = _transition_root(s, reach, lb, ub, root, opts, inc, log, deadline)
        if picked is not None:
            tree = _Tree(heap=[_root_node(root, picked[1], lb, ub)])
            _branch(tree, picked[0], inc, opts, deadline, s.id)
            trees.append(tree)
            log.append(f"transition tree: {tree.nodes} nodes, bound {_tree_lower(tree, inc):.10g}")
    if not trees:  # the transition relaxation failed at its root: the hull tree after all
        tree = _Tree(heap=[(root.lower, 0, lb, ub, root, True)])
        _branch(tree, relax, inc, opts, deadline, s.id)
        trees.append(tree)
    return trees


def _root_node(hull_root: QPResult, t_root: QPResult, lb: np.ndarray, ub: np.ndarray) -> tuple:
    """The root node: the larger certified root bound (a transition solve stopped at the
    deadline can bound far below the hull), branched on its solution."""
    best = t_root if t_root.lower >= hull_root.lower else hull_root
    return (best.lower, 0, lb, ub, best, True)


def _finish(
    s: SwitchedSystem,
    inc: Incumbents,
    trees: list[_Tree],
    opts: _TreeOptions,
    log: list[str],
    t0: float,
    tightening: tuple | None,
) -> DiscreteOptimum:
    """The certified bounds of a finished tree (box and box exit) and its result."""
    # every tree's bound holds for the same trajectories: the larger is kept
    global_lower = max(_tree_lower(tree, inc) for tree in trees)
    last = max(trees, key=lambda tree: tree.nodes)
    now = time.process_time()
    history = [(n, t - t0, b) for n, t, b in last.history]
    history.append((last.nodes, now - t0, _tree_lower(last, inc)))
    nodes = sum(tree.nodes for tree in trees)
    uncertified = sum(tree.uncertified for tree in trees)
    failed_min = min(tree.failed_min for tree in trees)
    if inc.best is None or inc.seq is None:
        raise RuntimeError(f"{s.id}: no feasible mode sequence found")
    # the box bound and the exit bound together bound the unrestricted problem
    box_lower = float(min(global_lower, inc.J))
    exit_cost = box_exit_cost(s)
    global_lower = min(box_lower, exit_cost)
    closed = _closed(global_lower, inc, opts)
    if uncertified:
        log.append(
            f"{uncertified} node relaxations failed numerically (their subtrees keep "
            f"the parent bound, min {failed_min:.10g})"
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
        seconds=time.process_time() - t0,
        rel_tol=opts.rel_tol,
        log=log,
        J_lower_box=box_lower,
        exit_cost=float(exit_cost),
        source=inc.source,
        tightening=tightening,
        history=history,
    )

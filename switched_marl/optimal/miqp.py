"""The switched problem as one mixed-integer QP, solved by SCIP (``pyscipopt``).

The convex-hull (disjunctive, MLD) formulation of the piecewise-affine system: per step k
and mode i (one convex cell of one region) a binary ``delta_{k,i}`` and copies
``x^i_k``, ``u^i_k`` with ``sum_i delta_{k,i} = 1``, ``x_k = sum_i x^i_k``,
``u_k = sum_i u^i_k``, ``G_i x^i_k <= delta_{k,i} h_i``, the bounds of the search box and
the controls scaled by ``delta_{k,i}``, and the Euler step
``x_{k+1} = sum_i [(I + dt A_i) x^i_k + dt B_i u^i_k + dt c_i delta_{k,i}]``. With the
binaries integral this is exactly the card's discrete-time problem over closed cells (the
same model as :class:`~switched_marl.optimal.hull.HullRelaxation`, whose relaxation is the
perspective one). The stage cost is ``dt/2 (x_k' Q x_k + u_k' R u_k)`` on the sums when every
mode has the same weights, else ``dt/2 sum_i (x^i' Q_i x^i + u^i' R_i u^i)`` on the copies
(equal for integral binaries, since inactive copies are 0); epigraph variables carry it.
(Per-copy costs with shared weights, which SCIP's perspective handler could strengthen,
were measured slower on 30-step MR, NEW, YOYO and COULOMB instances.)

SCIP's branch and cut (its own relaxations, cuts, heuristics and presolve) is independent
of the custom search in :mod:`~switched_marl.optimal.search`; only the fixed-sequence QP
that polishes SCIP's best sequence is shared. Optional tightening (``reach``, ``exclude``)
restricts the model to the trajectories with J at most ``J_max``, so the certified lower
bound is then ``min(SCIP's dual bound, J_max)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from switched_marl.optimal.model import box_exit_cost, modes_of, reachable_boxes
from switched_marl.optimal.qp import SequenceQP
from switched_marl.optimal.reach import ReachPolygons
from switched_marl.optimal.template import ReachTemplates
from switched_marl.systems import SwitchedSystem

__all__ = ["MIQPResult", "scip_version", "solve_miqp"]

#: SCIP parameters for every solve (tolerances tighter than SCIP's defaults)
SCIP_PARAMS: dict[str, float] = {}


def scip_version() -> str:
    """The solver, e.g. ``"SCIP 10.0 (pyscipopt 6.3.0)"``."""
    import pyscipopt

    return f"SCIP {pyscipopt.Model().version()} (pyscipopt {pyscipopt.__version__})"


def _require_scip() -> None:
    try:
        import pyscipopt  # noqa: F401
    except ImportError:
        raise ImportError("the MIQP reference solver needs SCIP: pip install pyscipopt") from None


@dataclass
class MIQPResult:
    """Result of :func:`solve_miqp` (closed-cell optimum and its certificate)."""

    status: str  # "optimal" | "upper_bound"
    J_upper: float  # the best sequence's fixed-sequence QP optimum (inf if none)
    J_lower: float  # certified lower bound (box restriction included)
    sequence: np.ndarray | None
    u: np.ndarray | None
    x: np.ndarray | None
    nodes: int
    seconds: float
    scip_status: str
    dual_bound: float
    exit_cost: float


def _weights(system: SwitchedSystem) -> tuple[list[np.ndarray], bool]:
    """Per-mode stage weight ``blockdiag(Q, R)`` and whether all modes share it."""
    n, m = system.state_dim, system.control_dim
    out = []
    for md in modes_of(system):
        reg = system.regions[md.region]
        W = np.zeros((n + m, n + m))
        W[:n, :n], W[n:, n:] = reg.Q, reg.R
        out.append(0.5 * (W + W.T))
    return out, all(np.array_equal(w, out[0]) for w in out)


def _quad(W: np.ndarray, z: list) -> object:
    """The expression ``z' W z`` (sparse in W)."""
    expr = 0.0
    for a in range(len(z)):
        for b in range(len(z)):
            if W[a, b] != 0.0:
                expr = expr + float(W[a, b]) * z[a] * z[b]
    return expr


def _active_pairs(
    s: SwitchedSystem,
    modes: list,
    reach: ReachPolygons | ReachTemplates | None,
    exclude: np.ndarray | None,
) -> tuple[np.ndarray, int]:
    """The step-mode pairs the model keeps (cell meets the reachable box, kept by
    ``reach`` and not in ``exclude``) and step 0's mode (x0's)."""
    N, M = s.horizon, len(modes)
    boxes = reachable_boxes(s)
    active = np.ones((N, M), dtype=bool)
    if exclude is not None:
        active &= ~np.asarray(exclude, dtype=bool)
    for k in range(N):
        lo, hi = boxes[k]
        for i, md in enumerate(modes):
            if np.any(np.minimum(md.G * lo, md.G * hi).sum(axis=1) > md.h + 1e-12) or (
                reach is not None and not reach.active(k, i)
            ):
                active[k, i] = False
    x0 = np.asarray(s.x0, float)
    q0 = int(s.region_of(x0[None])[0])
    cands = [j for j, md in enumerate(modes) if md.region == q0]
    i0 = cands[int(np.argmin([float(np.max(modes[j].G @ x0 - modes[j].h)) for j in cands]))]
    active[0] = False
    active[0, i0] = True
    return active, i0


def _new_model(s: SwitchedSystem, time_limit: float, rel_tol: float, verbose: bool) -> Any:
    """An empty SCIP model with the suite's parameters."""
    from pyscipopt import Model

    model = Model(f"{s.id}-miqp")
    if not verbose:
        model.hideOutput()
    model.setParam("timing/clocktype", 1)  # CPU seconds, as every budget of the suite
    model.setParam("limits/time", max(1.0, float(time_limit)))
    model.setParam("limits/gap", 0.5 * rel_tol)
    model.setParam("limits/absgap", 0.0)
    model.setParam("parallel/maxnthreads", 1)
    for key, val in SCIP_PARAMS.items():
        model.setParam(key, val)
    return model


def _mode_copy(
    model: Any,
    s: SwitchedSystem,
    k: int,
    md: Any,
    d: Any,
    box: tuple[np.ndarray, np.ndarray],
    reach_rows: tuple[np.ndarray, np.ndarray] | None,
) -> tuple[list, list, list]:
    """Mode ``md``'s copy at step k with indicator ``d``: its state (x0 at step 0) and
    control in ``d`` times their boxes, its cell (and reach rows), and its image."""
    from pyscipopt import quicksum

    n, m, dt = s.state_dim, s.control_dim, s.dt
    reg = s.regions[md.region]
    if k == 0:
        xi = [float(v) for v in s.x0]
    else:
        mlo, mhi = box
        xi = [model.addVar(lb=min(0.0, mlo[e]), ub=max(0.0, mhi[e])) for e in range(n)]
        for e in range(n):
            model.addCons(xi[e] <= float(mhi[e]) * d)
            model.addCons(xi[e] >= float(mlo[e]) * d)
        for gr, hr in zip(md.G, md.h, strict=True):
            model.addCons(quicksum(float(gr[e]) * xi[e] for e in range(n)) <= float(hr) * d)
        if reach_rows is not None:
            for dv, sv in zip(*reach_rows, strict=True):
                model.addCons(quicksum(float(dv[e]) * xi[e] for e in range(n)) <= sv * d)
    ui = [
        model.addVar(lb=min(0.0, float(s.u_low[e])), ub=max(0.0, float(s.u_high[e])))
        for e in range(m)
    ]
    for e in range(m):
        model.addCons(ui[e] <= float(s.u_high[e]) * d)
        model.addCons(ui[e] >= float(s.u_low[e]) * d)
    F = np.eye(n) + dt * np.asarray(reg.A, float)
    Bd = dt * np.asarray(reg.B, float)
    c = dt * np.asarray(reg.c, float)
    image = [
        quicksum(float(F[r, e]) * xi[e] for e in range(n) if F[r, e] != 0.0)
        + quicksum(float(Bd[r, e]) * ui[e] for e in range(m) if Bd[r, e] != 0.0)
        + float(c[r]) * d
        for r in range(n)
    ]
    return xi, ui, image


def _build_model(
    model: Any,
    s: SwitchedSystem,
    modes: list,
    active: np.ndarray,
    reach: ReachPolygons | ReachTemplates | None,
    directions: int,
) -> tuple[dict, list, list]:
    """The convex-hull MIQP (see the module docstring); returns (indicators by step and
    mode, states x_1..x_N, controls)."""
    from pyscipopt import quicksum

    M, n, m, N, dt = len(modes), s.state_dim, s.control_dim, s.horizon, s.dt
    boxes = reachable_boxes(s)
    W, shared = _weights(s)
    inf = model.infinity()
    X = [[model.addVar(lb=None, ub=None) for _ in range(n)] for _ in range(N)]  # x_1..x_N
    U = [[model.addVar(lb=None, ub=None) for _ in range(m)] for _ in range(N)]
    cost_terms = []
    delta: dict[tuple[int, int], object] = {}
    for k in range(N):
        lo, hi = boxes[k]
        act = [i for i in range(M) if active[k, i]]
        xs, us, nxt = [], [], [[] for _ in range(n)]
        for i in act:
            d = delta[k, i] = model.addVar(vtype="B") if k > 0 else 1.0
            mlo, mhi, rows = lo, hi, None
            if reach is not None and k > 0:
                plo, phi, scale = reach.mode_bounds(k, i)
                pad = 1e-6 * (1.0 + scale)
                mlo, mhi = np.maximum(lo, plo - pad), np.minimum(hi, phi + pad)
                dirs, svals = reach.support_rows(k, i, directions)
                rows = (dirs, svals + 1e-6)
            xi, ui, image = _mode_copy(model, s, k, modes[i], d, (mlo, mhi), rows)
            for r in range(n):
                nxt[r].append(image[r])
            xs.append(xi)
            us.append(ui)
            if not shared:
                t = model.addVar(lb=0.0, ub=inf)
                model.addCons(t >= 0.5 * _quad(W[i], xi + ui))
                cost_terms.append(t)
        if k > 0:
            model.addCons(quicksum(delta[k, i] for i in act) == 1)
            for e in range(n):
                model.addCons(X[k - 1][e] == quicksum(xi[e] for xi in xs))
        for e in range(m):
            model.addCons(U[k][e] == quicksum(ui[e] for ui in us))
        for r in range(n):
            model.addCons(X[k][r] == quicksum(nxt[r]))
        if shared:
            t = model.addVar(lb=0.0, ub=inf)
            z = ([float(v) for v in s.x0] if k == 0 else X[k - 1]) + U[k]
            model.addCons(t >= 0.5 * _quad(W[0], z))
            cost_terms.append(t)
    obj = dt * quicksum(cost_terms)
    if s.terminal_P is not None:
        t = model.addVar(lb=None, ub=inf)
        model.addCons(t >= 0.5 * _quad(np.asarray(s.terminal_P, float), X[N - 1]))
        obj = obj + t
    tvar = model.addVar(lb=None, ub=inf)
    model.addCons(tvar >= obj)
    model.setObjective(tvar, "minimize")
    return delta, X, U


def _add_start(model: Any, delta: dict, X: list, U: list, seq: np.ndarray, best: Any) -> None:
    """Hand SCIP the QP solution ``best`` of mode sequence ``seq`` as a (partial) start."""
    N, n, m = len(X), len(X[0]), len(U[0])
    sol = model.createSol()
    for (k, i), d in delta.items():
        if k > 0:
            model.setSolVal(sol, d, float(seq[k] == i))
    for k in range(N):
        for e in range(n):
            model.setSolVal(sol, X[k][e], float(best.x[k + 1, e]))
        for e in range(m):
            model.setSolVal(sol, U[k][e], float(best.u[k, e]))
    model.addSol(sol, free=True)  # partial: SCIP completes the copies or drops it


def solve_miqp(
    system: SwitchedSystem,
    time_limit: float = 60.0,
    rel_tol: float = 1e-6,
    reach: ReachPolygons | ReachTemplates | None = None,
    exclude: np.ndarray | None = None,
    J_max: float = np.inf,
    start: np.ndarray | None = None,
    directions: int = 16,
    verbose: bool = False,
) -> MIQPResult:
    """Solve the MIQP of ``system`` with SCIP within ``time_limit`` seconds.

    ``reach`` (polygons for the trajectories with J <= ``J_max``) and ``exclude`` (a
    boolean ``(N, modes)`` array of step-mode pairs no such trajectory uses) tighten the
    model; ``start`` (a mode sequence) is polished by the QP and handed to SCIP as its
    first solution. The lower bound is certified up to SCIP's tolerances (1e-8).
    """
    _require_scip()
    t0 = time.process_time()
    s = system
    modes = modes_of(s)
    N = s.horizon
    active, i0 = _active_pairs(s, modes, reach, exclude)
    exit_cost = box_exit_cost(s)
    if not active.any(axis=1).all():
        return MIQPResult(
            "upper_bound", np.inf, min(J_max, exit_cost), None, None, None, 0,
            time.process_time() - t0, "infeasible (no active mode at some step)", np.inf,
            exit_cost,
        )  # fmt: skip
    model = _new_model(s, time_limit, rel_tol, verbose)
    delta, X, U = _build_model(model, s, modes, active, reach, directions)
    qp = SequenceQP(s)
    best_seq, best = None, None

    def consider(seq: np.ndarray) -> None:
        nonlocal best_seq, best
        res = qp.solve(seq)
        if res.ok and (best is None or res.J < best.J):
            best_seq, best = seq.copy(), res

    if start is not None:
        consider(np.asarray(start, dtype=np.int64))
    if best is not None and best_seq is not None:
        _add_start(model, delta, X, U, best_seq, best)
    model.setParam("limits/time", max(1.0, float(time_limit) - (time.process_time() - t0)))
    model.optimize()
    scip_status = str(model.getStatus())
    dual = float(model.getDualbound())
    if model.getNSols() > 0:
        sol = model.getBestSol()
        seq = np.full(N, i0, dtype=np.int64)
        for (k, i), d in delta.items():
            if k > 0 and model.getSolVal(sol, d) > 0.5:
                seq[k] = i
        consider(seq)
    J_upper = np.inf if best is None else float(best.J)
    slack = 1e-8 * (1.0 + abs(dual)) if np.isfinite(dual) else 0.0
    lower = float(min(dual - slack, J_upper, J_max, exit_cost))
    closed = lower >= J_upper - rel_tol * max(1.0, abs(J_upper))
    return MIQPResult(
        status="optimal" if closed and np.isfinite(J_upper) else "upper_bound",
        J_upper=J_upper,
        J_lower=lower,
        sequence=best_seq,
        u=None if best is None else best.u,
        x=None if best is None else best.x,
        nodes=int(model.getNNodes()),
        seconds=time.process_time() - t0,
        scip_status=scip_status,
        dual_bound=dual,
        exit_cost=float(exit_cost),
    )

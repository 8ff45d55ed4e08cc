"""The convex-hull (disjunctive) relaxation of the mixed-integer switched problem.

Every step carries one copy ``(x^i, u^i, lambda_i)`` per mode; with ``lambda`` integral it
is exactly the switched problem a card poses, with ``lambda in [0, 1]`` its convex
relaxation, a certified lower bound on J. Branch and bound
(:mod:`~switched_marl.optimal.search`) fixes ``lambda`` entries through their bounds. The
fixed-sequence QP and the solver settings shared with it: :mod:`~switched_marl.optimal.qp`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

from switched_marl.optimal.dual_bound import lagrangian_lower_bound
from switched_marl.optimal.model import modes_of, reachable_boxes
from switched_marl.optimal.qp import QPResult, _gap_slack, _settings
from switched_marl.optimal.reach import ReachPolygons
from switched_marl.optimal.template import ReachTemplates
from switched_marl.systems import SwitchedSystem

__all__ = ["HullRelaxation"]


class HullRelaxation:
    """Sharp (perspective) convex-hull relaxation of the mixed-integer problem.

    Per step k = 0..N-1 and mode i: ``x^i_k`` (n), ``u^i_k`` (m), ``lambda_{k,i}`` and a
    cost epigraph ``t_{k,i}``; ``x_k = sum_i x^i_k`` (``x_0`` fixed) and
    ``x_{k+1} = sum_i [x^i_k + dt (A_i x^i_k + B_i u^i_k + c_i lambda_{k,i})]``, with
    ``G_i x^i_k <= lambda_{k,i} h_i``, ``lo_k lambda <= x^i <= hi_k lambda`` (reachable
    boxes) and ``u_low lambda <= u^i <= u_high lambda``. The stage cost is the
    perspective ``t_{k,i} >= (x^i' Q_i x^i + u^i' R_i u^i) / (2 lambda_{k,i})`` (a rotated
    second-order cone), so the relaxation is the convex hull of each step's disjunction.
    With ``lambda`` integral it is exactly the switched problem (over closed cells); with
    ``lambda in [0, 1]`` its optimum is a certified lower bound. Branch and bound fixes
    ``lambda`` entries through their bounds. Solved by Clarabel directly (conic program).

    Only the *active* step-mode pairs get a copy (:attr:`active`; the others have
    ``lambda = 0`` in every trajectory the caller still considers), which keeps the
    program small once bound tightening has excluded most pairs.
    """

    def __init__(
        self,
        system: SwitchedSystem,
        reach: ReachPolygons | ReachTemplates | None = None,
        directions: int = 16,
        reach_pad: float = 1e-6,
    ) -> None:
        """Build the relaxation.

        ``reach`` (a :class:`~switched_marl.optimal.reach.ReachPolygons`, or in any
        dimension a :class:`~switched_marl.optimal.template.ReachTemplates`) adds, per step
        and mode, the reachable set's support rows ``d' x^i_k <= s_{k,i}(d) lambda_{k,i}``
        (polygons: in ``directions`` template directions) and takes the copies' boxes from
        the sets; pairs whose polygon is empty, or whose cell misses the step's reachable
        box, are inactive. Inactive pairs get no variables: their ``lambda`` is 0 (a node
        asking for ``lambda = 1`` there is infeasible).
        """
        s = self.system = system
        self.modes = modes_of(system)
        M = self.n_modes = len(self.modes)
        n, m, N, dt = s.state_dim, s.control_dim, s.horizon, s.dt
        self.boxes = reachable_boxes(system)
        self.active = np.ones((N, M), dtype=bool)
        if reach is not None:
            for k in range(N):
                for i in range(M):
                    self.active[k, i] = reach.active(k, i)
        for k in range(N):  # modes whose cell misses step k's reachable box
            lo, hi = self.boxes[k]
            for i, md in enumerate(self.modes):
                if np.any(np.minimum(md.G * lo, md.G * hi).sum(axis=1) > md.h + 1e-12):
                    self.active[k, i] = False
        w = n + m + 2  # x^i, u^i, lambda, t
        pairs = [(k, i) for k in range(N) for i in range(M) if self.active[k, i]]
        self._pair = np.full((N, M), -1, dtype=np.int64)
        for p, (k, i) in enumerate(pairs):
            self._pair[k, i] = p
        nl = len(pairs) * w
        self.nv = nl + N * n
        self.x0 = np.asarray(s.x0, float)
        #: steps without any active mode: the relaxation is infeasible
        self.empty = not bool(self.active.any(axis=1).all())

        def xm(k: int, i: int) -> int:
            return int(self._pair[k, i]) * w

        def lam(k: int, i: int) -> int:
            return int(self._pair[k, i]) * w + n + m

        def xk(k: int) -> int:  # k = 1..N
            return nl + (k - 1) * n

        self._lam_cols = np.array([lam(k, i) for k, i in pairs], dtype=np.int64)
        self._pairs = np.array(pairs, dtype=np.int64).reshape(-1, 2)
        self._xk = np.array([xk(k) for k in range(1, N + 1)])
        self._u_cols = np.array([xm(k, i) + n for k, i in pairs], dtype=np.int64)
        self._t_cols = np.array([xm(k, i) + n + m + 1 for k, i in pairs], dtype=np.int64)
        factors = []
        for md in self.modes:
            reg = s.regions[md.region]
            W = np.zeros((n + m, n + m))
            W[:n, :n], W[n:, n:] = reg.Q, reg.R
            ev, V = np.linalg.eigh(0.5 * (W + W.T))
            factors.append(np.sqrt(np.clip(ev, 0.0, None))[:, None] * V.T)  # L'L = W
        q = np.zeros(self.nv)
        # implied bounds of every variable over the feasible set, for the safe dual bound
        # of an inexact solve (:meth:`_safe_lower`); lambda's come from the node's bounds
        col_lo, col_hi = np.zeros(self.nv), np.zeros(self.nv)
        for k in range(1, N):
            col_lo[xk(k) : xk(k) + n], col_hi[xk(k) : xk(k) + n] = self.boxes[k]
        xN_lo, xN_hi = np.full(n, np.inf), np.full(n, -np.inf)
        eq, ineq, soc = _Triplets(), _Triplets(), _Triplets()
        b_eq: list[float] = []
        h_in: list[float] = []
        for k in range(N):
            lo, hi = self.boxes[k]
            act = [i for i in range(M) if self.active[k, i]]
            for d in range(n):
                r = eq.new_row()
                for i in act:
                    eq.add(r, xm(k, i) + d, 1.0)
                if k == 0:
                    b_eq.append(self.x0[d])
                else:
                    eq.add(r, xk(k) + d, -1.0)
                    b_eq.append(0.0)
            r = eq.new_row()
            for i in act:
                eq.add(r, lam(k, i), 1.0)
            b_eq.append(1.0)
            for d in range(n):
                r = eq.new_row()
                eq.add(r, xk(k + 1) + d, 1.0)
                for i in act:
                    reg = s.regions[self.modes[i].region]
                    a_row = np.eye(n)[d] + dt * reg.A[d]
                    for e in range(n):
                        eq.add(r, xm(k, i) + e, -a_row[e])
                    for e in range(m):
                        eq.add(r, xm(k, i) + n + e, -dt * reg.B[d, e])
                    eq.add(r, lam(k, i), -dt * reg.c[d])
                b_eq.append(0.0)
            for i in act:
                md = self.modes[i]
                base = xm(k, i)
                for gr, hr in zip(md.G, md.h, strict=True):
                    r = ineq.new_row()
                    for e in range(n):
                        ineq.add(r, base + e, gr[e])
                    ineq.add(r, lam(k, i), -hr)
                    h_in.append(0.0)
                mlo, mhi = lo, hi
                if reach is not None:
                    plo, phi, scale = reach.mode_bounds(k, i)
                    pad = reach_pad * (1.0 + scale)
                    mlo = np.maximum(lo, plo - pad)
                    mhi = np.minimum(hi, phi + pad)
                    dirs, svals = reach.support_rows(k, i, directions)
                    for dvec, sval in zip(dirs, svals + pad, strict=True):
                        r = ineq.new_row()
                        for e in range(n):
                            ineq.add(r, base + e, dvec[e])
                        ineq.add(r, lam(k, i), -sval)
                        h_in.append(0.0)
                box_lo = np.concatenate([mlo, s.u_low])
                box_hi = np.concatenate([mhi, s.u_high])
                # x^i, u^i in lambda * box, lambda in [0, 1]; the epigraph t can be lowered
                # to ||L z||^2 / (2 lambda) <= max over the box of ||L z||^2 / 2 (its
                # objective and cap coefficients are >= 0), which bounds it at the optimum
                col_lo[base : base + n + m] = np.minimum(box_lo, 0.0)
                col_hi[base : base + n + m] = np.maximum(box_hi, 0.0)
                amp = np.maximum(-box_lo, box_hi)  # ||L z|| <= sum_j ||L e_j|| |z_j|
                col_hi[base + n + m + 1] = (
                    0.5 * float(np.linalg.norm(factors[i], axis=0) @ amp) ** 2
                )
                if k == N - 1 and np.all(mlo <= mhi):  # x_N: convex combination of images
                    reg = s.regions[md.region]
                    F, Bd = np.eye(n) + dt * reg.A, dt * reg.B
                    mid = F @ (0.5 * (mlo + mhi)) + Bd @ (0.5 * (s.u_low + s.u_high))
                    rad = np.abs(F) @ (0.5 * (mhi - mlo)) + np.abs(Bd) @ (
                        0.5 * (s.u_high - s.u_low)
                    )
                    xN_lo = np.minimum(xN_lo, mid + dt * reg.c - rad)
                    xN_hi = np.maximum(xN_hi, mid + dt * reg.c + rad)
                for e in range(n + m):
                    r = ineq.new_row()
                    ineq.add(r, base + e, 1.0)
                    ineq.add(r, lam(k, i), -box_hi[e])
                    h_in.append(0.0)
                    r = ineq.new_row()
                    ineq.add(r, base + e, -1.0)
                    ineq.add(r, lam(k, i), box_lo[e])
                    h_in.append(0.0)
                # perspective cost: ||L z||^2 <= 2 t lambda  <=>
                # ((t + lam)/sqrt2, (t - lam)/sqrt2, L z) in SOC
                tcol, lcol = base + n + m + 1, lam(k, i)
                q[tcol] = dt
                c2 = 1.0 / np.sqrt(2.0)
                r = soc.new_row()
                soc.add(r, tcol, -c2)
                soc.add(r, lcol, -c2)
                r = soc.new_row()
                soc.add(r, tcol, -c2)
                soc.add(r, lcol, c2)
                L = factors[i]
                for a_ in range(n + m):
                    r = soc.new_row()
                    for e in range(n + m):
                        soc.add(r, base + e, -L[a_, e])
        n_pairs = len(pairs)
        col_lo[xk(N) : xk(N) + n], col_hi[xk(N) : xk(N) + n] = xN_lo, xN_hi
        self._col_lo, self._col_hi = col_lo, col_hi
        self._ub_row0 = ineq.rows
        for p in range(n_pairs):
            ineq.add(ineq.new_row(), self._lam_cols[p], 1.0)
            h_in.append(1.0)
        self._lb_row0 = ineq.rows
        for p in range(n_pairs):
            ineq.add(ineq.new_row(), self._lam_cols[p], -1.0)
            h_in.append(0.0)
        # the cost cap row (last inequality; used only by capped solves):
        # dt * sum t <= cap, the stage costs only (a terminal cost is >= 0 and left out,
        # so the row is implied by J <= cap)
        self._cap_row = ineq.rows
        r = ineq.new_row()
        for col in self._t_cols:
            ineq.add(r, int(col), dt)
        h_in.append(0.0)
        P = sp.csc_matrix((self.nv, self.nv))
        if s.terminal_P is not None:
            Pt = sp.lil_matrix((self.nv, self.nv))
            Pt[xk(N) : xk(N) + n, xk(N) : xk(N) + n] = np.asarray(s.terminal_P, float)
            P = sp.csc_matrix(Pt)
        self.P = sp.triu(P, format="csc")
        self.q = q
        self.n_eq, self.n_in = eq.rows, ineq.rows
        self.soc_dim = n + m + 2
        self.n_soc = n_pairs
        A_eq, A_in, A_soc = eq.matrix(self.nv), ineq.matrix(self.nv), soc.matrix(self.nv)
        keep = np.ones(ineq.rows, dtype=bool)
        keep[self._cap_row] = False
        self.A = sp.vstack([A_eq, A_in[keep], A_soc], format="csc")
        self.A_cap = sp.vstack([A_eq, A_in, A_soc], format="csc")
        h_arr = np.asarray(h_in)
        self._h_in = h_arr
        self._soc_rows = soc.rows
        self._b_eq = np.asarray(b_eq)
        self.b0 = np.concatenate([self._b_eq, h_arr[keep], np.zeros(soc.rows)])
        self._cones: dict[bool, list] = {}
        self._settings: Any = None
        self._solvers: dict[tuple[bool, bool], Any] = {}

    def _rhs(self, lam_lb: np.ndarray, lam_ub: np.ndarray, cap: float | None) -> np.ndarray:
        h = self._h_in.copy()
        k, i = self._pairs[:, 0], self._pairs[:, 1]
        npairs = len(k)
        h[self._ub_row0 : self._ub_row0 + npairs] = lam_ub[k, i]
        h[self._lb_row0 : self._lb_row0 + npairs] = -lam_lb[k, i]
        if cap is None:
            h = np.delete(h, self._cap_row)
        else:
            h[self._cap_row] = cap
        return np.concatenate([self._b_eq, h, np.zeros(self._soc_rows)])

    def solve(
        self,
        lam_lb: np.ndarray,
        lam_ub: np.ndarray,
        state_objective: tuple[int, np.ndarray] | None = None,
        cost_cap: float | None = None,
    ) -> QPResult:
        """Solve with ``lam_lb <= lambda <= lam_ub`` (arrays of shape ``(N, modes)``).

        By default the objective is J (``lower`` its certified lower bound). With
        ``state_objective = (k, g)`` it minimises ``g' x_k`` instead (``J`` and ``lower``
        then refer to that value), and ``cost_cap`` adds the constraint that the stage
        costs sum to at most the cap: bound tightening for the trajectories with J <= cap.
        """
        import clarabel

        s = self.system
        lam_lb = np.asarray(lam_lb, float)
        lam_ub = np.asarray(lam_ub, float)
        if self.empty or np.any((lam_lb > 0.0) & ~self.active):
            return QPResult(False, np.inf, np.inf, status="Infeasible (inactive pair)")
        capped = cost_cap is not None
        b = self._rhs(lam_lb, lam_ub, cost_cap)
        A = self.A_cap if capped else self.A
        P, q = self.P, self.q
        if state_objective is not None:
            k_obj, g = state_objective
            if not 1 <= k_obj <= s.horizon:
                raise ValueError(f"state_objective step {k_obj} outside 1..{s.horizon}")
            P = sp.csc_matrix((self.nv, self.nv))
            q = np.zeros(self.nv)
            q[self._xk[k_obj - 1] + np.arange(s.state_dim)] = np.asarray(g, float)
        if capped not in self._cones:
            self._cones[capped] = [
                clarabel.ZeroConeT(self.n_eq),
                clarabel.NonnegativeConeT(self.n_in - (0 if capped else 1)),
                *[clarabel.SecondOrderConeT(self.soc_dim)] * self.n_soc,
            ]
        if self._settings is None:
            # Nodes first skip Clarabel's iterative refinement of the KKT solves (half
            # the time; its termination tests on the residuals are unchanged); a solve
            # that does not reach them is repeated with refinement. The fast attempt is
            # dropped while it fails more often than it succeeds (after 3 tries).
            self._settings = _settings()
            self._fast = _settings()
            self._fast.iterative_refinement_enable = False
            self.fast_stats = [0, 0]  # successes, failures
        cones = self._cones[capped]

        def run(settings: Any, fast: bool) -> Any:
            # J-objective solvers are kept and only their right-hand side is updated
            # (same matrices and cones: Clarabel skips its setup; results are identical)
            if state_objective is not None:
                return clarabel.DefaultSolver(P, q, A, b, cones, settings).solve()
            key = (capped, fast)
            solver = self._solvers.get(key)
            if solver is None or not solver.is_data_update_allowed():
                solver = self._solvers[key] = clarabel.DefaultSolver(P, q, A, b, cones, settings)
            else:
                solver.update(b=b)
            return solver.solve()

        status = ""
        ok, bad = self.fast_stats
        if ok + bad < 3 or ok >= bad:
            res = run(self._fast, True)
            status = str(res.status)
            self.fast_stats[0 if status == "Solved" else 1] += 1
        if status != "Solved":
            res = run(self._settings, False)
            status = str(res.status)
        if status == "Solved":
            J = float(res.obj_val)
            lower = min(J, float(getattr(res, "obj_val_dual", J))) - _gap_slack(J)
        elif "Infeasible" in status:
            return QPResult(False, np.inf, np.inf, status=status)
        else:
            # AlmostSolved, InsufficientProgress, MaxIterations, NumericalError...: the
            # primal objective bounds nothing and the dual one only for a feasible dual,
            # so the bound is the Lagrangian one of the dual iterate made feasible
            lower = self._safe_lower(res, P, q, A, b, lam_lb, lam_ub)
            if not np.isfinite(lower):
                return QPResult(False, np.inf, np.inf, status=status)
            J = float(res.obj_val)
            if not np.isfinite(J):
                J = lower
        z = np.asarray(res.x)
        N, M, m = s.horizon, self.n_modes, s.control_dim
        lam = np.zeros((N, M))
        lam[self._pairs[:, 0], self._pairs[:, 1]] = z[self._lam_cols]
        u = np.zeros((N, m))
        np.add.at(u, self._pairs[:, 0], z[self._u_cols[:, None] + np.arange(m)])
        x = np.vstack([self.x0, z[self._xk[:, None] + np.arange(s.state_dim)]])
        return QPResult(True, J, lower, u=u, x=x, lam=lam, status=status)

    def _safe_lower(
        self,
        res: Any,
        P: sp.csc_matrix,
        q: np.ndarray,
        A: sp.csc_matrix,
        b: np.ndarray,
        lam_lb: np.ndarray,
        lam_ub: np.ndarray,
    ) -> float:
        """A lower bound valid whatever the quality of Clarabel's dual iterate ``res.z``
        (:func:`~switched_marl.optimal.dual_bound.lagrangian_lower_bound` over the implied
        variable box, lambda's from the node's bounds)."""
        lo, hi = self._col_lo.copy(), self._col_hi.copy()
        k, i = self._pairs[:, 0], self._pairs[:, 1]
        lo[self._lam_cols], hi[self._lam_cols] = lam_lb[k, i], lam_ub[k, i]
        cones = (self.n_eq, len(b) - self.n_eq - self._soc_rows, self.n_soc, self.soc_dim)
        value = lagrangian_lower_bound(res.z, P, q, A, b, lo, hi, cones)
        return value - _gap_slack(value) if np.isfinite(value) else -np.inf


class _Triplets:
    """Sparse matrix assembly by rows."""

    def __init__(self) -> None:
        self.r: list[int] = []
        self.c: list[int] = []
        self.v: list[float] = []
        self.rows = 0

    def new_row(self) -> int:
        self.rows += 1
        return self.rows - 1

    def add(self, row: int, col: int, val: float) -> None:
        if val != 0.0:
            self.r.append(row)
            self.c.append(int(col))
            self.v.append(float(val))

    def matrix(self, ncols: int) -> sp.csc_matrix:
        return sp.csc_matrix((self.v, (self.r, self.c)), shape=(self.rows, ncols))

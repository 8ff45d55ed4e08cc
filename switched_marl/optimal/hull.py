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
        n, m, N = s.state_dim, s.control_dim, s.horizon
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
        self._w = w = n + m + 2  # x^i, u^i, lambda, t
        pairs = [(k, i) for k in range(N) for i in range(M) if self.active[k, i]]
        self._pair = np.full((N, M), -1, dtype=np.int64)
        for p, (k, i) in enumerate(pairs):
            self._pair[k, i] = p
        self._nl = nl = len(pairs) * w
        self.nv = nl + N * n
        self.x0 = np.asarray(s.x0, float)
        #: steps without any active mode: the relaxation is infeasible
        self.empty = not bool(self.active.any(axis=1).all())
        self._lam_cols = np.array([self._lam(k, i) for k, i in pairs], dtype=np.int64)
        self._pairs = np.array(pairs, dtype=np.int64).reshape(-1, 2)
        self._xk = np.array([self._xcol(k) for k in range(1, N + 1)])
        self._u_cols = np.array([self._xm(k, i) + n for k, i in pairs], dtype=np.int64)
        self._t_cols = np.array([self._xm(k, i) + n + m + 1 for k, i in pairs], dtype=np.int64)
        self._factors = []
        for md in self.modes:
            reg = s.regions[md.region]
            W = np.zeros((n + m, n + m))
            W[:n, :n], W[n:, n:] = reg.Q, reg.R
            ev, V = np.linalg.eigh(0.5 * (W + W.T))
            self._factors.append(np.sqrt(np.clip(ev, 0.0, None))[:, None] * V.T)  # L'L = W
        self._assemble(reach, directions, reach_pad)

    # column layout: per active pair (x^i, u^i, lambda, t), then x_1..x_N
    def _xm(self, k: int, i: int) -> int:
        return int(self._pair[k, i]) * self._w

    def _lam(self, k: int, i: int) -> int:
        return int(self._pair[k, i]) * self._w + self.system.state_dim + self.system.control_dim

    def _xcol(self, k: int) -> int:  # k = 1..N
        return self._nl + (k - 1) * self.system.state_dim

    def _assemble(
        self, reach: ReachPolygons | ReachTemplates | None, directions: int, reach_pad: float
    ) -> None:
        """Every row of the relaxation, the cost and the implied variable box."""
        s = self.system
        n, N = s.state_dim, s.horizon
        self.q = np.zeros(self.nv)
        # implied bounds of every variable over the feasible set, for the safe dual bound
        # of an inexact solve (:meth:`_safe_lower`); lambda's come from the node's bounds
        self._col_lo, self._col_hi = np.zeros(self.nv), np.zeros(self.nv)
        for k in range(1, N):
            self._col_lo[self._xcol(k) : self._xcol(k) + n] = self.boxes[k][0]
            self._col_hi[self._xcol(k) : self._xcol(k) + n] = self.boxes[k][1]
        self._xN = [np.full(n, np.inf), np.full(n, -np.inf)]
        self._eq, self._ineq, self._soc = _Triplets(), _Triplets(), _Triplets()
        self._b_list: list[float] = []
        self._h_list: list[float] = []
        for k in range(N):
            self._step_rows(k)
            for i in range(self.n_modes):
                if self.active[k, i]:
                    self._copy_rows(k, i, reach, directions, reach_pad)
        xN = self._xcol(N)
        self._col_lo[xN : xN + n], self._col_hi[xN : xN + n] = self._xN
        self._bound_rows()
        self._matrices()

    def _step_rows(self, k: int) -> None:
        """Step k's sums: ``x_k = sum_i x^i_k``, ``sum_i lambda = 1`` and the dynamics."""
        s, eq, b_eq = self.system, self._eq, self._b_list
        n, m, dt = s.state_dim, s.control_dim, s.dt
        act = [i for i in range(self.n_modes) if self.active[k, i]]
        for d in range(n):
            r = eq.new_row()
            for i in act:
                eq.add(r, self._xm(k, i) + d, 1.0)
            if k == 0:
                b_eq.append(self.x0[d])
            else:
                eq.add(r, self._xcol(k) + d, -1.0)
                b_eq.append(0.0)
        r = eq.new_row()
        for i in act:
            eq.add(r, self._lam(k, i), 1.0)
        b_eq.append(1.0)
        for d in range(n):
            r = eq.new_row()
            eq.add(r, self._xcol(k + 1) + d, 1.0)
            for i in act:
                reg = s.regions[self.modes[i].region]
                a_row = np.eye(n)[d] + dt * reg.A[d]
                for e in range(n):
                    eq.add(r, self._xm(k, i) + e, -a_row[e])
                for e in range(m):
                    eq.add(r, self._xm(k, i) + n + e, -dt * reg.B[d, e])
                eq.add(r, self._lam(k, i), -dt * reg.c[d])
            b_eq.append(0.0)

    def _leq(self, terms: list[tuple[int, float]]) -> None:
        """One row ``sum coef * var <= 0``."""
        r = self._ineq.new_row()
        for col, val in terms:
            self._ineq.add(r, col, val)
        self._h_list.append(0.0)

    def _copy_rows(
        self,
        k: int,
        i: int,
        reach: ReachPolygons | ReachTemplates | None,
        directions: int,
        reach_pad: float,
    ) -> None:
        """Mode i's copy at step k: its cell, the reach support rows, its box, the
        perspective cost; its implied variable box."""
        s = self.system
        n, m, N, dt = s.state_dim, s.control_dim, s.horizon, s.dt
        md, base, lcol = self.modes[i], self._xm(k, i), self._lam(k, i)
        for gr, hr in zip(md.G, md.h, strict=True):
            self._leq([(base + e, gr[e]) for e in range(n)] + [(lcol, -hr)])
        mlo, mhi = self.boxes[k]
        if reach is not None:
            plo, phi, scale = reach.mode_bounds(k, i)
            pad = reach_pad * (1.0 + scale)
            mlo = np.maximum(mlo, plo - pad)
            mhi = np.minimum(mhi, phi + pad)
            dirs, svals = reach.support_rows(k, i, directions)
            for dvec, sval in zip(dirs, svals + pad, strict=True):
                self._leq([(base + e, dvec[e]) for e in range(n)] + [(lcol, -sval)])
        box_lo = np.concatenate([mlo, s.u_low])
        box_hi = np.concatenate([mhi, s.u_high])
        # x^i, u^i in lambda * box, lambda in [0, 1]; the epigraph t can be lowered
        # to ||L z||^2 / (2 lambda) <= max over the box of ||L z||^2 / 2 (its
        # objective and cap coefficients are >= 0), which bounds it at the optimum
        self._col_lo[base : base + n + m] = np.minimum(box_lo, 0.0)
        self._col_hi[base : base + n + m] = np.maximum(box_hi, 0.0)
        amp = np.maximum(-box_lo, box_hi)  # ||L z|| <= sum_j ||L e_j|| |z_j|
        self._col_hi[base + n + m + 1] = (
            0.5 * float(np.linalg.norm(self._factors[i], axis=0) @ amp) ** 2
        )
        if k == N - 1 and np.all(mlo <= mhi):  # x_N: convex combination of images
            reg = s.regions[md.region]
            F, Bd = np.eye(n) + dt * reg.A, dt * reg.B
            mid = F @ (0.5 * (mlo + mhi)) + Bd @ (0.5 * (s.u_low + s.u_high))
            rad = np.abs(F) @ (0.5 * (mhi - mlo)) + np.abs(Bd) @ (0.5 * (s.u_high - s.u_low))
            self._xN[0] = np.minimum(self._xN[0], mid + dt * reg.c - rad)
            self._xN[1] = np.maximum(self._xN[1], mid + dt * reg.c + rad)
        for e in range(n + m):
            self._leq([(base + e, 1.0), (lcol, -box_hi[e])])
            self._leq([(base + e, -1.0), (lcol, box_lo[e])])
        # perspective cost: ||L z||^2 <= 2 t lambda  <=>
        # ((t + lam)/sqrt2, (t - lam)/sqrt2, L z) in SOC
        soc, tcol = self._soc, base + n + m + 1
        self.q[tcol] = dt
        c2 = 1.0 / np.sqrt(2.0)
        r = soc.new_row()
        soc.add(r, tcol, -c2)
        soc.add(r, lcol, -c2)
        r = soc.new_row()
        soc.add(r, tcol, -c2)
        soc.add(r, lcol, c2)
        L = self._factors[i]
        for a_ in range(n + m):
            r = soc.new_row()
            for e in range(n + m):
                soc.add(r, base + e, -L[a_, e])

    def _bound_rows(self) -> None:
        """lambda <= ub and -lambda <= -lb per pair (right-hand sides per node), then the
        cost cap row (last inequality; used only by capped solves): dt * sum t <= cap, the
        stage costs only (a terminal cost is >= 0 and left out, so the row is implied by
        J <= cap)."""
        ineq, h_in = self._ineq, self._h_list
        n_pairs = len(self._pairs)
        self._ub_row0 = ineq.rows
        for p in range(n_pairs):
            ineq.add(ineq.new_row(), self._lam_cols[p], 1.0)
            h_in.append(1.0)
        self._lb_row0 = ineq.rows
        for p in range(n_pairs):
            ineq.add(ineq.new_row(), self._lam_cols[p], -1.0)
            h_in.append(0.0)
        self._cap_row = ineq.rows
        r = ineq.new_row()
        for col in self._t_cols:
            ineq.add(r, int(col), self.system.dt)
        h_in.append(0.0)

    def _matrices(self) -> None:
        """The sparse data Clarabel is given (with and without the cap row)."""
        s = self.system
        n, N = s.state_dim, s.horizon
        eq, ineq, soc = self._eq, self._ineq, self._soc
        P = sp.csc_matrix((self.nv, self.nv))
        if s.terminal_P is not None:
            xN = self._xcol(N)
            Pt = sp.lil_matrix((self.nv, self.nv))
            Pt[xN : xN + n, xN : xN + n] = np.asarray(s.terminal_P, float)
            P = sp.csc_matrix(Pt)
        self.P = sp.triu(P, format="csc")
        self.n_eq, self.n_in = eq.rows, ineq.rows
        self.soc_dim = s.state_dim + s.control_dim + 2
        self.n_soc = len(self._pairs)
        A_eq, A_in, A_soc = eq.matrix(self.nv), ineq.matrix(self.nv), soc.matrix(self.nv)
        keep = np.ones(ineq.rows, dtype=bool)
        keep[self._cap_row] = False
        self.A = sp.vstack([A_eq, A_in[keep], A_soc], format="csc")
        self.A_cap = sp.vstack([A_eq, A_in, A_soc], format="csc")
        h_arr = np.asarray(self._h_list)
        self._h_in = h_arr
        self._soc_rows = soc.rows
        self._b_eq = np.asarray(self._b_list)
        self.b0 = np.concatenate([self._b_eq, h_arr[keep], np.zeros(soc.rows)])
        self._cones: dict[bool, list] = {}
        self._settings: Any = None
        self._solvers: dict[tuple[bool, bool], Any] = {}
        del self._eq, self._ineq, self._soc, self._b_list, self._h_list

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
        self._ensure_settings()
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

        res, status = self._fast_then_refined(run)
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
        return self._result(np.asarray(res.x), J, lower, status)

    def _ensure_settings(self) -> None:
        """Nodes first skip Clarabel's iterative refinement of the KKT solves (half the
        time; its termination tests on the residuals are unchanged); a solve that does not
        reach them is repeated with refinement. The fast attempt is dropped while it fails
        more often than it succeeds (after 3 tries)."""
        if self._settings is None:
            self._settings = _settings()
            self._fast = _settings()
            self._fast.iterative_refinement_enable = False
            self.fast_stats = [0, 0]  # successes, failures

    def _fast_then_refined(self, run: Any) -> tuple[Any, str]:
        """``run(settings, fast)`` without refinement first (see :meth:`_ensure_settings`),
        then with it if that did not end ``Solved``; returns (result, status)."""
        status, res = "", None
        ok, bad = self.fast_stats
        if ok + bad < 3 or ok >= bad:
            res = run(self._fast, True)
            status = str(res.status)
            self.fast_stats[0 if status == "Solved" else 1] += 1
        if status != "Solved":
            res = run(self._settings, False)
            status = str(res.status)
        return res, status

    def _result(self, z: np.ndarray, J: float, lower: float, status: str) -> QPResult:
        """The per-step weights, controls and states of a solution ``z``."""
        s = self.system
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

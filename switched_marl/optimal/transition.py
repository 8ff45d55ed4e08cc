"""The transition (mode-pair) relaxation: node bounds that couple consecutive modes.

The hull relaxation (:mod:`~switched_marl.optimal.hull`) is the convex hull of each step's
disjunction alone: a state may be split into a point of one cell moved by its mode and a
point of another cell moved by its, with nothing asking that the moved parts land where
the next step's copies are. Here every copy belongs to a *transition* (mode i at step k,
mode j at step k + 1): its state lies in cell i, its image in cell j, and the images of
the transitions into mode j equal the states of the transitions out of mode j (one
vector equality per step and mode). With the weights integral it is exactly the switched
problem (over closed cells); relaxed, its optimum is a lower bound on J at least as high
as the hull relaxation's (each transition copy is a hull copy with more constraints).

:class:`TransitionRelaxation` has the hull's node interface (``solve(lam_lb, lam_ub)`` on
the step-mode weights, which here are the sums of the weights of the transitions out of
each pair), so the branch and bound runs on either (:func:`~switched_marl.optimal.search.
solve_discrete`). Transitions that no trajectory can take are left out: the interval image
of the copy's box must meet mode j's cell and step k + 1's box.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
import scipy.sparse as sp

from switched_marl.optimal.dual_bound import lagrangian_lower_bound
from switched_marl.optimal.hull import _Triplets
from switched_marl.optimal.model import Mode, modes_of, reachable_boxes, search_box
from switched_marl.optimal.qp import QPResult, _gap_slack, _settings
from switched_marl.optimal.reach import ReachPolygons
from switched_marl.optimal.template import ReachTemplates
from switched_marl.systems import SwitchedSystem

__all__ = ["TransitionRelaxation", "transition_root_bound"]


def _misses(G: np.ndarray, h: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether the box ``[lo, hi]`` certainly misses the cell ``{G x <= h}``."""
    if np.any(lo > hi):
        return True
    return bool(np.any(np.minimum(G * lo, G * hi).sum(axis=1) > h + 1e-12))


def _cell_box(md: Mode, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The bounding box of mode ``md``'s cell inside ``[lo, hi]`` (one LP per side and
    axis; a side whose LP fails keeps the outer box's value, which is still valid)."""
    from scipy.optimize import linprog

    n = len(lo)
    blo, bhi = lo.copy(), hi.copy()
    bounds = list(zip(lo, hi, strict=True))
    for a in range(n):
        for sign in (1.0, -1.0):
            c = np.zeros(n)
            c[a] = sign
            res = linprog(c, A_ub=md.G, b_ub=md.h, bounds=bounds, method="highs")
            if res.status == 0:
                pad = 1e-9 * (1.0 + abs(res.fun))
                if sign > 0:
                    blo[a] = max(blo[a], res.fun - pad)
                else:
                    bhi[a] = min(bhi[a], -res.fun + pad)
            elif res.status == 2:  # infeasible: the cell misses the box
                return hi.copy(), lo.copy()
    return blo, bhi


class TransitionRelaxation:
    """The convex relaxation over transitions (see the module docstring).

    Variables per transition ``e = (k, i, j)``: ``x``, ``u``, weight ``mu`` and cost
    epigraph ``t`` (``j = -1`` at the last step), then ``x_N``. ``reach`` (reachable
    polygons or templates for the trajectories with J <= its cap) makes pairs inactive,
    shrinks the copies' boxes and adds its support rows to every copy of a pair, as in
    :class:`~switched_marl.optimal.hull.HullRelaxation`.
    """

    def __init__(
        self,
        system: SwitchedSystem,
        reach: ReachPolygons | ReachTemplates | None = None,
        directions: int = 16,
        reach_pad: float = 1e-6,
        deadline: float = np.inf,
    ) -> None:
        """Build the transitions, their rows and the (kept) Clarabel data.

        ``deadline`` (a ``time.process_time()`` value): the build raises ``TimeoutError``
        once past it (a card with many modes can take minutes to assemble), and each solve
        gets the time left as Clarabel's limit (its bound then comes from the dual iterate).
        """
        self.deadline = deadline
        s = self.system = system
        self.modes = modes = modes_of(s)
        self.n_modes = len(modes)
        n, m, N, dt = s.state_dim, s.control_dim, s.horizon, s.dt
        self.n, self.m, self.N, self.dt = n, m, N, dt
        self.boxes = reachable_boxes(s)
        self.x0 = x0 = np.asarray(s.x0, float)
        q0 = int(s.region_of(x0[None])[0])
        cands = [j for j, md in enumerate(modes) if md.region == q0]
        self.i0 = cands[
            int(np.argmin([float(np.max(modes[j].G @ x0 - modes[j].h)) for j in cands]))
        ]
        regs = [s.regions[md.region] for md in modes]
        self.F = [np.eye(n) + dt * np.asarray(r.A, float) for r in regs]
        self.Bd = [dt * np.atleast_2d(np.asarray(r.B, float)).reshape(n, m) for r in regs]
        self.c = [dt * np.asarray(r.c, float).reshape(n) for r in regs]
        self.factors = []
        for r in regs:
            W = np.zeros((n + m, n + m))
            W[:n, :n], W[n:, n:] = r.Q, r.R
            ev, V = np.linalg.eigh(0.5 * (W + W.T))
            self.factors.append(np.sqrt(np.clip(ev, 0.0, None))[:, None] * V.T)
        self._copy_boxes(reach, directions, reach_pad)
        self._build_edges()
        self._assemble()

    # ---- which transitions exist --------------------------------------------------------

    def _copy_boxes(
        self, reach: ReachPolygons | ReachTemplates | None, directions: int, reach_pad: float
    ) -> None:
        """Per step and mode: the copy's state box and the reach support rows; pairs
        whose box misses the cell are inactive."""
        N, M = self.N, self.n_modes
        self.active = np.zeros((N, M), dtype=bool)
        self.xbox: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self.support: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        slo, shi = search_box(self.system)
        cell_boxes = [_cell_box(md, slo, shi) for md in self.modes]
        for k in range(N):
            lo, hi = (self.x0, self.x0) if k == 0 else self.boxes[k]
            for i, md in enumerate(self.modes):
                if k == 0 and i != self.i0:
                    continue
                if reach is not None and not reach.active(k, i):
                    continue
                mlo, mhi = lo, hi
                if k > 0:
                    mlo, mhi = np.maximum(lo, cell_boxes[i][0]), np.minimum(hi, cell_boxes[i][1])
                if reach is not None and k > 0:
                    plo, phi, scale = reach.mode_bounds(k, i)
                    pad = reach_pad * (1.0 + scale)
                    mlo, mhi = np.maximum(mlo, plo - pad), np.minimum(mhi, phi + pad)
                    dirs, svals = reach.support_rows(k, i, directions)
                    self.support[(k, i)] = (np.asarray(dirs), np.asarray(svals) + pad)
                if k > 0 and _misses(md.G, md.h, mlo, mhi):
                    continue
                self.active[k, i] = True
                self.xbox[(k, i)] = (mlo.copy(), mhi.copy())

    def _check_time(self) -> None:
        """``TimeoutError`` once past the build's deadline."""
        if time.process_time() > self.deadline:
            raise TimeoutError(f"{self.system.id}: transition relaxation not built in time")

    def _image_box(self, k: int, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Interval image of pair (k, i)'s box and the control box under mode i."""
        s, (lo, hi) = self.system, self.xbox[(k, i)]
        mid, rad = 0.5 * (lo + hi), 0.5 * (hi - lo)
        umid, urad = 0.5 * (s.u_low + s.u_high), 0.5 * (s.u_high - s.u_low)
        cen = self.F[i] @ mid + self.Bd[i] @ umid + self.c[i]
        r = np.abs(self.F[i]) @ rad + np.abs(self.Bd[i]) @ urad
        return cen - r, cen + r

    def _build_edges(self) -> None:
        """The transitions (k, i, j) that some trajectory can take; dead-end pairs (no
        successor, or no predecessor after step 0) are pruned until none is left."""
        N, M = self.N, self.n_modes
        succ: dict[tuple[int, int], list[int]] = {}
        for k in range(N - 1):
            self._check_time()
            for i in np.flatnonzero(self.active[k]):
                ilo, ihi = self._image_box(k, int(i))
                succ[(k, int(i))] = [
                    j
                    for j in np.flatnonzero(self.active[k + 1]).tolist()
                    if not _misses(self.modes[j].G, self.modes[j].h, ilo, ihi)
                    and not np.any(
                        np.maximum(ilo, self.xbox[(k + 1, j)][0])
                        > np.minimum(ihi, self.xbox[(k + 1, j)][1])
                    )
                ]
        changed = True
        while changed:
            changed = False
            for k in range(N - 1):  # forward: no predecessor
                has_in = np.zeros(M, dtype=bool)
                for i in np.flatnonzero(self.active[k]):
                    for j in succ[(k, int(i))]:
                        if self.active[k + 1, j]:
                            has_in[j] = True
                gone = self.active[k + 1] & ~has_in
                if gone.any():
                    self.active[k + 1, gone] = False
                    changed = True
            for k in range(N - 2, -1, -1):  # backward: no successor
                for i in np.flatnonzero(self.active[k]):
                    if not any(self.active[k + 1, j] for j in succ[(k, int(i))]):
                        self.active[k, i] = False
                        changed = True
        self.edges: list[tuple[int, int, int]] = []
        for k in range(N):
            for i in np.flatnonzero(self.active[k]).tolist():
                nxt = [-1] if k == N - 1 else [j for j in succ[(k, i)] if self.active[k + 1, j]]
                self.edges += [(k, i, j) for j in nxt]
        #: steps without any active mode: the relaxation is infeasible
        self.empty = not bool(self.active.any(axis=1).all())

    # ---- rows -----------------------------------------------------------------------------

    def _leq(self, terms: list[tuple[int, float]], rhs: float = 0.0) -> None:
        """One row ``sum coef * var <= rhs``."""
        r = self.ineq.new_row()
        for col, val in terms:
            self.ineq.add(r, col, val)
        self.h_in.append(rhs)

    def _image_terms(self, r: int, e: int, a: int, sign: float) -> None:
        """Add ``sign`` times row a of transition e's image ``F x + Bd u + c mu`` to row r."""
        _, i, _ = self.edges[e]
        base, n, m = e * self.w, self.n, self.m
        for bb in range(n):
            self.eq.add(r, base + bb, sign * self.F[i][a, bb])
        for bb in range(m):
            self.eq.add(r, base + n + bb, sign * self.Bd[i][a, bb])
        self.eq.add(r, base + n + m, sign * self.c[i][a])

    def _copy_rows(self, e: int) -> None:
        """Transition e's own rows: cells, reach supports, boxes, weight >= 0 (the coupling
        rows make each step's weights sum to 1), perspective cost; and its variable box."""
        k, i, j = self.edges[e]
        n, m, base = self.n, self.m, e * self.w
        mu, tcol = base + n + m, base + n + m + 1
        md = self.modes[i]
        for gr, hr in zip(md.G, md.h, strict=True):  # x in cell i
            self._leq([(base + a, gr[a]) for a in range(n)] + [(mu, -hr)])
        for dvec, sval in zip(*self.support.get((k, i), ((), ())), strict=True):
            self._leq([(base + a, dvec[a]) for a in range(n)] + [(mu, -sval)])
        if j >= 0:  # image in cell j: G_j (F x + Bd u + c mu) <= h_j mu
            mj = self.modes[j]
            GF, GB, Gc = mj.G @ self.F[i], mj.G @ self.Bd[i], mj.G @ self.c[i]
            for row in range(len(mj.h)):
                self._leq(
                    [(base + a, GF[row, a]) for a in range(n)]
                    + [(base + n + a, GB[row, a]) for a in range(m)]
                    + [(mu, Gc[row] - mj.h[row])]
                )
        lo, hi = self.xbox[(k, i)]
        box_lo = np.concatenate([lo, self.system.u_low])
        box_hi = np.concatenate([hi, self.system.u_high])
        for a in range(n + m):
            self._leq([(base + a, 1.0), (mu, -box_hi[a])])
            self._leq([(base + a, -1.0), (mu, box_lo[a])])
        self._leq([(mu, -1.0)])
        # implied variable box (for the safe bound of an inexact solve), as in the hull
        self.col_lo[base : base + n + m] = np.minimum(box_lo, 0.0)
        self.col_hi[base : base + n + m] = np.maximum(box_hi, 0.0)
        amp = np.maximum(-box_lo, box_hi)
        self.col_hi[mu] = 1.0
        self.col_hi[tcol] = 0.5 * float(np.linalg.norm(self.factors[i], axis=0) @ amp) ** 2
        self.q[tcol] = self.dt
        c2 = 1.0 / np.sqrt(2.0)  # ((t + mu)/sqrt2, (t - mu)/sqrt2, L z) in the SOC
        r = self.soc.new_row()
        self.soc.add(r, tcol, -c2)
        self.soc.add(r, mu, -c2)
        r = self.soc.new_row()
        self.soc.add(r, tcol, -c2)
        self.soc.add(r, mu, c2)
        L = self.factors[i]
        for a in range(n + m):
            r = self.soc.new_row()
            for b_ in range(n + m):
                self.soc.add(r, base + b_, -L[a, b_])

    def _coupling_rows(self) -> None:
        """Step 0 sums to x0; per step and mode, images in = states out; x_N the last image."""
        n, m, N, w = self.n, self.m, self.N, self.w
        into, out_of = self.into, self.out_of
        e0 = out_of[(0, self.i0)]
        for a in range(n):
            r = self.eq.new_row()
            for e in e0:
                self.eq.add(r, e * w + a, 1.0)
            self.b_eq.append(self.x0[a])
        r = self.eq.new_row()
        for e in e0:
            self.eq.add(r, e * w + n + m, 1.0)
        self.b_eq.append(1.0)
        for k in range(1, N):
            for j in range(self.n_modes):
                ins, outs = into.get((k, j), []), out_of.get((k, j), [])
                if not ins and not outs:
                    continue
                for a in range(n):
                    r = self.eq.new_row()
                    for e in ins:
                        self._image_terms(r, e, a, 1.0)
                    for e in outs:
                        self.eq.add(r, e * w + a, -1.0)
                    self.b_eq.append(0.0)
                r = self.eq.new_row()
                for e in ins:
                    self.eq.add(r, e * w + n + m, 1.0)
                for e in outs:
                    self.eq.add(r, e * w + n + m, -1.0)
                self.b_eq.append(0.0)
        xN = len(self.edges) * w
        last = self._last
        for a in range(n):
            r = self.eq.new_row()
            self.eq.add(r, xN + a, 1.0)
            for e in last:
                self._image_terms(r, e, a, -1.0)
            self.b_eq.append(0.0)
        # x_N is a convex combination of the last images: inside the union of their boxes
        lows = [self._image_box(k, i)[0] for k, i, _ in (self.edges[e] for e in last)]
        highs = [self._image_box(k, i)[1] for k, i, _ in (self.edges[e] for e in last)]
        if lows:
            self.col_lo[xN : xN + n] = np.min(lows, axis=0)
            self.col_hi[xN : xN + n] = np.max(highs, axis=0)

    def _node_rows(self) -> None:
        """Per active pair: ``sum of out-weights <= ub`` and ``>= lb`` (right-hand sides
        set per node by :meth:`_rhs`)."""
        w, n, m = self.w, self.n, self.m
        self._pairs = np.argwhere(self.active)
        self._ub_row0 = self.ineq.rows
        for k, i in self._pairs:
            self._leq([(e * w + n + m, 1.0) for e in self.out_of[(int(k), int(i))]], 1.0)
        self._lb_row0 = self.ineq.rows
        for k, i in self._pairs:
            self._leq([(e * w + n + m, -1.0) for e in self.out_of[(int(k), int(i))]], 0.0)

    def _assemble(self) -> None:
        """Every row, the cost and the cones."""
        import clarabel

        n, m, s = self.n, self.m, self.system
        self.w = w = n + m + 2  # x, u, mu, t per transition
        self._last = [e for e, (k, _, _) in enumerate(self.edges) if k == self.N - 1]
        n_tau = len(self._last) if s.terminal_P is not None else 0
        self.nv = nv = len(self.edges) * w + n + n_tau
        self.eq, self.ineq, self.soc = _Triplets(), _Triplets(), _Triplets()
        self.b_eq: list[float] = []
        self.h_in: list[float] = []
        self.q = np.zeros(nv)
        self.col_lo, self.col_hi = np.zeros(nv), np.zeros(nv)
        self.into: dict[tuple[int, int], list[int]] = {}
        self.out_of: dict[tuple[int, int], list[int]] = {}
        for e, (k, i, j) in enumerate(self.edges):
            self.out_of.setdefault((k, i), []).append(e)
            if j >= 0:
                self.into.setdefault((k + 1, j), []).append(e)
        if self.empty:
            return
        for e in range(len(self.edges)):
            if e % 1000 == 0:
                self._check_time()
            self._copy_rows(e)
        self._coupling_rows()
        self._node_rows()
        if n_tau:
            self._terminal_rows()
        self.P = sp.csc_matrix((nv, nv))
        self.A = sp.vstack(
            [self.eq.matrix(nv), self.ineq.matrix(nv), self.soc.matrix(nv)], format="csc"
        )
        self._h = np.asarray(self.h_in)
        self.cones = [
            clarabel.ZeroConeT(self.eq.rows),
            clarabel.NonnegativeConeT(self.ineq.rows),
            *[clarabel.SecondOrderConeT(w)] * (len(self.edges) + n_tau),
        ]
        self._solver: Any = None
        self._mu_cols = np.arange(len(self.edges)) * w + n + m
        self._edge_k = np.array([k for k, _, _ in self.edges], dtype=np.int64)
        self._edge_i = np.array([i for _, i, _ in self.edges], dtype=np.int64)

    def _terminal_rows(self) -> None:
        """The terminal cost per last transition, in perspective: ``tau_e >= 1/2 y' P y /
        mu_e`` for its image ``y`` (a cone of the copies' width, zero-padded). Their sum is
        at least ``1/2 x_N' P x_N`` (Cauchy-Schwarz) and equal to it with integral weights:
        a split final state pays the terminal cost per part, not of the average."""
        n, m, w = self.n, self.m, self.w
        Pt = np.asarray(self.system.terminal_P, float)
        ev, V = np.linalg.eigh(0.5 * (Pt + Pt.T))
        L = np.sqrt(np.clip(ev, 0.0, None))[:, None] * V.T
        tau0 = len(self.edges) * w + n
        c2 = 1.0 / np.sqrt(2.0)
        for idx, e in enumerate(self._last):
            _, i, _ = self.edges[e]
            tcol, mu = tau0 + idx, e * w + n + m
            self.q[tcol] = 1.0
            ilo, ihi = self._image_box(*self.edges[e][:2])
            amp = np.maximum(np.abs(ilo), np.abs(ihi))
            self.col_hi[tcol] = 0.5 * float(np.linalg.norm(L, axis=0) @ amp) ** 2
            for sign in (-1.0, 1.0):
                r = self.soc.new_row()
                self.soc.add(r, tcol, -c2)
                self.soc.add(r, mu, sign * c2)
            for a in range(n):
                r = self.soc.new_row()
                for bb in range(n):
                    coef = -L[a, bb]
                    for c in range(n):
                        self.soc.add(r, e * w + c, coef * self.F[i][bb, c])
                    for c in range(m):
                        self.soc.add(r, e * w + n + c, coef * self.Bd[i][bb, c])
                    self.soc.add(r, mu, coef * self.c[i][bb])
            for _ in range(w - 2 - n):
                self.soc.new_row()

    def _rhs(self, lam_lb: np.ndarray, lam_ub: np.ndarray) -> np.ndarray:
        h = self._h.copy()
        k, i = self._pairs[:, 0], self._pairs[:, 1]
        h[self._ub_row0 : self._ub_row0 + len(k)] = lam_ub[k, i]
        h[self._lb_row0 : self._lb_row0 + len(k)] = -lam_lb[k, i]
        return np.concatenate([self.b_eq, h, np.zeros(self.soc.rows)])

    # ---- solving --------------------------------------------------------------------------

    def solve(self, lam_lb: np.ndarray, lam_ub: np.ndarray) -> QPResult:
        """Solve with ``lam_lb <= lambda <= lam_ub`` on the step-mode weights (arrays of
        shape ``(N, modes)``; a pair's weight is the sum over its out-transitions).

        ``lower`` is certified: the dual objective less the solver slack when Clarabel ends
        ``Solved``, else the Lagrangian bound of its dual iterate over the implied
        variable box (:func:`~switched_marl.optimal.dual_bound.lagrangian_lower_bound`).
        """
        import clarabel

        lam_lb = np.asarray(lam_lb, float)
        lam_ub = np.asarray(lam_ub, float)
        if self.empty or np.any((lam_lb > 0.0) & ~self.active):
            return QPResult(False, np.inf, np.inf, status="Infeasible (inactive pair)")
        b = self._rhs(lam_lb, lam_ub)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if self._solver is None or not self._solver.is_data_update_allowed():
                settings = _settings()
                if np.isfinite(self.deadline):
                    settings.time_limit = max(1.0, self.deadline - time.process_time())
                self._solver = clarabel.DefaultSolver(
                    self.P, self.q, self.A, b, self.cones, settings
                )
            else:
                self._solver.update(b=b)
            res = self._solver.solve()
        status = str(res.status)
        if status == "Solved":
            J = float(res.obj_val)
            lower = min(J, float(getattr(res, "obj_val_dual", J))) - _gap_slack(J)
        elif "Infeasible" in status:
            return QPResult(False, np.inf, np.inf, status=status)
        else:
            lower = self._safe_lower(res, b, lam_ub)
            if not np.isfinite(lower):
                return QPResult(False, np.inf, np.inf, status=status)
            J = float(res.obj_val) if np.isfinite(res.obj_val) else lower
        return self._result(np.asarray(res.x), J, lower, status)

    def _safe_lower(self, res: Any, b: np.ndarray, lam_ub: np.ndarray) -> float:
        """The Lagrangian bound of Clarabel's dual iterate (valid whatever its accuracy)."""
        hi = self.col_hi.copy()
        hi[self._mu_cols] = np.minimum(1.0, lam_ub[self._edge_k, self._edge_i])
        cones = (self.eq.rows, self.ineq.rows, len(self.cones) - 2, self.w)
        value = lagrangian_lower_bound(res.z, self.P, self.q, self.A, b, self.col_lo, hi, cones)
        return value - _gap_slack(value) if np.isfinite(value) else -np.inf

    def _result(self, z: np.ndarray, J: float, lower: float, status: str) -> QPResult:
        """Per-step weights, controls and states summed over the transitions."""
        N, M, n, m, w = self.N, self.n_modes, self.n, self.m, self.w
        lam = np.zeros((N, M))
        np.add.at(lam, (self._edge_k, self._edge_i), z[self._mu_cols])
        cols = np.arange(len(self.edges)) * w
        u = np.zeros((N, m))
        np.add.at(u, self._edge_k, z[(cols + n)[:, None] + np.arange(m)])
        x = np.zeros((N + 1, n))
        np.add.at(x, self._edge_k, z[cols[:, None] + np.arange(n)])
        x[N] = z[len(self.edges) * w + np.arange(n)]
        x[0] = self.x0
        return QPResult(True, J, lower, u=u, x=x, lam=lam, status=status)


def transition_root_bound(system: SwitchedSystem) -> QPResult:
    """Solve the transition relaxation of ``system`` (step 0's mode fixed by x0).

    ``lower`` is the certified bound (``-inf`` with ``ok = False`` when neither Clarabel's
    solution nor its dual iterate gives one).
    """
    rel = TransitionRelaxation(system)
    N, M = system.horizon, rel.n_modes
    lb, ub = np.zeros((N, M)), np.ones((N, M))
    lb[0, rel.i0] = 1.0
    res = rel.solve(lb, ub)
    if not res.ok:
        return QPResult(False, res.J, -np.inf, status=res.status)
    return res

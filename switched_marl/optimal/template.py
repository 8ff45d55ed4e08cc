"""Per-step reachable template polyhedra of a switched system in any dimension (bound tightening).

The n-dimensional counterpart of :mod:`~switched_marl.optimal.reach` (whose exact polygons
serve 2-D states): for every step k, :class:`ReachTemplates` keeps one polyhedron
``P_k = {x : d' x <= s_k(d) for d in D}`` in a fixed set ``D`` of unit template directions
(the axes, the diagonals of every pair of axes, the cells' facet normals), clipped by the
search box and by the cuts of that step; mode i can be the mode of step k only if
``P_k`` meets its cell. ``P_k`` over-approximates the states ``x_k`` of the trajectories
from ``x0`` with controls in bounds and, given ``J_max``, with J <= ``J_max``.

Propagation (template reachability, Sankaranarayanan et al. 2008): the image of
``P_k`` intersected with mode i's cell under its Euler map is bounded in direction d by
``max {(F_i' d)' x : x in P_k, G_i x <= h_i} + d' c_i + max_u d' Bd_i u``; the support of
``P_{k+1}`` is the largest over the modes. Each linear program goes to HiGHS, and its value
is certified from the duals (:func:`_certified_max`): the bound ``b' w + max_box r' x``
holds for any nonnegative multipliers ``w``, so a solver inaccuracy loosens a support value
but never cuts off a reachable state.

The cost ball and the cuts are those of :mod:`~switched_marl.optimal.reach`: every stage
cost is at least ``dt/2 lam |x|^2``, so a trajectory with J <= J_max has ``|x_k| <= rho_k``
(the directions being unit vectors, ``d' x_k <= rho_k``), and a cut ``g' x_k >= v`` proved
for every such trajectory (optimisation-based bound tightening,
:func:`~switched_marl.optimal.search.tightened_relaxation`) clips step k and is carried to
the later steps by :meth:`ReachTemplates.propagate`.
"""

from __future__ import annotations

import itertools

import numpy as np

from switched_marl.optimal.model import modes_of, search_box
from switched_marl.optimal.reach import _cost_floor, _disc_radius
from switched_marl.systems import SwitchedSystem

__all__ = ["ReachTemplates", "reachable_templates", "template_directions_nd"]

#: outward padding of every support value, relative to its magnitude (rounding of the
#: dual certificate's arithmetic)
PAD = 1e-9


def template_directions_nd(n: int, extra: np.ndarray | None = None) -> np.ndarray:
    """Unit directions ``+-e_a`` and ``(+-e_a +- e_b)/sqrt 2`` (a < b), plus ``+-extra`` rows.

    Rows come in pairs ``d, -d`` (row ``2j + 1`` is minus row ``2j``), duplicates removed.
    """
    rows = [np.eye(n)[a] for a in range(n)]
    for a, b in itertools.combinations(range(n), 2):
        for sb in (1.0, -1.0):
            v = np.zeros(n)
            v[a], v[b] = 1.0, sb
            rows.append(v / np.sqrt(2.0))
    if extra is not None:
        for g in np.atleast_2d(np.asarray(extra, float)):
            norm = float(np.linalg.norm(g))
            if norm > 0.0:
                rows.append(g / norm)
    out: list[np.ndarray] = []
    for v in rows:
        if not any(np.allclose(v, w, atol=1e-12) or np.allclose(v, -w, atol=1e-12) for w in out):
            out.append(v)
    return np.array([s * v for v in out for s in (1.0, -1.0)])


class _PolyLP:
    """``max c' x`` over ``{A x <= b, lo <= x <= hi}`` for many ``c`` (one HiGHS model)."""

    def __init__(self, A: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        import highspy

        keep = np.isfinite(b)
        self.A, self.b, self.lo, self.hi = A[keep], b[keep], lo, hi
        h = self.h = highspy.Highs()
        h.setOptionValue("output_flag", False)
        h.setOptionValue("presolve", "off")  # tiny programs, re-solved warm per direction
        n = len(lo)
        h.addVars(n, lo, hi)
        rows, nnz = self.A.shape[0], self.A.size
        if rows:
            starts = np.arange(0, nnz, n, dtype=np.int32)
            idx = np.tile(np.arange(n, dtype=np.int32), rows)
            h.addRows(
                rows, np.full(rows, -highspy.kHighsInf), self.b, nnz, starts, idx, self.A.ravel()
            )
        self._cols = np.arange(n, dtype=np.int32)
        self._optimal = highspy.HighsModelStatus.kOptimal
        self._infeasible = highspy.HighsModelStatus.kInfeasible

    def max(self, c: np.ndarray) -> float:
        """A certified upper bound on ``max c' x`` (``-inf`` for a certified empty set)."""
        h = self.h
        h.changeColsCost(len(c), self._cols, -np.asarray(c, float))
        h.run()
        status = h.getModelStatus()
        if status == self._optimal:
            w = np.maximum(-np.asarray(h.getSolution().row_dual, float), 0.0)
            return _certified_max(c, self.A, self.b, self.lo, self.hi, w)
        if status == self._infeasible and self._empty():
            return -np.inf
        # no usable answer: the box alone bounds the set
        return float(np.maximum(c * self.lo, c * self.hi).sum())

    def _empty(self) -> bool:
        """Whether a Farkas certificate (multipliers ``w >= 0``) proves the set empty."""
        import highspy

        # min over the box of (A'w)'x > b'w for some w >= 0 proves it; find w with sum 1
        # maximising that margin: variables (w, p, q) >= 0, A'w = p - q,
        # minimise b'w - lo'p + hi'q (minus the margin)
        n, rows = len(self.lo), self.A.shape[0]
        if rows == 0:
            return bool(np.any(self.lo > self.hi))
        h = highspy.Highs()
        h.setOptionValue("output_flag", False)
        nv = rows + 2 * n
        h.addVars(nv, np.zeros(nv), np.full(nv, highspy.kHighsInf))
        h.changeColsCost(
            nv, np.arange(nv, dtype=np.int32), np.concatenate([self.b, -self.lo, self.hi])
        )
        E = np.vstack(
            [np.hstack([self.A.T, -np.eye(n), np.eye(n)]), np.r_[np.ones(rows), np.zeros(2 * n)]]
        )
        rhs = np.r_[np.zeros(n), 1.0]
        h.addRows(
            n + 1,
            rhs,
            rhs,
            E.size,
            np.arange(0, E.size, nv, dtype=np.int32),
            np.tile(np.arange(nv, dtype=np.int32), n + 1),
            E.ravel(),
        )
        h.run()
        if h.getModelStatus() != self._optimal:
            return False
        w = np.maximum(np.asarray(h.getSolution().col_value[:rows], float), 0.0)
        r = self.A.T @ w
        box_min = float(np.minimum(r * self.lo, r * self.hi).sum())
        bw = float(self.b @ w)
        return box_min > bw + 1e-9 * (1.0 + abs(bw))


def _certified_max(
    c: np.ndarray, A: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, w: np.ndarray
) -> float:
    """``b'w + max_{lo<=x<=hi} (c - A'w)'x``, an upper bound on ``c'x`` over ``{Ax <= b}``
    within the box for any ``w >= 0`` (``c'x = w'Ax + r'x <= w'b + r'x``), padded outward."""
    r = np.asarray(c, float) - A.T @ w
    value = float(b @ w) + float(np.maximum(r * lo, r * hi).sum())
    return value + PAD * (1.0 + abs(value))


class ReachTemplates:
    """Template polyhedra ``P_k`` (k = 0..N) of the trajectories with J <= ``J_max``.

    ``support[k]`` holds ``s_k(d)`` for the rows of :attr:`dirs`; ``ok[k, i]`` whether mode
    i's cell meets ``P_k`` (step 0: x0's mode only) and ``lo[k, i], hi[k, i]`` the bounding
    box of ``P_k`` within that cell. The same interface as
    :class:`~switched_marl.optimal.reach.ReachPolygons` for the relaxations
    (:meth:`active`, :meth:`mode_bounds`, :meth:`support_rows`, :meth:`add_cut`,
    :meth:`propagate`).
    """

    def __init__(self, system: SwitchedSystem, J_max: float = np.inf) -> None:
        """Step 0's set (the point x0 in its mode); later steps empty until :meth:`propagate`."""
        s = self.system = system
        self.modes = modes = modes_of(s)
        M, N, n, dt = len(modes), s.horizon, s.state_dim, s.dt
        self.J_max = float(J_max)
        facets = np.vstack([md.G for md in modes]) if modes else None
        self.dirs = D = template_directions_nd(n, facets)
        self._slo, self._shi = search_box(s)
        regs = [s.regions[md.region] for md in modes]
        ulo, uhi = np.asarray(s.u_low, float), np.asarray(s.u_high, float)
        self._img = [D @ (np.eye(n) + dt * np.asarray(r.A, float)) for r in regs]  # rows F'd
        self._shift = []
        for r in regs:
            w = D @ (dt * np.atleast_2d(np.asarray(r.B, float)))  # (L, m): Bd' d
            self._shift.append(
                D @ (dt * np.asarray(r.c, float)) + np.maximum(w * ulo, w * uhi).sum(1)
            )
        self._floor = _cost_floor(s) if np.isfinite(J_max) else None
        x0 = np.asarray(s.x0, float)
        q0 = int(s.region_of(x0[None])[0])
        cands = [j for j, md in enumerate(modes) if md.region == q0]
        i0 = cands[int(np.argmin([float(np.max(modes[j].G @ x0 - modes[j].h)) for j in cands]))]
        self.support = np.full((N + 1, len(D)), -np.inf)
        self.support[0] = D @ x0 + PAD * (1.0 + np.abs(D @ x0))
        self.ok = np.zeros((N + 1, M), dtype=bool)
        self.ok[0, i0] = True
        self.lo = np.zeros((N + 1, M, n))
        self.hi = np.zeros((N + 1, M, n))
        self.lo[0, i0], self.hi[0, i0] = x0, x0
        self.radius = np.full(N + 1, np.inf)
        self.min_norm = np.zeros(N + 1)
        self.min_norm[0] = float(np.linalg.norm(x0))
        self.cuts: list[list[tuple[np.ndarray, float]]] = [[] for _ in range(N + 1)]
        #: linear programs solved (propagation and mode refreshes)
        self.lps = 0

    def active(self, k: int, i: int) -> bool:
        """Whether mode i can be the mode of step k."""
        return bool(self.ok[k, i])

    def mode_bounds(self, k: int, i: int) -> tuple[np.ndarray, np.ndarray, float]:
        """``(lo, hi, scale)``: the box of step k's set in mode i and its magnitude."""
        lo, hi = self.lo[k, i], self.hi[k, i]
        return lo, hi, float(max(np.abs(lo).max(), np.abs(hi).max()))

    def support_rows(self, k: int, i: int, directions: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``(dirs, values)`` with ``d' x_k <= value`` on step k's set (finite rows only);
        ``directions`` is ignored (the template is fixed)."""
        sup = self.support[k]
        keep = np.isfinite(sup)
        return self.dirs[keep], sup[keep]

    def _lp(self, k: int, i: int) -> _PolyLP:
        """The linear program over ``P_k`` within mode i's cell."""
        md = self.modes[i]
        rows = [self.dirs, md.G]
        rhs = [self.support[k], md.h]
        if self.cuts[k]:
            rows.append(-np.array([g for g, _ in self.cuts[k]]))
            rhs.append(-np.array([v for _, v in self.cuts[k]]))
        return _PolyLP(np.vstack(rows), np.concatenate(rhs), self._slo, self._shi)

    def _axis_box(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The bounding box of ``P_k`` from its support in the axis directions (rows 0..2n-1)."""
        n = self.system.state_dim
        sup = self.support[k][: 2 * n].reshape(n, 2)
        return np.maximum(-sup[:, 1], self._slo), np.minimum(sup[:, 0], self._shi)

    def _refresh(self, k: int) -> None:
        """Mode activity and per-mode boxes of step k from its support and cuts."""
        n = self.system.state_dim
        eye = np.eye(n)
        for i in range(len(self.modes)):
            if np.all(self.support[k] == -np.inf):
                self.ok[k, i] = False
                continue
            md = self.modes[i]
            blo, bhi = self._axis_box(k)
            if np.any(np.minimum(md.G * blo, md.G * bhi).sum(axis=1) > md.h + 1e-12):
                self.ok[k, i] = False  # the cell misses the step's bounding box
                continue
            lp = self._lp(k, i)
            hi = np.array([lp.max(eye[e]) for e in range(n)])
            self.lps += n
            if np.any(hi == -np.inf):
                self.ok[k, i] = False
                continue
            lo = -np.array([lp.max(-eye[e]) for e in range(n)])
            self.lps += n
            if np.any(lo == np.inf) or np.any(lo > hi):
                self.ok[k, i] = False
                continue
            self.ok[k, i] = True
            self.lo[k, i], self.hi[k, i] = lo, hi
        sup = self.support[k]
        # |x| >= d'x >= -s(-d) for a unit d: the least norm over P_k, from below
        opp = -sup.reshape(-1, 2)[:, ::-1].reshape(-1)
        self.min_norm[k] = (
            max(0.0, float(np.max(opp)) * (1.0 - 1e-9)) if self.ok[k].any() else np.inf
        )

    def add_cut(self, k: int, g: np.ndarray, value: float) -> None:
        """Add ``g' x_k >= value`` for every trajectory with J <= J_max (caller's proof)."""
        self.cuts[k].append((np.asarray(g, float), float(value)))
        self._refresh(k)

    def propagate(self, start: int = 1, stop: int | None = None) -> None:
        """Recompute the sets of steps ``start .. stop - 1`` from step ``start - 1``."""
        s, dt = self.system, self.system.dt
        N = s.horizon
        stop = N + 1 if stop is None else min(stop, N + 1)
        M = len(self.modes)
        for k in range(max(start, 1), stop):
            sup = np.full(len(self.dirs), -np.inf)
            for i in range(M):
                if not self.ok[k - 1, i]:
                    continue
                lp = self._lp(k - 1, i)
                vals = np.array([lp.max(c) for c in self._img[i]])
                self.lps += len(vals)
                if np.any(vals == -np.inf):
                    continue  # the cell misses P_{k-1}
                sup = np.maximum(sup, vals + self._shift[i] + PAD * (1.0 + np.abs(vals)))
            if self._floor is not None and np.all(np.isfinite(sup)):
                lam, sigma, beta = self._floor
                past = 0.5 * dt * lam * float(np.sum(self.min_norm[:k] ** 2))
                rad = _disc_radius(
                    self.J_max - past, N - k, lam, sigma, dt, beta, self._slo, self._shi
                )
                self.radius[k] = rad
                if k < N:  # the ball bounds stage costs; x_N carries only the terminal cost
                    sup = np.minimum(sup, rad) if rad >= 0.0 else np.full_like(sup, -np.inf)
            self.support[k] = sup
            self._refresh(k)


def reachable_templates(system: SwitchedSystem, J_max: float = np.inf) -> ReachTemplates:
    """Template polyhedra of every step (see the module docstring); any state dimension."""
    reach = ReachTemplates(system, J_max)
    reach.propagate()
    return reach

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
:func:`~switched_marl.optimal.tighten.tightened_relaxation`) clips step k and is carried to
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

        keep = np.isfinite(b)  # a row with b = +inf constrains nothing
        self.void = bool(np.any(b == -np.inf))  # a row with b = -inf: empty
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
        if self.void:
            return -np.inf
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
        value = float(np.maximum(c * self.lo, c * self.hi).sum())
        return value + PAD * (1.0 + abs(value))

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
    """Per-mode template polyhedra ``P_{k,i}`` (k = 0..N) of the trajectories with J <= J_max.

    ``support[k, i]`` holds ``s_{k,i}(d)`` for the rows of :attr:`dirs` (``-inf``: mode i
    is not reachable at step k). Mode j's set at step k is the template hull of the images
    of every ``P_{k-1,i}`` under mode i's Euler map (controls in bounds) intersected with
    mode j's cell, the search box, the cost ball and step k's cuts: one linear program in
    ``(x_{k-1}, u_{k-1})`` per source mode, target mode and direction. The same interface
    as :class:`~switched_marl.optimal.reach.ReachPolygons` for the relaxations
    (:meth:`active`, :meth:`mode_bounds`, :meth:`support_rows`, :meth:`add_cut`,
    :meth:`propagate`).
    """

    def __init__(self, system: SwitchedSystem, J_max: float = np.inf) -> None:
        """Step 0's set (the point x0 in its mode); later steps empty until :meth:`propagate`."""
        s = self.system = system
        self.modes = modes = modes_of(s)
        M, N, n, dt = len(modes), s.horizon, s.state_dim, s.dt
        self.J_max = float(J_max)
        self.dirs = D = template_directions_nd(n, np.vstack([md.G for md in modes]))
        self._slo, self._shi = search_box(s)
        self._ulo, self._uhi = np.asarray(s.u_low, float), np.asarray(s.u_high, float)
        regs = [s.regions[md.region] for md in modes]
        # mode i's Euler map y = [F_i, Bd_i] (x, u) + c_i
        self._map = [
            np.hstack(
                [
                    np.eye(n) + dt * np.asarray(r.A, float),
                    dt * np.atleast_2d(np.asarray(r.B, float)),
                ]
            )
            for r in regs
        ]
        self._c = [dt * np.asarray(r.c, float) for r in regs]
        self._floor = _cost_floor(s) if np.isfinite(J_max) else None
        x0 = np.asarray(s.x0, float)
        q0 = int(s.region_of(x0[None])[0])
        cands = [j for j, md in enumerate(modes) if md.region == q0]
        i0 = cands[int(np.argmin([float(np.max(modes[j].G @ x0 - modes[j].h)) for j in cands]))]
        self.support = np.full((N + 1, M, len(D)), -np.inf)
        self.support[0, i0] = D @ x0 + PAD * (1.0 + np.abs(D @ x0))
        self.radius = np.full(N + 1, np.inf)
        self.min_norm = np.zeros(N + 1)
        self.min_norm[0] = float(np.linalg.norm(x0))
        self.cuts: list[list[tuple[np.ndarray, float]]] = [[] for _ in range(N + 1)]
        #: linear programs solved
        self.lps = 0

    @property
    def ok(self) -> np.ndarray:
        """``(N + 1, modes)``: whether mode i can be the mode of step k."""
        return np.isfinite(self.support[:, :, 0])

    def active(self, k: int, i: int) -> bool:
        """Whether mode i can be the mode of step k."""
        return bool(np.isfinite(self.support[k, i, 0]))

    def mode_bounds(self, k: int, i: int) -> tuple[np.ndarray, np.ndarray, float]:
        """``(lo, hi, scale)``: the box of step k's set in mode i and its magnitude."""
        n = self.system.state_dim
        ax = self.support[k, i, : 2 * n].reshape(n, 2)  # rows +e_a, -e_a
        lo = np.maximum(-ax[:, 1], self._slo)
        hi = np.minimum(ax[:, 0], self._shi)
        return lo, hi, float(max(np.abs(lo).max(), np.abs(hi).max()))

    def support_rows(self, k: int, i: int, directions: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``(dirs, values)`` with ``d' x_k <= value`` on mode i's set at step k; ``directions``
        is ignored (the template is fixed)."""
        return self.dirs, self.support[k, i]

    def _lp(self, k: int, i: int, j: int, rad: float) -> _PolyLP:
        """The program over ``(x_{k-1}, u_{k-1})`` of mode i's set at step k - 1 whose image
        lies in mode j's cell at step k (with that step's cuts and cost ball)."""
        n = self.system.state_dim
        T, c = self._map[i], self._c[i]
        md_i, md_j = self.modes[i], self.modes[j]
        rows = [np.hstack([self.dirs, np.zeros((len(self.dirs), T.shape[1] - n))])]
        rhs = [self.support[k - 1, i]]
        rows.append(np.hstack([md_i.G, np.zeros((len(md_i.G), T.shape[1] - n))]))
        rhs.append(md_i.h)
        for g, v in self.cuts[k - 1]:
            rows.append(np.r_[-g, np.zeros(T.shape[1] - n)][None])
            rhs.append(np.array([-v]))
        rows.append(md_j.G @ T)
        rhs.append(md_j.h - md_j.G @ c)
        for g, v in self.cuts[k]:
            rows.append(-(g @ T)[None])
            rhs.append(np.array([-v + g @ c]))
        eye = np.eye(n)
        rows += [eye @ T, -eye @ T]
        rhs += [self._shi - c, -(self._slo - c)]
        if np.isfinite(rad):
            rows.append(self.dirs @ T)
            rhs.append(np.full(len(self.dirs), rad) - self.dirs @ c)
        A, b = np.vstack(rows), np.concatenate(rhs)
        lo = np.concatenate([self._slo, self._ulo])
        hi = np.concatenate([self._shi, self._uhi])
        return _PolyLP(A, b, lo, hi)

    def _step(self, k: int) -> None:
        """Step k's per-mode supports from step k - 1's sets."""
        dt, N = self.system.dt, self.system.horizon
        M = len(self.modes)
        rad = np.inf
        if self._floor is not None:
            lam, sigma, beta = self._floor
            past = 0.5 * dt * lam * float(np.sum(self.min_norm[:k] ** 2))
            rad = _disc_radius(self.J_max - past, N - k, lam, sigma, dt, beta, self._slo, self._shi)
            self.radius[k] = rad
            if k == N:  # the ball bounds stage costs; x_N carries only the terminal cost
                rad = np.inf
        out = np.full((M, len(self.dirs)), -np.inf)
        if rad >= 0.0:
            for i in range(M):
                if not self.active(k - 1, i):
                    continue
                ilo, ihi, _ = self.mode_bounds(k - 1, i)
                T, c = self._map[i], self._c[i]
                # interval image of mode i's box, to skip targets it cannot meet
                mid = T @ np.concatenate([0.5 * (ilo + ihi), 0.5 * (self._ulo + self._uhi)]) + c
                half = np.abs(T) @ np.concatenate(
                    [0.5 * (ihi - ilo), 0.5 * (self._uhi - self._ulo)]
                )
                for j in range(M):
                    md = self.modes[j]
                    low = np.minimum(md.G * (mid - half), md.G * (mid + half)).sum(1)
                    if np.any(low > md.h + 1e-9 * (1.0 + np.abs(md.h))):
                        continue
                    lp = self._lp(k, i, j, rad)
                    first = lp.max(self.dirs[0] @ T)
                    self.lps += 1
                    if first == -np.inf:
                        continue  # no image of mode i lies in mode j's cell
                    vals = np.array([first] + [lp.max(d @ T) for d in self.dirs[1:]])
                    self.lps += len(vals) - 1
                    vals = vals + self.dirs @ c
                    out[j] = np.maximum(out[j], vals + PAD * (1.0 + np.abs(vals)))
        self.support[k] = out
        opp = -out[:, :].reshape(M, -1, 2)[:, :, ::-1].reshape(M, -1)  # -s(-d) at row d
        live = np.isfinite(out[:, 0])
        # |x| >= d'x >= -s(-d) for a unit d: the least norm over the step's sets, from below
        self.min_norm[k] = (
            max(0.0, float(np.min(np.max(opp[live], axis=1))) * (1.0 - 1e-9))
            if live.any()
            else np.inf
        )

    def add_cut(self, k: int, g: np.ndarray, value: float) -> None:
        """Add ``g' x_k >= value`` for every trajectory with J <= J_max (caller's proof)."""
        self.cuts[k].append((np.asarray(g, float), float(value)))
        if k >= 1:
            self._step(k)

    def propagate(self, start: int = 1, stop: int | None = None) -> None:
        """Recompute the sets of steps ``start .. stop - 1`` from step ``start - 1``."""
        N = self.system.horizon
        stop = N + 1 if stop is None else min(stop, N + 1)
        for k in range(max(start, 1), stop):
            self._step(k)


def reachable_templates(system: SwitchedSystem, J_max: float = np.inf) -> ReachTemplates:
    """Per-mode template polyhedra of every step (see the module docstring); any dimension."""
    reach = ReachTemplates(system, J_max)
    reach.propagate()
    return reach

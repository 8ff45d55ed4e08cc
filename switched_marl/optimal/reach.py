"""Per-step, per-mode reachable polygons of a planar switched system (bound tightening).

For a card with a 2-D state, :func:`reachable_polygons` over-approximates, for every step
k and mode i, the set of states ``x_k`` in mode i's cell that a trajectory from ``x0`` with
controls in bounds can reach, optionally restricted to trajectories whose cost J is at most
an incumbent value ``J_max`` (only those can improve on the incumbent, so a lower bound over
them, taken together with the incumbent, bounds the whole problem).

Propagation (exact polygon arithmetic, outward-padded): the image of the polygon
``P_{k,i}`` under mode i's Euler map is ``F_i P + c_i + Bd_i U`` (the Minkowski sum with the
control box's image); the images of all modes are hulled, clipped by the search box and the
cost disc below, and then by every cell, giving ``P_{k+1,j}``. Only the hull of the union is
kept per cell (a convex over-approximation).

Cost disc: every stage cost is at least ``dt/2 lam |x|^2`` (``lam`` the least eigenvalue of
the modes' Q, R and the terminal weight PSD), and a state of norm r at step k has norm at
least ``r_j`` at step j > k (``r_{j+1} = max(sigma r_j - dt beta, 0)``, ``sigma`` the least
singular value of ``I + dt A_i`` and ``beta`` the largest ``|B_i u| + |c_i|``) and at step
j < k at least the least norm ``m_j`` of step j's reachable set. A trajectory with J <= J_max
therefore has ``|x_k| <= rho_k`` where ``dt/2 lam (sum_{j<k} m_j^2 + sum_{j>=k} r_j^2(rho_k))
= J_max``; the disc is over-approximated by a circumscribed regular polygon.

The relaxation uses these polygons as per-mode constraints (support values in fixed
directions), and modes whose polygon is empty at a step are excluded there.

Cuts (:meth:`ReachPolygons.add_cut`): a halfspace ``g' x_k >= v`` that every trajectory
with J <= J_max satisfies (the caller's proof, e.g. optimisation-based bound tightening
over the relaxation with the cost capped at J_max) clips every mode's set at step k (a
mode whose set empties is excluded there), and :meth:`ReachPolygons.propagate` carries it
to the later steps. Each set stays an over-approximation of the states of the trajectories
with J <= J_max.
"""

from __future__ import annotations

import numpy as np

from switched_marl.optimal.model import modes_of, search_box
from switched_marl.systems import SwitchedSystem

__all__ = ["ReachPolygons", "reachable_polygons", "template_directions"]

#: outward padding of every support value (absorbs floating-point error of the arithmetic)
PAD = 1e-9


def template_directions(count: int = 16) -> np.ndarray:
    """``count`` unit directions evenly spaced on the circle, shape ``(count, 2)``."""
    th = 2.0 * np.pi * np.arange(count) / count
    return np.stack([np.cos(th), np.sin(th)], axis=1)


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull vertices (counter-clockwise, Andrew's monotone chain; degenerate ok)."""
    pts = np.unique(np.round(points, 15), axis=0)
    if len(pts) <= 2:
        return pts
    if len(pts) >= 8:  # Qhull (2-D vertices come counter-clockwise); degenerate: below
        from scipy.spatial import ConvexHull, QhullError

        try:
            return pts[ConvexHull(pts).vertices]
        except QhullError:
            pass
    order = np.lexsort((pts[:, 1], pts[:, 0]))
    pts = pts[order]

    def cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
        return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))

    lower: list[np.ndarray] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0.0:
            lower.pop()
        lower.append(p)
    upper: list[np.ndarray] = []
    for p in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0.0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def _clip(poly: np.ndarray, a: np.ndarray, b: float) -> np.ndarray:
    """``poly`` (convex, vertices in order) intersected with ``{x : a.x <= b}``."""
    if len(poly) == 0:
        return poly
    val = poly @ a - b
    tol = PAD * (1.0 + abs(b))
    if np.all(val <= tol):
        return poly
    if np.all(val > tol):
        return poly[:0]
    if len(poly) == 1:
        return poly
    out: list[np.ndarray] = []
    n = len(poly)
    for j in range(n):
        p, q = poly[j], poly[(j + 1) % n]
        vp, vq = val[j], val[(j + 1) % n]
        if vp <= tol:
            out.append(p)
        if (vp <= tol) != (vq <= tol) and vp != vq:
            t = vp / (vp - vq)
            out.append(p + t * (q - p))
    return np.array(out) if out else poly[:0]


def _clip_all(poly: np.ndarray, G: np.ndarray, h: np.ndarray) -> np.ndarray:
    for a, b in zip(G, h, strict=True):
        poly = _clip(poly, a, float(b))
        if len(poly) == 0:
            break
    return poly


class ReachPolygons:
    """Reachable polygons: ``polys[k][i]`` the vertices of step k's set in mode i (k = 0..N).

    ``radius[k]`` is the cost disc's radius at step k (``inf`` without ``J_max``). The sets
    over-approximate the states of the trajectories with J <= ``J_max`` (the cuts of
    :meth:`add_cut` must hold for every such trajectory: the caller's proof). :meth:`propagate`
    recomputes a window of steps from the step before it; the steps after the window keep
    their earlier (larger, hence still valid) sets until they are propagated again.
    """

    def __init__(self, system: SwitchedSystem, J_max: float = np.inf, disc_sides: int = 64) -> None:
        """Step 0's set (the point x0 in its mode) and empty later sets (run :meth:`propagate`)."""
        s = self.system = system
        if s.state_dim != 2:
            raise ValueError(f"{s.id}: reachable polygons need a 2-D state, got {s.state_dim}")
        self.modes = modes = modes_of(s)
        M, N, dt = len(modes), s.horizon, s.dt
        self.J_max = float(J_max)
        slo, shi = self._slo, self._shi = search_box(s)
        self._box_G = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
        self._box_h = np.array([shi[0], shi[1], -slo[0], -slo[1]])
        regs = [s.regions[md.region] for md in modes]
        self._F = [np.eye(2) + dt * np.asarray(r.A, float) for r in regs]
        self._c = [dt * np.asarray(r.c, float) for r in regs]
        # control images: the vertices of Bd_i U (U a box in R^m)
        ulo, uhi = np.asarray(s.u_low, float), np.asarray(s.u_high, float)
        m = s.control_dim
        corners = np.array(np.meshgrid(*[[ulo[e], uhi[e]] for e in range(m)])).reshape(m, -1).T
        self._U = [corners @ (dt * np.atleast_2d(np.asarray(r.B, float))).T for r in regs]
        self._floor = _cost_floor(s) if np.isfinite(J_max) else None
        self._disc_sides = disc_sides
        self._disc_dirs = template_directions(disc_sides)
        self._disc_scale = 1.0 / np.cos(np.pi / disc_sides)  # circumscribed polygon
        x0 = np.asarray(s.x0, float)
        # step 0: the mode of x0 only (the region rule), the point itself
        q0 = int(s.region_of(x0[None])[0])
        cands = [j for j, md in enumerate(modes) if md.region == q0]
        viol = [float(np.max(modes[j].G @ x0 - modes[j].h)) for j in cands]
        i0 = cands[int(np.argmin(viol))]
        empty = np.zeros((0, 2))
        self.polys: list[list[np.ndarray]] = [
            [x0[None].copy() if i == i0 else empty for i in range(M)]
        ]
        self.polys += [[empty for _ in range(M)] for _ in range(N)]
        self.radius = np.full(N + 1, np.inf)
        self.min_norm = np.zeros(N + 1)  # 0 is a valid (weakest) lower bound
        self.min_norm[0] = float(np.linalg.norm(x0))
        self.cuts: list[list[tuple[np.ndarray, float]]] = [[] for _ in range(N + 1)]

    def active(self, k: int, i: int) -> bool:
        """Whether mode i can be the mode of step k."""
        return len(self.polys[k][i]) > 0

    def supports(self, k: int, i: int, dirs: np.ndarray) -> np.ndarray:
        """Support values of ``polys[k][i]`` in ``dirs`` (padded outward)."""
        v = self.polys[k][i] @ dirs.T
        s = v.max(axis=0)
        return s + PAD * (1.0 + np.abs(s))

    def mode_bounds(self, k: int, i: int) -> tuple[np.ndarray, np.ndarray, float]:
        """``(lo, hi, scale)``: the bounding box of ``polys[k][i]`` and its magnitude."""
        poly = self.polys[k][i]
        return poly.min(axis=0), poly.max(axis=0), float(np.abs(poly).max())

    def support_rows(self, k: int, i: int, directions: int = 16) -> tuple[np.ndarray, np.ndarray]:
        """``(dirs, values)``: ``directions`` template directions and the padded supports."""
        dirs = template_directions(directions)
        return dirs, self.supports(k, i, dirs)

    def add_cut(self, k: int, g: np.ndarray, value: float) -> None:
        """Add ``g' x_k >= value`` for every trajectory with J <= J_max (caller's proof)."""
        self.cuts[k].append((np.asarray(g, float), float(value)))
        cut_G = -np.asarray(g, float)[None]
        cut_h = np.array([-float(value)])
        self.polys[k] = [_clip_all(p, cut_G, cut_h) if len(p) else p for p in self.polys[k]]

    def propagate(self, start: int = 1, stop: int | None = None) -> None:
        """Recompute the sets of steps ``start .. stop - 1`` from step ``start - 1``."""
        s, dt = self.system, self.system.dt
        N = s.horizon
        stop = N + 1 if stop is None else min(stop, N + 1)
        M = len(self.modes)
        for k in range(max(start, 1), stop):
            prev = self.polys[k - 1]
            pts = [
                (prev[i] @ self._F[i].T + self._c[i])[:, None, :] + self._U[i][None, :, :]
                for i in range(M)
                if len(prev[i])
            ]
            if not pts:
                self.polys[k] = [np.zeros((0, 2)) for _ in range(M)]
                self.min_norm[k] = np.inf
                continue
            images = [_clip_all(_hull(p.reshape(-1, 2)), self._box_G, self._box_h) for p in pts]
            if self.cuts[k]:
                cut_G = -np.array([g for g, _ in self.cuts[k]])
                cut_h = -np.array([v for _, v in self.cuts[k]])
                images = [_clip_all(im, cut_G, cut_h) for im in images]
            if self._floor is not None:
                lam, sigma, beta = self._floor
                past = 0.5 * dt * lam * float(np.sum(self.min_norm[:k] ** 2))
                budget = self.J_max - past
                rad = _disc_radius(budget, N - k, lam, sigma, dt, beta, self._slo, self._shi)
                self.radius[k] = rad
                if k < N:  # the disc is stage cost; x_N carries only the terminal cost
                    disc_h = np.full(self._disc_sides, rad * self._disc_scale)
                    images = [
                        _clip_all(im, self._disc_dirs, disc_h) if rad >= 0.0 else im[:0]
                        for im in images
                    ]
            # clip every source's image by every cell first, then hull per cell
            step = []
            for md in self.modes:
                parts = [_clip_all(im, md.G, md.h) for im in images if len(im)]
                parts = [p for p in parts if len(p)]
                if not parts:
                    step.append(np.zeros((0, 2)))
                else:
                    step.append(_hull(np.concatenate(parts)))
            union = [p for p in step if len(p)]
            hull = _hull(np.concatenate(union)) if union else np.zeros((0, 2))
            self.polys[k] = step
            self.min_norm[k] = _min_norm(hull)


def _cost_floor(system: SwitchedSystem) -> tuple[float, float, float] | None:
    """``(lam, sigma, beta)`` of the cost disc, or ``None`` when no disc bound holds."""
    s = system
    n, dt = s.state_dim, s.dt
    lam, sigma, beta = np.inf, np.inf, 0.0
    u_abs = np.maximum(np.abs(np.asarray(s.u_low, float)), np.abs(np.asarray(s.u_high, float)))
    if not np.all(np.isfinite(u_abs)):
        return None
    for reg in s.regions:
        Q, R = np.asarray(reg.Q, float), np.asarray(reg.R, float)
        lam = min(lam, float(np.linalg.eigvalsh(0.5 * (Q + Q.T)).min()))
        if float(np.linalg.eigvalsh(0.5 * (R + R.T)).min()) < 0.0:
            return None
        F = np.eye(n) + dt * np.asarray(reg.A, float)
        sigma = min(sigma, float(np.linalg.svd(F, compute_uv=False).min()))
        bnorm = float(np.linalg.norm(np.atleast_2d(np.asarray(reg.B, float)), 2))
        beta = max(beta, bnorm * float(np.linalg.norm(u_abs)) + float(np.linalg.norm(reg.c)))
    if s.terminal_P is not None:
        P = np.asarray(s.terminal_P, float)
        if float(np.linalg.eigvalsh(0.5 * (P + P.T)).min()) < 0.0:
            return None
    if lam <= 0.0:
        return None
    return lam, sigma, beta


def _tail_sum(r: float, steps: int, sigma: float, step: float) -> float:
    """``sum_{j=0}^{steps-1} r_j^2`` with ``r_0 = r``, ``r_{j+1} = max(sigma r_j - step, 0)``."""
    total = 0.0
    for _ in range(steps):
        if r <= 0.0:
            break
        total += r * r
        r = sigma * r - step
    return total


def reachable_polygons(
    system: SwitchedSystem, J_max: float = np.inf, disc_sides: int = 64
) -> ReachPolygons:
    """Per-step, per-mode reachable polygons (see the module docstring); 2-D states only."""
    reach = ReachPolygons(system, J_max, disc_sides)
    reach.propagate()
    return reach


def _disc_radius(
    budget: float,
    steps: int,
    lam: float,
    sigma: float,
    dt: float,
    beta: float,
    slo: np.ndarray,
    shi: np.ndarray,
) -> float:
    """Largest |x_k| compatible with the remaining cost budget (``-1`` when it is negative)."""
    if budget < 0.0:
        return -1.0
    hi_r = float(np.linalg.norm(np.maximum(np.abs(slo), np.abs(shi))))
    lo_r = 0.0
    if 0.5 * dt * lam * _tail_sum(hi_r, steps, sigma, dt * beta) <= budget:
        return hi_r * (1.0 + 1e-9) + PAD
    for _ in range(60):
        mid = 0.5 * (lo_r + hi_r)
        if 0.5 * dt * lam * _tail_sum(mid, steps, sigma, dt * beta) <= budget:
            lo_r = mid
        else:
            hi_r = mid
    return hi_r * (1.0 + 1e-9) + PAD


def _min_norm(poly: np.ndarray) -> float:
    """Least Euclidean norm over the convex polygon (vertices in order); ``inf`` if empty."""
    if len(poly) == 0:
        return np.inf
    if len(poly) >= 3:
        n = len(poly)
        inside = True
        sign = 0.0
        for j in range(n):
            p, q = poly[j], poly[(j + 1) % n]
            cr = (q[0] - p[0]) * (-p[1]) - (q[1] - p[1]) * (-p[0])
            if abs(cr) < 1e-15:
                continue
            if sign == 0.0:
                sign = np.sign(cr)
            elif np.sign(cr) != sign:
                inside = False
                break
        if inside:
            return 0.0
    best = float(np.min(np.linalg.norm(poly, axis=1)))
    n = len(poly)
    for j in range(n if n > 1 else 0):
        p, q = poly[j], poly[(j + 1) % n]
        d = q - p
        dd = float(d @ d)
        if dd <= 0.0:
            continue
        t = min(max(-float(p @ d) / dd, 0.0), 1.0)
        best = min(best, float(np.linalg.norm(p + t * d)))
    # a point of the polygon is at least this far; shave a little for rounding
    return max(best * (1.0 - 1e-9) - PAD, 0.0)

"""The transition (mode-pair) relaxation: a root bound that couples consecutive modes.

The hull relaxation (:mod:`~switched_marl.optimal.hull`) is the convex hull of each step's
disjunction alone: a state may be split into a point of one cell moved by its mode and a
point of another cell moved by its, with nothing asking that the moved parts land where
the next step's copies are. Here every copy belongs to a *transition* (mode i at step k,
mode j at step k + 1): its state lies in cell i, its image in cell j, and the images of
the transitions into mode j equal the states of the transitions out of mode j (one
vector equality per step and mode). With the weights integral it is exactly the switched
problem (over closed cells); relaxed, its optimum is a lower bound on J at least as high
as the hull relaxation's (each transition copy is a hull copy with one more constraint).

Used to measure how much of a card's gap the mode coupling closes
(:func:`transition_root_bound`); it is not (yet) the branch and bound's relaxation.
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp

from switched_marl.optimal.hull import _Triplets
from switched_marl.optimal.model import modes_of, reachable_boxes
from switched_marl.optimal.qp import QPResult, _gap_slack, _settings
from switched_marl.systems import SwitchedSystem

__all__ = ["transition_root_bound"]


def _misses(G: np.ndarray, h: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    return bool(np.any(np.minimum(G * lo, G * hi).sum(axis=1) > h + 1e-12))


class _Transitions:
    """Assembly of the transition relaxation (rows by kind; see the module docstring)."""

    def __init__(self, system: SwitchedSystem) -> None:
        s = self.s = system
        self.modes = modes = modes_of(s)
        M, n, m, N, dt = len(modes), s.state_dim, s.control_dim, s.horizon, s.dt
        self.n, self.m, self.N, self.dt = n, m, N, dt
        self.boxes = reachable_boxes(s)
        self.x0 = x0 = np.asarray(s.x0, float)
        q0 = int(s.region_of(x0[None])[0])
        cands = [j for j, md in enumerate(modes) if md.region == q0]
        self.i0 = cands[
            int(np.argmin([float(np.max(modes[j].G @ x0 - modes[j].h)) for j in cands]))
        ]
        alive = np.array(
            [[not _misses(md.G, md.h, *self.boxes[k]) for md in modes] for k in range(N)],
            dtype=bool,
        )
        alive[0] = False
        alive[0, self.i0] = True
        regs = [s.regions[md.region] for md in modes]
        self.F = [np.eye(n) + dt * np.asarray(r.A, float) for r in regs]
        self.Bd = [dt * np.atleast_2d(np.asarray(r.B, float)) for r in regs]
        self.c = [dt * np.asarray(r.c, float) for r in regs]
        self.factors = []
        for r in regs:
            W = np.zeros((n + m, n + m))
            W[:n, :n], W[n:, n:] = r.Q, r.R
            ev, V = np.linalg.eigh(0.5 * (W + W.T))
            self.factors.append(np.sqrt(np.clip(ev, 0.0, None))[:, None] * V.T)
        self.edges: list[tuple[int, int, int]] = []  # (k, i, j), j = -1 at the last step
        for k in range(N):
            for i in range(M):
                if alive[k, i]:
                    nxt = [-1] if k == N - 1 else [j for j in range(M) if alive[k + 1, j]]
                    self.edges += [(k, i, j) for j in nxt]
        self.w = n + m + 2  # x, u, mu, t per transition
        self.nv = len(self.edges) * self.w + n  # + x_N
        self.eq, self.ineq, self.soc = _Triplets(), _Triplets(), _Triplets()
        self.b_eq: list[float] = []
        self.h_in: list[float] = []
        self.q = np.zeros(self.nv)

    def _image_terms(self, r: int, e: int, a: int, sign: float) -> None:
        """Add ``sign`` times row a of transition e's image ``F x + Bd u + c mu`` to row r."""
        _, i, _ = self.edges[e]
        base, n, m = e * self.w, self.n, self.m
        for bb in range(n):
            self.eq.add(r, base + bb, sign * self.F[i][a, bb])
        for bb in range(m):
            self.eq.add(r, base + n + bb, sign * self.Bd[i][a, bb])
        self.eq.add(r, base + n + m, sign * self.c[i][a])

    def _leq(self, terms: list[tuple[int, float]]) -> None:
        """One row ``sum coef * var <= 0``."""
        r = self.ineq.new_row()
        for col, val in terms:
            self.ineq.add(r, col, val)
        self.h_in.append(0.0)

    def copy_rows(self, e: int) -> None:
        """Transition e's own rows: cells, boxes, weight >= 0 (the coupling rows make each
        step's weights sum to 1), perspective cost."""
        k, i, j = self.edges[e]
        n, m, base = self.n, self.m, e * self.w
        mu, tcol = base + n + m, base + n + m + 1
        md = self.modes[i]
        for gr, hr in zip(md.G, md.h, strict=True):  # x in cell i
            self._leq([(base + a, gr[a]) for a in range(n)] + [(mu, -hr)])
        if j >= 0:  # image in cell j: G_j (F x + Bd u + c mu) <= h_j mu
            mj = self.modes[j]
            GF, GB, Gc = mj.G @ self.F[i], mj.G @ self.Bd[i], mj.G @ self.c[i]
            for row in range(len(mj.h)):
                self._leq(
                    [(base + a, GF[row, a]) for a in range(n)]
                    + [(base + n + a, GB[row, a]) for a in range(m)]
                    + [(mu, Gc[row] - mj.h[row])]
                )
        lo, hi = (self.x0, self.x0) if k == 0 else self.boxes[k]
        box_lo = np.concatenate([lo, self.s.u_low])
        box_hi = np.concatenate([hi, self.s.u_high])
        for a in range(n + m):
            self._leq([(base + a, 1.0), (mu, -box_hi[a])])
            self._leq([(base + a, -1.0), (mu, box_lo[a])])
        self._leq([(mu, -1.0)])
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

    def coupling_rows(self) -> None:
        """Step 0 sums to x0; per step and mode, images in = states out; x_N the last image."""
        n, m, N, w = self.n, self.m, self.N, self.w
        into: dict[tuple[int, int], list[int]] = {}
        out_of: dict[tuple[int, int], list[int]] = {}
        for e, (k, i, j) in enumerate(self.edges):
            out_of.setdefault((k, i), []).append(e)
            if j >= 0:
                into.setdefault((k + 1, j), []).append(e)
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
            for j in range(len(self.modes)):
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
        last = [e for e, (k, _, _) in enumerate(self.edges) if k == N - 1]
        for a in range(n):
            r = self.eq.new_row()
            self.eq.add(r, xN + a, 1.0)
            for e in last:
                self._image_terms(r, e, a, -1.0)
            self.b_eq.append(0.0)

    def solve(self) -> QPResult:
        """Assemble and solve with Clarabel."""
        import clarabel

        for e in range(len(self.edges)):
            self.copy_rows(e)
        self.coupling_rows()
        nv, n, s = self.nv, self.n, self.s
        P = sp.csc_matrix((nv, nv))
        if s.terminal_P is not None:
            xN = len(self.edges) * self.w
            Pt = sp.lil_matrix((nv, nv))
            Pt[xN : xN + n, xN : xN + n] = np.asarray(s.terminal_P, float)
            P = sp.triu(sp.csc_matrix(Pt), format="csc")
        A = sp.vstack([self.eq.matrix(nv), self.ineq.matrix(nv), self.soc.matrix(nv)], format="csc")
        b = np.concatenate([self.b_eq, self.h_in, np.zeros(self.soc.rows)])
        cones = [
            clarabel.ZeroConeT(self.eq.rows),
            clarabel.NonnegativeConeT(self.ineq.rows),
            *[clarabel.SecondOrderConeT(self.w)] * len(self.edges),
        ]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = clarabel.DefaultSolver(P, self.q, A, b, cones, _settings()).solve()
        status = str(res.status)
        if status != "Solved":
            # not certified: the primal objective, for measurement only (lower = -inf)
            return QPResult(False, float(res.obj_val), -np.inf, status=status)
        J = float(res.obj_val)
        lower = min(J, float(getattr(res, "obj_val_dual", J))) - _gap_slack(J)
        return QPResult(True, J, lower, status=status)


def transition_root_bound(system: SwitchedSystem) -> QPResult:
    """Solve the transition relaxation of ``system`` (step 0's mode fixed by x0).

    Variables per transition (k, i, j): ``x``, ``u``, weight ``mu`` and cost epigraph
    ``t``; step N - 1's copies have no successor cell. ``lower`` is the certified bound
    (``-inf`` with ``ok = False`` when Clarabel does not end ``Solved``; ``J`` is then its
    primal objective, for measurement only).
    """
    return _Transitions(system).solve()

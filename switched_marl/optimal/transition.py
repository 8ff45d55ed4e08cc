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


def transition_root_bound(system: SwitchedSystem) -> QPResult:
    """Solve the transition relaxation of ``system`` (step 0's mode fixed by x0).

    Variables per transition (k, i, j): ``x``, ``u``, weight ``mu`` and cost epigraph
    ``t``; step N - 1's copies have no successor cell. ``lower`` is the certified bound.
    """
    import clarabel

    s = system
    modes = modes_of(s)
    M, n, m, N, dt = len(modes), s.state_dim, s.control_dim, s.horizon, s.dt
    boxes = reachable_boxes(s)
    x0 = np.asarray(s.x0, float)
    q0 = int(s.region_of(x0[None])[0])
    cands = [j for j, md in enumerate(modes) if md.region == q0]
    i0 = cands[int(np.argmin([float(np.max(modes[j].G @ x0 - modes[j].h)) for j in cands]))]
    alive = np.array(
        [[not _misses(md.G, md.h, *boxes[k]) for md in modes] for k in range(N)], dtype=bool
    )
    alive[0] = False
    alive[0, i0] = True
    regs = [s.regions[md.region] for md in modes]
    F = [np.eye(n) + dt * np.asarray(r.A, float) for r in regs]
    Bd = [dt * np.atleast_2d(np.asarray(r.B, float)) for r in regs]
    c = [dt * np.asarray(r.c, float) for r in regs]
    edges = []  # (k, i, j), j = -1 at the last step
    for k in range(N):
        for i in range(M):
            if not alive[k, i]:
                continue
            if k == N - 1:
                edges.append((k, i, -1))
            else:
                edges += [(k, i, j) for j in range(M) if alive[k + 1, j]]
    w = n + m + 2
    ne = len(edges)
    nv = ne * w + n  # + x_N
    xN = ne * w
    factors = []
    for r in regs:
        W = np.zeros((n + m, n + m))
        W[:n, :n], W[n:, n:] = r.Q, r.R
        ev, V = np.linalg.eigh(0.5 * (W + W.T))
        factors.append(np.sqrt(np.clip(ev, 0.0, None))[:, None] * V.T)
    eq, ineq, soc = _Triplets(), _Triplets(), _Triplets()
    b_eq: list[float] = []
    h_in: list[float] = []
    q = np.zeros(nv)
    into: dict[tuple[int, int], list[int]] = {}
    out_of: dict[tuple[int, int], list[int]] = {}
    for e, (k, i, j) in enumerate(edges):
        out_of.setdefault((k, i), []).append(e)
        if j >= 0:
            into.setdefault((k + 1, j), []).append(e)
        base = e * w
        mu = base + n + m
        lo, hi = boxes[k]
        md = modes[i]
        for gr, hr in zip(md.G, md.h, strict=True):  # x in cell i
            r = ineq.new_row()
            for a in range(n):
                ineq.add(r, base + a, gr[a])
            ineq.add(r, mu, -hr)
            h_in.append(0.0)
        if j >= 0:  # image in cell j: G_j (F x + Bd u + c mu) <= h_j mu
            mj = modes[j]
            GF, GB, Gc = mj.G @ F[i], mj.G @ Bd[i], mj.G @ c[i]
            for row in range(len(mj.h)):
                r = ineq.new_row()
                for a in range(n):
                    ineq.add(r, base + a, GF[row, a])
                for a in range(m):
                    ineq.add(r, base + n + a, GB[row, a])
                ineq.add(r, mu, Gc[row] - mj.h[row])
                h_in.append(0.0)
        box_lo = np.concatenate([x0 if k == 0 else lo, s.u_low])
        box_hi = np.concatenate([x0 if k == 0 else hi, s.u_high])
        for a in range(n + m):
            r = ineq.new_row()
            ineq.add(r, base + a, 1.0)
            ineq.add(r, mu, -box_hi[a])
            h_in.append(0.0)
            r = ineq.new_row()
            ineq.add(r, base + a, -1.0)
            ineq.add(r, mu, box_lo[a])
            h_in.append(0.0)
        r = ineq.new_row()  # mu in [0, 1]
        ineq.add(r, mu, -1.0)
        h_in.append(0.0)
        tcol = base + n + m + 1
        q[tcol] = dt
        c2 = 1.0 / np.sqrt(2.0)
        r = soc.new_row()
        soc.add(r, tcol, -c2)
        soc.add(r, mu, -c2)
        r = soc.new_row()
        soc.add(r, tcol, -c2)
        soc.add(r, mu, c2)
        L = factors[i]
        for a in range(n + m):
            r = soc.new_row()
            for b_ in range(n + m):
                soc.add(r, base + b_, -L[a, b_])
    # step 0: the copies sum to x0 with weights summing to 1
    e0 = out_of[(0, i0)]
    for a in range(n):
        r = eq.new_row()
        for e in e0:
            eq.add(r, e * w + a, 1.0)
        b_eq.append(x0[a])
    r = eq.new_row()
    for e in e0:
        eq.add(r, e * w + n + m, 1.0)
    b_eq.append(1.0)
    # per step and mode: images of the transitions into j = states of those out of j
    for k in range(1, N):
        for j in range(M):
            ins, outs = into.get((k, j), []), out_of.get((k, j), [])
            if not ins and not outs:
                continue
            for a in range(n):
                r = eq.new_row()
                for e in ins:
                    _, i, _ = edges[e]
                    base = e * w
                    for bb in range(n):
                        eq.add(r, base + bb, F[i][a, bb])
                    for bb in range(m):
                        eq.add(r, base + n + bb, Bd[i][a, bb])
                    eq.add(r, base + n + m, c[i][a])
                for e in outs:
                    eq.add(r, e * w + a, -1.0)
                b_eq.append(0.0)
            r = eq.new_row()
            for e in ins:
                eq.add(r, e * w + n + m, 1.0)
            for e in outs:
                eq.add(r, e * w + n + m, -1.0)
            b_eq.append(0.0)
    # x_N: the images of the last step's copies
    last = [e for e, (k, _, _) in enumerate(edges) if k == N - 1]
    for a in range(n):
        r = eq.new_row()
        eq.add(r, xN + a, 1.0)
        for e in last:
            _, i, _ = edges[e]
            base = e * w
            for bb in range(n):
                eq.add(r, base + bb, -F[i][a, bb])
            for bb in range(m):
                eq.add(r, base + n + bb, -Bd[i][a, bb])
            eq.add(r, base + n + m, -c[i][a])
        b_eq.append(0.0)
    P = sp.csc_matrix((nv, nv))
    if s.terminal_P is not None:
        Pt = sp.lil_matrix((nv, nv))
        Pt[xN : xN + n, xN : xN + n] = np.asarray(s.terminal_P, float)
        P = sp.triu(sp.csc_matrix(Pt), format="csc")
    A = sp.vstack([eq.matrix(nv), ineq.matrix(nv), soc.matrix(nv)], format="csc")
    b = np.concatenate([b_eq, h_in, np.zeros(soc.rows)])
    cones = [
        clarabel.ZeroConeT(eq.rows),
        clarabel.NonnegativeConeT(ineq.rows),
        *[clarabel.SecondOrderConeT(n + m + 2)] * ne,
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = clarabel.DefaultSolver(P, q, A, b, cones, _settings()).solve()
    status = str(res.status)
    if status != "Solved":
        # not certified: the primal objective, for measurement only (lower = -inf)
        return QPResult(False, float(res.obj_val), -np.inf, status=status)
    J = float(res.obj_val)
    lower = min(J, float(getattr(res, "obj_val_dual", J))) - _gap_slack(J)
    return QPResult(True, J, lower, status=status)

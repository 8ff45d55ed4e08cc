"""A lower bound from an inexact conic solve: the Lagrangian bound of its dual iterate
made dual-feasible, minimised over a box that contains the feasible set (issue 21: a node
relaxation that Clarabel ends without ``Solved`` still bounds its subtree)."""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

__all__ = ["lagrangian_lower_bound"]


def lagrangian_lower_bound(
    z: Any,
    P: sp.csc_matrix,
    q: np.ndarray,
    A: sp.csc_matrix,
    b: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    cones: tuple[int, int, int, int],
) -> float:
    """A lower bound of ``min 1/2 x'Px + q'x`` s.t. ``b - A x`` in the cones, valid for any
    ``z`` (no rounding slack; -inf when it cannot be bounded).

    ``cones = (n_eq, n_nonneg, n_soc, soc_dim)``: zero, nonnegative and second-order rows in
    that order. For ``z`` in the dual cone and any feasible ``x`` (``s = b - A x`` in the cone,
    so ``z's >= 0``), ``f(x) >= 1/2 x'Px + (q + A'z)'x - b'z``. ``z`` is projected onto the
    cone (the cones are self-dual), and the right-hand side is minimised over the box
    ``[lo, hi]`` (which must contain the feasible set), in closed form on the block where
    ``P`` is definite (``1/2 x'Px >= 0`` elsewhere, ``P`` being positive semidefinite).
    """
    n_eq, n_nn, n_soc, soc_dim = cones
    z = np.asarray(z, float)
    if z.shape != b.shape or not np.all(np.isfinite(z)):
        return -np.inf
    z = z.copy()
    nn = slice(n_eq, n_eq + n_nn)
    z[nn] = np.maximum(z[nn], 0.0)
    socs = z[n_eq + n_nn :].reshape(n_soc, soc_dim)
    z[n_eq + n_nn :] = _project_soc(socs).reshape(-1)
    r = q + A.T @ z
    quad = np.zeros(len(r), dtype=bool)
    value = -float(b @ z)
    Pf = sp.triu(P, format="csc")
    Pf = (Pf + Pf.T - sp.diags(Pf.diagonal())).toarray() if P.nnz else None
    if Pf is not None:
        cols = np.flatnonzero(np.abs(Pf).sum(axis=0) > 0.0)
        blk = Pf[np.ix_(cols, cols)]
        if np.linalg.eigvalsh(blk).min() > 1e-12 * max(1.0, np.abs(blk).max()):
            quad[cols] = True  # min_x 1/2 x'Px + r'x = -1/2 r'P^-1 r
            value -= 0.5 * float(r[cols] @ np.linalg.solve(blk, r[cols]))
    lin = ~quad
    with np.errstate(invalid="ignore"):
        terms = np.minimum(r[lin] * lo[lin], r[lin] * hi[lin])
    terms[r[lin] == 0.0] = 0.0
    value += float(terms.sum())
    return value if np.isfinite(value) else -np.inf


def _project_soc(z: np.ndarray) -> np.ndarray:
    """Euclidean projection of the rows of ``z`` onto the second-order cone ``z0 >= |z1:|``."""
    t, v = z[:, 0], z[:, 1:]
    nv = np.linalg.norm(v, axis=1)
    out = z.copy()
    below = nv <= -t
    out[below] = 0.0
    mid = ~below & (nv > t)
    a = 0.5 * (t[mid] + nv[mid])
    out[mid, 0] = a
    out[mid, 1:] = v[mid] * (a / nv[mid])[:, None]
    return out

"""Convex programs of the discrete-time switched problem, solved by a maintained QP solver.

Two formulations of the exact problem a card poses (forward Euler at the card's dt, the
region rule, control bounds, stage and terminal costs; see ``systems.system``):

- :class:`SequenceQP`: the mode of every step fixed. Variables ``u_0..u_{N-1}`` and
  ``x_1..x_N``; the dynamics are equalities, ``x_k`` must lie in the (closed, optionally
  shrunk) cell of its mode, controls in their bounds. A convex QP whose optimum is the
  infimum of J over trajectories with that mode sequence.
- :class:`~switched_marl.optimal.hull.HullRelaxation` (in :mod:`~switched_marl.optimal.hull`):
  the convex-hull (disjunctive) formulation of the mixed-integer problem.

A *mode* is one convex cell of one region (a region made of several cells gives several
modes; :mod:`~switched_marl.optimal.model`). All programs are sparse and go to Clarabel (its Python API) directly.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from switched_marl.optimal.model import (
    Mode,
    box_exit_cost,
    modes_of,
    search_box,
)
from switched_marl.systems import SwitchedSystem

__all__ = [
    "CLARABEL_SETTINGS",
    "Mode",
    "QPResult",
    "SequenceQP",
    "box_exit_cost",
    "modes_of",
    "search_box",
    "solver_version",
]  # Mode, box_exit_cost, modes_of, search_box: re-exported from optimal.model

#: Clarabel tolerances used for every QP (absolute and relative duality gap, feasibility).
CLARABEL_SETTINGS = {
    "tol_gap_abs": 1e-9,
    "tol_gap_rel": 1e-9,
    "tol_feas": 1e-9,
    "max_iter": 400,
}


def solver_version() -> str:
    """The solver, e.g. ``"clarabel 0.11.1 (Python API)"``."""
    import clarabel

    return f"clarabel {clarabel.__version__} (Python API)"


@dataclass
class QPResult:
    """A solved QP: status, objective (J), lower bound, controls and states."""

    ok: bool
    J: float
    lower: float
    u: np.ndarray | None = None
    x: np.ndarray | None = None
    lam: np.ndarray | None = None
    status: str = ""


def _gap_slack(value: float) -> float:
    """Objective error allowed by the solver tolerances (used to certify bounds)."""
    return 1e-8 * (1.0 + abs(value))


class SequenceQP:
    """The convex QP of one fixed mode sequence (one mode index per step 0..N-1).

    The sparsity pattern of every matrix depends on the sequence only through the number
    of cell rows of each step's mode, so the index arrays (and the per-mode dense blocks)
    are built once here; :meth:`solve` only gathers the data of the sequence's modes and
    hands the assembled conic program to Clarabel directly.
    """

    def __init__(self, system: SwitchedSystem) -> None:
        s = self.system = system
        self.modes = modes_of(system)
        self.lo, self.hi = search_box(system)
        n, m, N, dt = s.state_dim, s.control_dim, s.horizon, s.dt
        self.nu, self.nx = N * m, N * n
        nv = self.nv = self.nu + self.nx  # z = [u_0..u_{N-1}, x_1..x_N]
        eye = np.eye(n)
        regs = [s.regions[md.region] for md in self.modes]
        # per-mode data: stage weights, Euler matrices, cell rows
        self._R = np.stack([dt * np.asarray(r.R, float) for r in regs])  # (M, m, m)
        self._Q = np.stack([dt * np.asarray(r.Q, float) for r in regs])  # (M, n, n)
        self._F = np.stack([eye + dt * np.asarray(r.A, float) for r in regs])  # (M, n, n)
        self._Bd = np.stack([dt * np.asarray(r.B, float) for r in regs])  # (M, n, m)
        self._c = np.stack([dt * np.asarray(r.c, float) for r in regs])  # (M, n)
        self._Qfull = np.stack([np.asarray(r.Q, float) for r in regs])
        self.x0 = np.asarray(s.x0, float)
        k = np.arange(N)
        # P: u_k block (k = 0..N-1), x_k block (k = 1..N-1), terminal block x_N
        a, b = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
        pu_r = (k[:, None, None] * m + a).reshape(-1)
        pu_c = (k[:, None, None] * m + b).reshape(-1)
        a, b = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        kx = np.arange(1, N)
        px_r = (self.nu + (kx[:, None, None] - 1) * n + a).reshape(-1)
        px_c = (self.nu + (kx[:, None, None] - 1) * n + b).reshape(-1)
        self._P_rows = [pu_r, px_r]
        self._P_cols = [pu_c, px_c]
        self._P_term = None
        if s.terminal_P is not None:
            self._P_rows.append((self.nu + (N - 1) * n + a).reshape(-1))
            self._P_cols.append((self.nu + (N - 1) * n + b).reshape(-1))
            self._P_term = np.asarray(s.terminal_P, float).reshape(-1)
        self._P_rows = np.concatenate(self._P_rows)
        self._P_cols = np.concatenate(self._P_cols)
        # dynamics rows k*n + d: x_{k+1} - F_k x_k - Bd_k u_k = c_k (+ F_0 x0 at k = 0)
        d = np.arange(n)
        ei_r = (k[:, None] * n + d).reshape(-1)
        ei_c = (self.nu + k[:, None] * n + d).reshape(-1)
        a, e = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
        eb_r = (k[:, None, None] * n + a).reshape(-1)
        eb_c = (k[:, None, None] * m + e).reshape(-1)
        a, b = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        ef_r = (kx[:, None, None] * n + a).reshape(-1)
        ef_c = (self.nu + (kx[:, None, None] - 1) * n + b).reshape(-1)
        self._E_rows = np.concatenate([ei_r, eb_r, ef_r])
        self._E_cols = np.concatenate([ei_c, eb_c, ef_c])
        self._E_ones = np.ones(N * n)
        self.n_eq = N * n
        # cell rows of x_k (k = 1..N-1) in mode seq[k], then the variable box
        self._G = [np.asarray(md.G, float) for md in self.modes]
        self._h = [np.asarray(md.h, float) for md in self.modes]
        self._Gnorm = [np.linalg.norm(g, axis=1) for g in self._G]
        self._Gn_rows = np.array([g.shape[0] for g in self._G])
        self._box = sp.vstack([sp.eye(nv), -sp.eye(nv)], format="csc")
        self._box_h = np.concatenate(
            [
                np.tile(np.asarray(s.u_high, float), N),
                np.tile(self.hi, N),
                -np.tile(np.asarray(s.u_low, float), N),
                -np.tile(self.lo, N),
            ]
        )
        self._q = np.zeros(nv)

    def solve(self, sequence: np.ndarray, margin: float = 0.0) -> QPResult:
        """Minimise J over trajectories whose step-k state lies in mode ``sequence[k]``.

        ``margin`` shrinks every cell by that distance (rows normalised), so that the
        solution lies strictly inside its cells. The step-0 state is fixed (x0); its mode
        must be the one the region rule gives.
        """
        import clarabel

        s = self.system
        n, m, N = s.state_dim, s.control_dim, s.horizon
        seq = np.asarray(sequence, dtype=np.int64)
        if seq.shape != (N,):
            raise ValueError(f"{s.id}: a mode sequence needs {N} entries, got {seq.shape}")
        nv, x0 = self.nv, self.x0
        p_data = [self._R[seq].reshape(-1), self._Q[seq[1:]].reshape(-1)]
        if self._P_term is not None:
            p_data.append(self._P_term)
        P = sp.csc_matrix((np.concatenate(p_data), (self._P_rows, self._P_cols)), shape=(nv, nv))
        E = sp.csc_matrix(
            (
                np.concatenate(
                    [self._E_ones, -self._Bd[seq].reshape(-1), -self._F[seq[1:]].reshape(-1)]
                ),
                (self._E_rows, self._E_cols),
            ),
            shape=(self.n_eq, nv),
        )
        beq = self._c[seq].copy()
        beq[0] += self._F[seq[0]] @ x0
        const = 0.5 * x0 @ self._Q[seq[0]] @ x0
        # cell rows: mode seq[k] constrains x_k, k = 1..N-1
        later = seq[1:]
        counts = self._Gn_rows[later]
        g_blocks = [self._G[i] for i in later]
        g_data = np.concatenate([g.reshape(-1) for g in g_blocks])
        g_rows = np.repeat(np.arange(counts.sum()), n)
        step = np.repeat(np.arange(1, N), counts)
        g_cols = (self.nu + (step[:, None] - 1) * n + np.arange(n)).reshape(-1)
        G = sp.csc_matrix((g_data, (g_rows, g_cols)), shape=(int(counts.sum()), nv))
        h = np.concatenate([self._h[i] - margin * self._Gnorm[i] for i in later])
        A = sp.vstack([E, G, self._box], format="csc")
        b = np.concatenate([beq.reshape(-1), h, self._box_h])
        cones = [clarabel.ZeroConeT(self.n_eq), clarabel.NonnegativeConeT(len(b) - self.n_eq)]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = clarabel.DefaultSolver(
                sp.triu(P, format="csc"), self._q, A, b, cones, _settings()
            ).solve()
        status = str(res.status)
        if not status.endswith("Solved"):  # Solved or AlmostSolved
            return QPResult(False, np.inf, np.inf, status=status)
        z = np.asarray(res.x)
        J = float(res.obj_val) + float(const)
        u = z[: self.nu].reshape(N, m)
        x = np.vstack([x0, z[self.nu :].reshape(N, n)])
        return QPResult(True, J, J - _gap_slack(J), u=u, x=x, status=status)


def _settings() -> Any:
    """Clarabel settings with :data:`CLARABEL_SETTINGS`, quiet."""
    import clarabel

    settings = clarabel.DefaultSettings()
    settings.verbose = False
    for key, value in CLARABEL_SETTINGS.items():
        setattr(settings, key, value)
    return settings

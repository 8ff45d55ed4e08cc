"""Convex programs of the discrete-time switched problem, solved by a maintained QP solver.

Two formulations of the exact problem a card poses (forward Euler at the card's dt, the
region rule, control bounds, stage and terminal costs; see ``systems.system``):

- :class:`SequenceQP`: the mode of every step fixed. Variables ``u_0..u_{N-1}`` and
  ``x_1..x_N``; the dynamics are equalities, ``x_k`` must lie in the (closed, optionally
  shrunk) cell of its mode, controls in their bounds. A convex QP whose optimum is the
  infimum of J over trajectories with that mode sequence.
- :class:`HullRelaxation`: the convex-hull (disjunctive) formulation of the mixed-integer
  problem. Every step carries one copy ``(x^i, u^i, lambda_i)`` per mode; with ``lambda``
  integral it is exactly the switched problem, with ``lambda in [0, 1]`` its convex
  relaxation. Branch and bound fixes ``lambda`` entries through their bounds.

A *mode* is one convex cell of one region (a region made of several cells gives several
modes). All QPs are sparse and go to Clarabel through ``qpsolvers``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from qpsolvers import Problem, solve_problem

from switched_marl.systems import SwitchedSystem

__all__ = [
    "CLARABEL_SETTINGS",
    "HullRelaxation",
    "Mode",
    "QPResult",
    "SequenceQP",
    "modes_of",
    "search_box",
    "solver_version",
]

#: Clarabel tolerances used for every QP (absolute and relative duality gap, feasibility).
CLARABEL_SETTINGS = {
    "tol_gap_abs": 1e-9,
    "tol_gap_rel": 1e-9,
    "tol_feas": 1e-9,
    "max_iter": 400,
}


def solver_version() -> str:
    """The solver stack, e.g. ``"clarabel 0.11.1 via qpsolvers 4.13.0"``."""
    import clarabel
    import qpsolvers

    return f"clarabel {clarabel.__version__} via qpsolvers {qpsolvers.__version__}"


@dataclass(frozen=True)
class Mode:
    """One convex cell ``{G x <= h}`` of region ``region`` (index in card order)."""

    region: int
    cell: int
    G: np.ndarray
    h: np.ndarray


def modes_of(system: SwitchedSystem) -> list[Mode]:
    """Every (region, cell) pair of ``system``, in card order."""
    return [
        Mode(i, j, np.asarray(c.G, float), np.asarray(c.h, float))
        for i, r in enumerate(system.regions)
        for j, c in enumerate(r.cells)
    ]


def search_box(system: SwitchedSystem) -> tuple[np.ndarray, np.ndarray]:
    """The state box the solvers search in: the card's domain box widened by half its size.

    The env does not bound the state, but the optimisers need bounded cells for the hull
    relaxation; every solution is checked to stay strictly inside this box.
    """
    lo, hi = np.asarray(system.domain_low, float), np.asarray(system.domain_high, float)
    pad = 0.5 * (hi - lo)
    return lo - pad, hi + pad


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


def _solve(P: sp.csc_matrix, q, G, h, A, b) -> tuple[bool, np.ndarray | None, float, str]:
    problem = Problem(P, q, G, h, A, b)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = solve_problem(problem, solver="clarabel", **CLARABEL_SETTINGS)
    status = str(sol.extras.get("status", ""))
    ok = bool(sol.found) or status.endswith("AlmostSolved")
    if not ok or sol.x is None:
        return False, None, np.inf, status
    return True, np.asarray(sol.x), float(sol.obj), status


def _gap_slack(value: float) -> float:
    """Objective error allowed by the solver tolerances (used to certify bounds)."""
    return 1e-8 * (1.0 + abs(value))


class SequenceQP:
    """The convex QP of one fixed mode sequence (one mode index per step 0..N-1)."""

    def __init__(self, system: SwitchedSystem) -> None:
        self.system = system
        self.modes = modes_of(system)
        self.lo, self.hi = search_box(system)

    def solve(self, sequence: np.ndarray, margin: float = 0.0) -> QPResult:
        """Minimise J over trajectories whose step-k state lies in mode ``sequence[k]``.

        ``margin`` shrinks every cell by that distance (rows normalised), so that the
        solution lies strictly inside its cells. The step-0 state is fixed (x0); its mode
        must be the one the region rule gives.
        """
        s = self.system
        n, m, N, dt = s.state_dim, s.control_dim, s.horizon, s.dt
        seq = np.asarray(sequence, dtype=np.int64)
        if seq.shape != (N,):
            raise ValueError(f"{s.id}: a mode sequence needs {N} entries, got {seq.shape}")
        nu, nx = N * m, N * n
        nv = nu + nx  # z = [u_0..u_{N-1}, x_1..x_N]

        def ui(k: int) -> slice:
            return slice(k * m, (k + 1) * m)

        def xi(k: int) -> slice:  # x_k for k = 1..N
            return slice(nu + (k - 1) * n, nu + k * n)

        P = sp.lil_matrix((nv, nv))
        q = np.zeros(nv)
        const = 0.0
        A_rows, b_rows = [], []
        G_rows, h_rows = [], []
        x0 = np.asarray(s.x0, float)
        for k in range(N):
            mode = self.modes[seq[k]]
            reg = s.regions[mode.region]
            P[ui(k), ui(k)] = dt * reg.R
            if k == 0:
                const += 0.5 * dt * x0 @ reg.Q @ x0
            else:
                P[xi(k), xi(k)] = dt * reg.Q
            # x_{k+1} - (I + dt A) x_k - dt B u_k = dt c
            row = sp.lil_matrix((n, nv))
            row[:, xi(k + 1)] = np.eye(n)
            row[:, ui(k)] = -dt * reg.B
            rhs = dt * reg.c
            if k == 0:
                rhs = rhs + (np.eye(n) + dt * reg.A) @ x0
            else:
                row[:, xi(k)] = -(np.eye(n) + dt * reg.A)
            A_rows.append(row)
            b_rows.append(rhs)
            if k > 0:
                norms = np.linalg.norm(mode.G, axis=1)
                g = sp.lil_matrix((mode.G.shape[0], nv))
                g[:, xi(k)] = mode.G
                G_rows.append(g)
                h_rows.append(mode.h - margin * norms)
        if s.terminal_P is not None:
            P[xi(N), xi(N)] = np.asarray(s.terminal_P, float)
        eye = sp.eye(nv, format="lil")
        G_rows += [eye, -eye]
        h_rows += [
            np.concatenate([np.tile(s.u_high, N), np.tile(self.hi, N)]),
            -np.concatenate([np.tile(s.u_low, N), np.tile(self.lo, N)]),
        ]
        ok, z, obj, status = _solve(
            sp.csc_matrix(P),
            q,
            sp.csc_matrix(sp.vstack(G_rows)),
            np.concatenate(h_rows),
            sp.csc_matrix(sp.vstack(A_rows)),
            np.concatenate(b_rows),
        )
        if not ok or z is None:
            return QPResult(False, np.inf, np.inf, status=status)
        J = obj + const
        u = z[:nu].reshape(N, m)
        x = np.vstack([x0, z[nu:].reshape(N, n)])
        return QPResult(True, J, J - _gap_slack(J), u=u, x=x, status=status)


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
    """

    def __init__(self, system: SwitchedSystem) -> None:
        s = self.system = system
        self.modes = modes_of(system)
        M = self.n_modes = len(self.modes)
        n, m, N, dt = s.state_dim, s.control_dim, s.horizon, s.dt
        self.boxes = reachable_boxes(system)
        w = n + m + 2  # x^i, u^i, lambda, t
        nl = N * M * w
        self.nv = nl + N * n
        self.x0 = np.asarray(s.x0, float)

        def xm(k: int, i: int) -> int:
            return (k * M + i) * w

        def lam(k: int, i: int) -> int:
            return (k * M + i) * w + n + m

        def xk(k: int) -> int:  # k = 1..N
            return nl + (k - 1) * n

        self._lam = np.array([[lam(k, i) for i in range(M)] for k in range(N)])
        self._xk = np.array([xk(k) for k in range(1, N + 1)])
        self._um = np.array([[xm(k, i) + n for i in range(M)] for k in range(N)])
        factors = []
        for md in self.modes:
            reg = s.regions[md.region]
            W = np.zeros((n + m, n + m))
            W[:n, :n], W[n:, n:] = reg.Q, reg.R
            ev, V = np.linalg.eigh(0.5 * (W + W.T))
            factors.append(np.sqrt(np.clip(ev, 0.0, None))[:, None] * V.T)  # L'L = W
        q = np.zeros(self.nv)
        eq, ineq, soc = _Triplets(), _Triplets(), _Triplets()
        b_eq: list[float] = []
        h_in: list[float] = []
        for k in range(N):
            lo, hi = self.boxes[k]
            for d in range(n):
                r = eq.new_row()
                for i in range(M):
                    eq.add(r, xm(k, i) + d, 1.0)
                if k == 0:
                    b_eq.append(self.x0[d])
                else:
                    eq.add(r, xk(k) + d, -1.0)
                    b_eq.append(0.0)
            r = eq.new_row()
            for i in range(M):
                eq.add(r, lam(k, i), 1.0)
            b_eq.append(1.0)
            for d in range(n):
                r = eq.new_row()
                eq.add(r, xk(k + 1) + d, 1.0)
                for i, md in enumerate(self.modes):
                    reg = s.regions[md.region]
                    a_row = np.eye(n)[d] + dt * reg.A[d]
                    for e in range(n):
                        eq.add(r, xm(k, i) + e, -a_row[e])
                    for e in range(m):
                        eq.add(r, xm(k, i) + n + e, -dt * reg.B[d, e])
                    eq.add(r, lam(k, i), -dt * reg.c[d])
                b_eq.append(0.0)
            for i, md in enumerate(self.modes):
                base = xm(k, i)
                for gr, hr in zip(md.G, md.h, strict=True):
                    r = ineq.new_row()
                    for e in range(n):
                        ineq.add(r, base + e, gr[e])
                    ineq.add(r, lam(k, i), -hr)
                    h_in.append(0.0)
                box_lo = np.concatenate([lo, s.u_low])
                box_hi = np.concatenate([hi, s.u_high])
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
        self._ub_row0 = ineq.rows
        for k in range(N):
            for i in range(M):
                ineq.add(ineq.new_row(), lam(k, i), 1.0)
                h_in.append(1.0)
        self._lb_row0 = ineq.rows
        for k in range(N):
            for i in range(M):
                ineq.add(ineq.new_row(), lam(k, i), -1.0)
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
        self.n_soc = N * M
        self.A = sp.vstack(
            [eq.matrix(self.nv), ineq.matrix(self.nv), soc.matrix(self.nv)], format="csc"
        )
        self.b0 = np.concatenate([np.asarray(b_eq), np.asarray(h_in), np.zeros(soc.rows)])

    def solve(self, lam_lb: np.ndarray, lam_ub: np.ndarray) -> QPResult:
        """Solve with ``lam_lb <= lambda <= lam_ub`` (arrays of shape ``(N, modes)``)."""
        import clarabel

        s = self.system
        b = self.b0.copy()
        NM = lam_lb.size
        o = self.n_eq
        b[o + self._ub_row0 : o + self._ub_row0 + NM] = lam_ub.reshape(-1)
        b[o + self._lb_row0 : o + self._lb_row0 + NM] = -lam_lb.reshape(-1)
        cones = [
            clarabel.ZeroConeT(self.n_eq),
            clarabel.NonnegativeConeT(self.n_in),
            *[clarabel.SecondOrderConeT(self.soc_dim)] * self.n_soc,
        ]
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        for key, value in CLARABEL_SETTINGS.items():
            setattr(settings, key, value)
        res = clarabel.DefaultSolver(self.P, self.q, self.A, b, cones, settings).solve()
        status = str(res.status)
        if not status.endswith("Solved"):  # Solved or AlmostSolved
            return QPResult(False, np.inf, np.inf, status=status)
        z = np.asarray(res.x)
        J = float(res.obj_val)
        dual = float(getattr(res, "obj_val_dual", J))
        lower = min(J, dual) - _gap_slack(J)
        lam = z[self._lam]
        u = z[self._um[:, :, None] + np.arange(s.control_dim)].sum(axis=1)
        x = np.vstack([self.x0, z[self._xk[:, None] + np.arange(s.state_dim)]])
        return QPResult(True, J, lower, u=u, x=x, lam=lam, status=status)


def reachable_boxes(system: SwitchedSystem) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boxes ``[lo_k, hi_k]`` containing every state reachable at step k (k = 0..N).

    Interval arithmetic over every mode whose cell meets the previous box, intersected
    with :func:`search_box`; a valid over-approximation of the reachable sets.
    """
    s = system
    slo, shi = search_box(s)
    lo = hi = np.asarray(s.x0, float)
    out = [(lo.copy(), hi.copy())]
    n, dt = s.state_dim, s.dt
    for _ in range(s.horizon):
        nlo, nhi = np.full(n, np.inf), np.full(n, -np.inf)
        for md in modes_of(s):
            reg = s.regions[md.region]
            F = np.eye(n) + dt * reg.A
            Bd = dt * reg.B
            # crude cell intersection: skip modes whose cell misses the box
            cmin = np.minimum(md.G * lo, md.G * hi).sum(axis=1)
            if np.any(cmin > md.h + 1e-12):
                continue
            mid, rad = 0.5 * (lo + hi), 0.5 * (hi - lo)
            umid, urad = 0.5 * (s.u_low + s.u_high), 0.5 * (s.u_high - s.u_low)
            c = F @ mid + Bd @ umid + dt * reg.c
            r = np.abs(F) @ rad + np.abs(Bd) @ urad
            nlo, nhi = np.minimum(nlo, c - r), np.maximum(nhi, c + r)
        lo, hi = np.maximum(nlo, slo), np.minimum(nhi, shi)
        out.append((lo.copy(), hi.copy()))
    return out


def _common_lower(mats: list[np.ndarray]) -> np.ndarray:
    """A matrix below every one of ``mats`` in the PSD order (the common one if all equal)."""
    if all(np.array_equal(m, mats[0]) for m in mats):
        return mats[0]
    low = min(float(np.linalg.eigvalsh(0.5 * (m + m.T)).min()) for m in mats)
    return max(low, 0.0) * np.eye(mats[0].shape[0])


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

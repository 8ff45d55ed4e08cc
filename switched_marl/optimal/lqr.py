"""Switching LQR from the dynamics alone: per-region Riccati gains and their closed loop.

The gains are the switching-LQR baseline's (:mod:`switched_marl.algorithms.baselines`
imports them from here); the closed-loop rollout seeds the reference search's incumbent
(:func:`~switched_marl.optimal.search.solve_discrete`). Both use the card's dynamics and
costs only, never a stored optimum.
"""

from __future__ import annotations

import numpy as np

from switched_marl.systems import SwitchedSystem

__all__ = ["lqr_controls", "riccati_gains"]


def riccati_gains(system: SwitchedSystem) -> tuple[np.ndarray, np.ndarray]:
    """Per region and step, the finite-horizon LQR gains ``(K, kff)`` of shape
    ``(regions, N, m, n)`` and ``(regions, N, m)``: ``u_k = -K_k x - kff_k`` minimises
    ``sum dt/2 (x'Qx + u'Ru) + x_N' P x_N / 2`` for ``x+ = (I + dt A) x + dt B u + dt c``
    of that one region (the affine term handled exactly, no control bound)."""
    s = system
    n, m, N, dt = s.state_dim, s.control_dim, s.horizon, s.dt
    K_all = np.zeros((s.n_regions, N, m, n))
    k_all = np.zeros((s.n_regions, N, m))
    P_end = np.zeros((n, n)) if s.terminal_P is None else np.asarray(s.terminal_P, float)
    for i, reg in enumerate(s.regions):
        F = np.eye(n) + dt * np.asarray(reg.A, float)
        Bd = dt * np.asarray(reg.B, float).reshape(n, m)
        cd = dt * np.asarray(reg.c, float).reshape(n)
        Qd, Rd = dt * np.asarray(reg.Q, float), dt * np.asarray(reg.R, float)
        P, p = P_end.copy(), np.zeros(n)
        for k in range(N - 1, -1, -1):
            S = Rd + Bd.T @ P @ Bd
            K = np.linalg.solve(S, Bd.T @ P @ F)
            kff = np.linalg.solve(S, Bd.T @ (P @ cd + p))
            Fc = F - Bd @ K
            p = K.T @ Rd @ kff + Fc.T @ (P @ (cd - Bd @ kff) + p)
            P = Qd + K.T @ Rd @ K + Fc.T @ P @ Fc
            P = 0.5 * (P + P.T)
            K_all[i, k], k_all[i, k] = K, kff
    return K_all, k_all


def lqr_controls(system: SwitchedSystem) -> np.ndarray:
    """The controls ``(N, m)`` of the switching LQR's closed loop from the card's x0: at
    each step the active region's gains, saturated to the control box (the simulator's
    rollout of them reproduces the closed-loop trajectory)."""
    s = system
    K, kff = riccati_gains(s)
    sim = s.simulator("numpy")
    x = np.asarray(s.x0, float)[None]
    u = np.zeros((s.horizon, s.control_dim))
    for k in range(s.horizon):
        q = int(s.region_of(x)[0])
        u[k] = np.clip(-K[q, k] @ x[0] - kff[q, k], s.u_low, s.u_high)
        x = sim.step(x, u[k : k + 1])[0]
    return u

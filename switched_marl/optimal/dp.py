"""Independent cross-check of the 1-D optimum: dynamic programming on a fine grid.

Backward recursion ``V_k(x) = min_u dt L_q(x)(x, u) + V_{k+1}(x + dt f_q(x)(x, u))`` with
``V`` on a uniform state grid (linear interpolation) and ``u`` on a uniform control grid
over the card's bounds; the region of each grid state is the simulator's (ownership rule
included). The result approximates J* with an error of order (grid spacing)^2; it shares
nothing with the QP search but the card.
"""

from __future__ import annotations

import numpy as np

from switched_marl.systems import SwitchedSystem

__all__ = ["grid_dp_1d"]


def grid_dp_1d(
    system: SwitchedSystem, lo: float, hi: float, n_x: int = 4001, n_u: int = 2001
) -> float:
    """Approximate J* of a scalar system by grid DP on ``[lo, hi]`` (controls clipped)."""
    s = system
    if s.state_dim != 1 or s.control_dim != 1:
        raise ValueError(f"{s.id}: grid_dp_1d needs a scalar system (state_dim = control_dim = 1)")
    xs = np.linspace(lo, hi, n_x)
    us = np.linspace(float(s.u_low[0]), float(s.u_high[0]), n_u)
    q = s.region_of(xs[:, None])
    a = np.array([r.A[0, 0] for r in s.regions])[q]
    b = np.array([r.B[0, 0] for r in s.regions])[q]
    c = np.array([r.c[0] for r in s.regions])[q]
    Q = np.array([r.Q[0, 0] for r in s.regions])[q]
    R = np.array([r.R[0, 0] for r in s.regions])[q]
    dt = s.dt
    P = 0.0 if s.terminal_P is None else float(s.terminal_P[0, 0])
    V = 0.5 * P * xs**2
    stage = 0.5 * dt * (Q[:, None] * xs[:, None] ** 2 + R[:, None] * us[None, :] ** 2)
    nxt = xs[:, None] + dt * (a[:, None] * xs[:, None] + b[:, None] * us[None, :] + c[:, None])
    big = 1e6
    for _ in range(s.horizon - 1):
        Vn = np.interp(nxt, xs, V, left=big, right=big)
        V = (stage + Vn).min(axis=1)
    # first step from x0 exactly (x0 need not be a grid point)
    x0 = float(s.x0[0])
    q0 = int(s.region_of(np.array([[x0]]))[0])
    r0 = s.regions[q0]
    n0 = x0 + dt * (r0.A[0, 0] * x0 + r0.B[0, 0] * us + r0.c[0])
    cost0 = 0.5 * dt * (r0.Q[0, 0] * x0**2 + r0.R[0, 0] * us**2)
    return float((cost0 + np.interp(n0, xs, V, left=big, right=big)).min())

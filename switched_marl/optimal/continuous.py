"""Continuous-time optimum of one-switch scalar systems (the paper's Examples 1 and 2).

For a 1-D system that starts in one region, crosses the interface ``x = x_s`` once at time
``tau`` and stays in the other region, the optimal control of each phase is an LQ problem
solved exactly by the Hamiltonian system ``(x, lambda)' = H (x, lambda)`` (matrix
exponential): phase 1 on ``[0, tau]`` from ``x0`` to ``x_s``, phase 2 on ``[tau, tf]`` from
``x_s`` with free end (``lambda(tf) = 0``; no terminal cost). The switching time is then
the minimiser of ``J(tau) = J_1(tau) + J_2(tau)`` (bounded Brent search, to 1e-12); the
phase costs are integrated by 64-point Gauss-Legendre quadrature of the exact solution.
This is direct optimisation with the switching time as the variable, free of any dt.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm
from scipy.optimize import minimize_scalar

from switched_marl.systems import SwitchedSystem

__all__ = ["ContinuousOptimum", "continuous_one_switch"]

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(64)


@dataclass
class ContinuousOptimum:
    """The continuous-time optimum: cost, switching time and the phases' samples."""

    J: float
    tau: float
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray


def _scalars(system: SwitchedSystem, region: int) -> tuple[float, float, float, float]:
    r = system.regions[region]
    if np.any(r.c != 0.0):
        raise ValueError(f"{system.id}: region {r.name} has an affine term; not supported")
    return float(r.A[0, 0]), float(r.B[0, 0]), float(r.Q[0, 0]), float(r.R[0, 0])


def _phase(a: float, b: float, q: float, r: float, x_start: float, T: float, end: str, x_end=None):
    """Exact LQ phase of length T; ``end`` is "fixed" (x(T) = x_end) or "free"."""
    H = np.array([[a, -b * b / r], [-q, -a]])
    E = expm(H * T)
    # fixed end: x(T) = x_end; free end: lambda(T) = E[1,0] x + E[1,1] lam0 = 0
    fixed = end == "fixed"
    lam0 = (x_end - E[0, 0] * x_start) / E[0, 1] if fixed else -E[1, 0] * x_start / E[1, 1]
    z0 = np.array([x_start, lam0])

    def states(ts: np.ndarray) -> np.ndarray:
        return np.stack([expm(H * t) @ z0 for t in ts])

    ts = 0.5 * T * (_GL_NODES + 1.0)
    z = states(ts)
    u = -b * z[:, 1] / r
    cost = 0.5 * T * 0.5 * float(np.sum(_GL_WEIGHTS * (q * z[:, 0] ** 2 + r * u**2)))
    return cost, states, b, r


def continuous_one_switch(
    system: SwitchedSystem, first: int = 0, second: int = 1, samples: int = 401
) -> ContinuousOptimum:
    """Continuous-time optimum of a scalar system crossing ``x = x_s`` once.

    ``x_s`` is the interface of region ``first``'s single cell ``{G x <= h}``. Raises
    ``ValueError`` if the system is not scalar, has a terminal cost, or the optimal
    trajectory leaves the assumed regions (then the one-switch assumption is wrong).
    """
    s = system
    if s.state_dim != 1 or s.control_dim != 1 or s.terminal_P is not None:
        raise ValueError(f"{s.id}: continuous_one_switch needs a scalar system, no terminal cost")
    cell = s.regions[first].cells[0]
    x_s = float(cell.h[0] / cell.G[0, 0])
    p1, p2 = _scalars(s, first), _scalars(s, second)
    x0, tf = float(s.x0[0]), float(s.tf)

    def total(tau: float) -> float:
        return _phase(*p1, x0, tau, "fixed", x_s)[0] + _phase(*p2, x_s, tf - tau, "free")[0]

    res = minimize_scalar(
        total, bounds=(1e-3, tf - 1e-3), method="bounded", options={"xatol": 1e-12}
    )
    tau = float(res.x)
    c1, st1, b1, r1 = _phase(*p1, x0, tau, "fixed", x_s)
    c2, st2, b2, r2 = _phase(*p2, x_s, tf - tau, "free")
    t = np.linspace(0.0, tf, samples)
    before = t <= tau
    z1, z2 = st1(t[before]), st2(t[~before] - tau)
    x = np.concatenate([z1[:, 0], z2[:, 0]])
    u = np.concatenate([-b1 * z1[:, 1] / r1, -b2 * z2[:, 1] / r2])
    above = np.sign(cell.G[0, 0]) * (x - x_s) <= 1e-9  # inside the first region's cell
    if not (above[before].all() and (~above[~before] | np.isclose(x[~before], x_s)).all()):
        raise ValueError(f"{s.id}: the one-switch trajectory leaves its assumed regions")
    return ContinuousOptimum(J=c1 + c2, tau=tau, t=t, x=x, u=u)

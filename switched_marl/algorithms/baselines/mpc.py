"""Receding-horizon hybrid MPC over the card's piecewise-affine model.

At step k, from the observed state, the controller solves the card's switched problem
(every mode sequence, the region rule over closed cells, the control box) over the next
``h = min(H, N - k)`` steps with the suite's optimal-control code, and applies the first
control. The window is the card's system with ``x0 = x_k``, horizon h and, at a window end
before tf, the terminal cost chosen by ``MPCConfig.terminal_cost``. Two solvers:

- ``"bnb"``: the branch and bound over mode sequences with Clarabel QPs
  (:func:`switched_marl.optimal.search.solve_discrete`);
- ``"miqp"``: SCIP on the convex-hull mixed-integer QP
  (:func:`switched_marl.optimal.miqp.solve_miqp`).

The plan's controls are re-solved on its mode sequence with the cells shrunk by a small
margin (:func:`~switched_marl.optimal.incumbent.interior_solution`), so that the planned
states lie strictly inside their cells and the region rule follows the plan. With
``reuse_tail`` and a window that reaches tf, a state that is the planned one (up to the
float32 observation, ``snap_tol``) keeps the plan: its tail is optimal for the remaining
problem (Bellman's principle), so re-solving would return it. With H >= N the controller
is therefore the reference optimum computed online from x0, which a test checks.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from switched_marl.algorithms.baselines.config import MPCConfig
from switched_marl.algorithms.baselines.controllers import ModelBasedController
from switched_marl.systems import SwitchedSystem

__all__ = ["MPC", "solver_name"]


def solver_name(config: MPCConfig) -> str:
    """The window solver with its version and limits, as the summaries state it."""
    if config.solver == "miqp":
        from switched_marl.optimal.miqp import scip_version

        name = f"convex-hull MIQP, {scip_version()}"
    else:
        from switched_marl.optimal.qp import solver_version

        tree = {"auto": f"plain tree of {config.plain_nodes} nodes, else tightened",
                "always": "tightened", "never": "plain"}[config.tighten]  # fmt: skip
        name = f"branch and bound over mode sequences ({tree}), {solver_version()}"
    limit = f"time limit {config.time_limit:g} CPU s per window"
    return f"{name}; {limit}, rel_tol {config.rel_tol:g}"


@dataclass
class _Plan:
    """A solved window: first step ``k0``, states ``x`` (h+1, n), controls ``u`` (h, m)."""

    k0: int
    x: np.ndarray
    u: np.ndarray

    @property
    def end(self) -> int:
        return self.k0 + len(self.u)


class MPC(ModelBasedController):
    """Hybrid MPC (module docstring); ``config.horizon`` is H."""

    config_class = MPCConfig

    def __init__(self, system: SwitchedSystem, config: MPCConfig, *, seed: int = 0) -> None:
        super().__init__(system, config, seed=seed)
        self.plan: _Plan | None = None
        self.solves = self.uncertified = self.reused = self.snapped = 0
        self.plain_solved = self.plain_failed = 0
        self._skip_plain = 0  # windows left to solve tightened after a failed plain tree
        self.solver = solver_name(config)

    def _window(self, x: np.ndarray, k: int) -> SwitchedSystem:
        s, cfg = self.system, self.config
        h = min(cfg.horizon, s.horizon - k)
        terminal = s.terminal_P if (k + h == s.horizon or cfg.terminal_cost == "card") else None
        return dataclasses.replace(s, x0=x.copy(), horizon=h, tf=h * s.dt, terminal_P=terminal)

    def _solve(self, x: np.ndarray, k: int) -> _Plan:
        from switched_marl.optimal.incumbent import interior_solution

        cfg, window = self.config, self._window(x, k)
        if window.horizon == 1:  # the mode is x's: one box-constrained QP in u
            self.solves += 1
            return self._one_step(x, k)
        if cfg.solver == "miqp":
            from switched_marl.optimal.miqp import solve_miqp

            res = solve_miqp(window, time_limit=cfg.time_limit, rel_tol=cfg.rel_tol)
            if res.sequence is None or res.u is None:
                raise RuntimeError(f"{window.id}: SCIP found no plan at step {k}")
        else:
            res = self._solve_bnb(window)
        self.solves += 1
        self.uncertified += res.status != "optimal"
        try:
            roll, _ = interior_solution(window, res.sequence)
            u, xs = roll["u"], roll["x"]
        except RuntimeError:  # no interior plan: the closed-cell one
            u, xs = np.asarray(res.u), np.asarray(res.x)
        return _Plan(k, np.asarray(xs, float), np.asarray(u, float))

    def _one_step(self, x: np.ndarray, k: int) -> _Plan:
        """A one-step window: its mode is fixed by ``x``, so its optimum is the least
        ``dt/2 u'Ru + psi(x_1)`` over the control box, a least-squares problem with bounds
        (``scipy.optimize.lsq_linear``; the sequence QP needs two steps or more)."""
        from scipy.optimize import lsq_linear

        s, window = self.system, self._window(x, k)
        reg = s.regions[int(s.region_of(x[None])[0])]
        F, Bd = np.eye(s.state_dim) + s.dt * reg.A, s.dt * np.asarray(reg.B, float)
        drift = F @ x + s.dt * np.asarray(reg.c, float)
        P = np.zeros((s.state_dim,) * 2) if window.terminal_P is None else window.terminal_P
        hess = s.dt * np.asarray(reg.R, float) + Bd.T @ P @ Bd
        upper = np.linalg.cholesky(0.5 * (hess + hess.T)).T  # hess = upper' upper
        rhs = -np.linalg.solve(upper.T, Bd.T @ P @ drift)
        u = lsq_linear(upper, rhs, bounds=(s.u_low, s.u_high), method="bvls").x
        return _Plan(k, np.vstack([x, drift + Bd @ u]), u[None])

    def _solve_bnb(self, window: SwitchedSystem) -> Any:
        """The branch and bound on ``window`` with the relaxation ``config.tighten`` picks."""
        from switched_marl.optimal.search import solve_discrete

        cfg, start = self.config, time.process_time()
        tighten, seeds = cfg.tighten != "never", None
        if cfg.tighten == "auto" and window.state_dim >= 2 and self._skip_plain == 0:
            plain = solve_discrete(window, rel_tol=cfg.rel_tol, time_limit=cfg.time_limit,
                                   tighten=False, relaxation="hull",
                                   node_limit=cfg.plain_nodes)  # fmt: skip
            if plain.status == "optimal":
                self.plain_solved += 1
                return plain
            self.plain_failed += 1
            self._skip_plain = cfg.plain_skip
            seeds = [(plain.u, "plain tree")]
            rest = cfg.time_limit - (time.process_time() - start)
            if rest <= 0.0:  # the window's budget is spent: apply the plain tree's incumbent
                return plain
        elif self._skip_plain > 0:
            self._skip_plain -= 1
        rest = cfg.time_limit - (time.process_time() - start)
        return solve_discrete(
            window, rel_tol=cfg.rel_tol, time_limit=rest, tighten=tighten, seeds=seeds
        )

    def control(self, x: np.ndarray, k: int, region: int) -> np.ndarray:
        """The first control of the window's optimal plan from ``x`` at step ``k``."""
        cfg, plan = self.config, self.plan
        on_plan = False
        if plan is not None and plan.k0 <= k < plan.end:
            x_pred = plan.x[k - plan.k0]
            if np.max(np.abs(x - x_pred)) <= cfg.snap_tol * (1.0 + np.max(np.abs(x_pred))):
                x, on_plan = x_pred, True
                self.snapped += 1
        if k == 0:
            on_plan = False  # a new episode
        reaches_tf = plan is not None and plan.end == self.system.horizon
        if cfg.reuse_tail and on_plan and reaches_tf and k > plan.k0:
            self.reused += 1
        else:
            plan = self.plan = self._solve(x, k)
        u = plan.u[k - plan.k0]
        return np.clip(u, self.system.u_low, self.system.u_high)

    def agent_stats(self) -> dict[str, dict[str, int]]:
        """Steps, window solves, solves stopped uncertified, steps that reused the plan."""
        stats = super().agent_stats()
        stats["all"].update(
            solves=self.solves,
            uncertified_solves=self.uncertified,
            reused_plan_steps=self.reused,
            snapped_states=self.snapped,
            plain_tree_solves=self.plain_solved,
            plain_tree_failures=self.plain_failed,
        )
        return stats

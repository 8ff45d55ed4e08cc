"""Config dataclasses of the model-based references (importable without torch).

The references know the card's dynamics and costs, never its reference optimum (J*, the
optimal controls, trajectory or mode sequence); they do not train.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from switched_marl.algorithms.base import AlgorithmConfig

__all__ = [
    "MPC_SOLVERS",
    "MPC_TERMINAL_COSTS",
    "MPC_TIGHTEN",
    "LQRConfig",
    "MPCConfig",
    "ZeroConfig",
]

#: ``MPCConfig.solver`` values: the branch and bound over mode sequences with Clarabel QPs
#: (:func:`switched_marl.optimal.search.solve_discrete`), or SCIP on the convex-hull MIQP
#: (:func:`switched_marl.optimal.miqp.solve_miqp`)
MPC_SOLVERS = ("bnb", "miqp")
#: ``MPCConfig.terminal_cost`` values
MPC_TERMINAL_COSTS = ("card", "none")
#: ``MPCConfig.tighten`` values
MPC_TIGHTEN = ("auto", "always", "never")


@dataclass
class ZeroConfig(AlgorithmConfig):
    """Zero control ``u = 0`` (the zero point of the normalised score, as a run)."""


@dataclass
class LQRConfig(AlgorithmConfig):
    """Switching LQR: per region, the finite-horizon discrete Riccati gains of that region's
    affine dynamics and quadratic costs (as if the state stayed in it until tf), applied by
    the region the state is in and saturated to the control box."""


@dataclass
class MPCConfig(AlgorithmConfig):
    """Receding-horizon hybrid MPC over the card's piecewise-affine model.

    At step k the optimal controls over the next ``min(horizon, N - k)`` steps are computed
    from the observed state (every mode sequence, region rule and control bound of the
    card) and the first one is applied.

    Attributes:
        horizon: prediction horizon H in steps; ``H >= N`` plans to tf from the start.
        solver: ``"bnb"`` (branch and bound over mode sequences, Clarabel QPs) or
            ``"miqp"`` (SCIP on the convex-hull mixed-integer QP).
        time_limit: CPU seconds per window solve (the process's, so that a loaded machine
            leaves a window the same work); a solve stopped by it applies its best
            feasible plan and is counted as uncertified in the agent stats.
        rel_tol: relative optimality tolerance of each window solve.
        terminal_cost: at a window end before tf, ``"none"`` charges nothing (the window's
            objective is the stage costs of its steps), ``"card"`` charges the card's
            terminal cost as if tf were there; a window ending at tf always charges the
            card's. The two differ only on cards with a terminal cost.
        reuse_tail: while the window reaches tf and the observed state is the planned one,
            apply the rest of the last plan instead of re-solving: by Bellman's principle
            the tail of an optimal plan is optimal for the remaining problem.
        snap_tol: an observed state within this relative distance of the planned one is
            taken to be it (the observation is float32; the plan is float64).
        tighten: ``"bnb"`` on states of 2-D and up: the relaxation of each window's tree.
            ``"always"``: tightened by reachable sets and facet cuts; ``"never"``: the
            plain convex hull; ``"auto"``: first the plain hull tree with a budget of
            ``plain_nodes`` nodes, and the tightened tree (seeded with its incumbent, in
            the time left) only if that does not certify; after such a failure the next
            ``plain_skip`` windows go straight to the tightened tree. Every choice
            certifies the same window optimum (to ``rel_tol``); they differ in cost.
        plain_nodes: the plain tree's node budget under ``tighten = "auto"``.
        plain_skip: windows solved tightened after a failed plain tree (``"auto"``).
    """

    horizon: int = 25
    solver: str = "bnb"
    time_limit: float = 60.0
    rel_tol: float = 1e-6
    terminal_cost: str = "none"
    reuse_tail: bool = True
    snap_tol: float = 1e-5
    tighten: str = "auto"
    plain_nodes: int = 10
    plain_skip: int = 10

    def __post_init__(self) -> None:
        if not isinstance(self.reuse_tail, bool):
            raise ValueError(f"reuse_tail must be true or false, got {self.reuse_tail!r}")
        if self.tighten not in MPC_TIGHTEN:
            raise ValueError(f"tighten must be one of {MPC_TIGHTEN}, got {self.tighten!r}")
        for name in ("plain_nodes", "plain_skip"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {self.horizon!r}")
        if self.solver not in MPC_SOLVERS:
            raise ValueError(f"solver must be one of {MPC_SOLVERS}, got {self.solver!r}")
        if self.terminal_cost not in MPC_TERMINAL_COSTS:
            raise ValueError(
                f"terminal_cost must be one of {MPC_TERMINAL_COSTS}, got {self.terminal_cost!r}"
            )
        for name in ("time_limit", "rel_tol", "snap_tol"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name} must be a number, got {value!r}")
            if not math.isfinite(value) or value < 0 or (name != "snap_tol" and value == 0):
                raise ValueError(f"{name} must be finite and positive, got {value!r}")

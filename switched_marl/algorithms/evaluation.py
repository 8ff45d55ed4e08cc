"""The evaluation protocol, the same for every algorithm (built-in or plug-in).

The deterministic policy (:meth:`Algorithm.act`) is run from the card's x0 over the float64
numpy simulator, so J is exact in double precision: at each step the policy sees the
float32 observation ``[x, t]`` that the envs give it, and the system advances in float64.
Reported: J, the optimality gap ``J / J* - 1`` and the normalised score
``(J_zero - J) / (J_zero - J*)`` (``switched_marl.optimal.scores``) when the card has a
reference J* (status ``optimal`` or ``upper_bound``), the mode sequence with
switching times, and the visits per region.

An algorithm that evaluates a policy other than its last iterate (an average of the
iterates, as a plug-in may) offers the last iterate through the optional
``last_iterate()`` method; :func:`evaluate_last_iterate` evaluates it by the same protocol,
and the runners report it next to the main evaluation (``J_last``, ``gap_last``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from switched_marl.systems import SwitchedSystem

__all__ = ["Evaluation", "evaluate", "evaluate_last_iterate", "reference_scores"]


@dataclass
class Evaluation:
    """One deterministic evaluation episode (``J`` is ``inf`` if the state diverged)."""

    J: float
    J_zero: float
    J_star: float | None
    gap: float | None
    normalized_score: float | None
    modes: list[str]
    switching_times: list[float]
    visits: dict[str, int]
    diverged: bool = False
    controls: list[list[float]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (controls omitted: they go to the policy file if needed)."""
        out = asdict(self)
        out.pop("controls")
        return out


def _j_star(system: SwitchedSystem) -> float | None:
    ref = system.reference
    if ref.get("status") in ("optimal", "upper_bound") and ref.get("J_star") is not None:
        return float(ref["J_star"])
    return None


def reference_scores(system: SwitchedSystem, J: float) -> tuple[float, float | None, float | None]:
    """``(J_zero, gap, normalized_score)`` of cost ``J`` on ``system``.

    Uses ``switched_marl.optimal.scores`` when that module exists, so the suite has one
    definition of the scores; otherwise the definitions in the module docstring.
    """
    J_zero = system.zero_control_cost()
    J_star = _j_star(system)
    if J_star is None or not math.isfinite(J):
        return J_zero, None, None
    try:
        from switched_marl.optimal import scores
    except ImportError:
        gap = (J - J_star) / abs(J_star) if J_star != 0 else None
        denom = J_zero - J_star
        return J_zero, gap, ((J_zero - J) / denom if denom > 0 else None)
    out: list[float | None] = []
    for fn, args in (
        (scores.optimality_gap, (J, J_star)),
        (scores.normalized_score, (J, J_zero, J_star)),
    ):
        try:
            out.append(float(fn(*args)))
        except ValueError:  # undefined for this reference (e.g. J_star <= 0)
            out.append(None)
    return J_zero, out[0], out[1]


def evaluate(system: SwitchedSystem, algorithm: Any, max_abs_state: float = 1e6) -> Evaluation:
    """Run ``algorithm.act`` from the card's x0 (see the module docstring)."""
    sim = system.simulator("numpy")
    names = system.region_names
    x = np.asarray(system.x0, dtype=np.float64).reshape(1, -1)
    obs = np.empty((1, system.state_dim + 1), dtype=np.float32)
    costs = np.zeros(system.horizon)
    modes: list[str] = []
    switching: list[float] = []
    visits = dict.fromkeys(names, 0)
    controls: list[list[float]] = []
    diverged = False
    for k in range(system.horizon):
        q = sim.region(x)
        name = names[int(q[0])]
        visits[name] += 1
        if not modes or modes[-1] != name:
            if modes:
                switching.append(k * system.dt)
            modes.append(name)
        obs[0, :-1] = x[0]
        obs[0, -1] = k * system.dt
        u = algorithm.act(torch.from_numpy(obs.copy()), torch.as_tensor(q, dtype=torch.int64))
        u64 = sim.clip(np.asarray(u.detach().cpu(), dtype=np.float64).reshape(1, -1))
        controls.append(u64[0].tolist())
        x, cost, _ = sim.step(x, u64, q)
        costs[k] = cost[0]
        if not np.all(np.isfinite(x)) or np.abs(x).max() > max_abs_state:
            diverged = True
            break
    J = math.inf if diverged else float(costs.sum() + sim.terminal_cost(x)[0])
    J_zero, gap, score = reference_scores(system, J)
    return Evaluation(
        J=J,
        J_zero=J_zero,
        J_star=_j_star(system),
        gap=gap,
        normalized_score=score,
        modes=modes,
        switching_times=[round(t, 10) for t in switching],
        visits=visits,
        diverged=diverged,
        controls=controls,
    )


def evaluate_last_iterate(
    system: SwitchedSystem, algorithm: Any, max_abs_state: float = 1e6
) -> Evaluation | None:
    """:func:`evaluate` of ``algorithm.last_iterate()`` (module docstring), or None when
    the algorithm has no such method or it returns None (it evaluates its last iterate)."""
    method = getattr(algorithm, "last_iterate", None)
    policy = method() if callable(method) else None
    return None if policy is None else evaluate(system, policy, max_abs_state)

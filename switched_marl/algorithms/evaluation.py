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
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from switched_marl.systems import SwitchedSystem

__all__ = [
    "BatchPolicy",
    "Evaluation",
    "evaluate",
    "evaluate_batch",
    "evaluate_last_iterate",
    "reference_scores",
]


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
    act = lambda rows, obs, region: algorithm.act(obs, region)  # noqa: E731
    return evaluate_batch(system, act, 1, max_abs_state)[0]


#: ``act(rows, observation, region)``: the controls ``(k, m)`` of the policies ``rows``
#: (``k`` of them) for their float32 observations ``(k, n+1)`` and regions ``(k,)``
BatchPolicy = Callable[[list[int], torch.Tensor, torch.Tensor], Any]


def evaluate_batch(
    system: SwitchedSystem, act: BatchPolicy, n: int, max_abs_state: float = 1e6
) -> list[Evaluation]:
    """:func:`evaluate` of ``n`` policies side by side, one ``act`` call per step for the
    rollouts still running (so a stacked group's rows act in one forward pass); each
    rollout steps the simulator on its own (B = 1), so each J is its lone rollout's."""
    sim = system.simulator("numpy")
    names = system.region_names
    xs = [np.asarray(system.x0, dtype=np.float64).reshape(1, -1) for _ in range(n)]
    obs = np.empty((n, system.state_dim + 1), dtype=np.float32)
    costs = np.zeros((n, system.horizon))
    tracks = [_Track(dict.fromkeys(names, 0)) for _ in range(n)]
    running = list(range(n))
    for k in range(system.horizon):
        if not running:
            break
        qs = [sim.region(xs[i]) for i in running]
        for i, q in zip(running, qs, strict=True):
            tracks[i].visit(names[int(q[0])], k * system.dt)
            obs[i, :-1] = xs[i][0]
            obs[i, -1] = k * system.dt
        u = act(
            list(running),
            torch.from_numpy(obs[running]),
            torch.as_tensor(np.concatenate(qs), dtype=torch.int64),
        )
        u = np.asarray(u.detach().cpu(), dtype=np.float64).reshape(len(running), -1)
        for j, (i, q) in enumerate(zip(running, qs, strict=True)):
            u64 = sim.clip(u[j : j + 1])
            tracks[i].controls.append(u64[0].tolist())
            xs[i], cost, _ = sim.step(xs[i], u64, q)
            costs[i, k] = cost[0]
            if not np.all(np.isfinite(xs[i])) or np.abs(xs[i]).max() > max_abs_state:
                tracks[i].diverged = True
        running = [i for i in running if not tracks[i].diverged]
    out = []
    for i, track in enumerate(tracks):
        J = math.inf if track.diverged else float(costs[i].sum() + sim.terminal_cost(xs[i])[0])
        J_zero, gap, score = reference_scores(system, J)
        out.append(
            Evaluation(
                J=J,
                J_zero=J_zero,
                J_star=_j_star(system),
                gap=gap,
                normalized_score=score,
                modes=track.modes,
                switching_times=[round(t, 10) for t in track.switching],
                visits=track.visits,
                diverged=track.diverged,
                controls=track.controls,
            )
        )
    return out


@dataclass
class _Track:
    """One rollout's mode sequence, switching times, visits and controls so far."""

    visits: dict[str, int]
    modes: list[str] = field(default_factory=list)
    switching: list[float] = field(default_factory=list)
    controls: list[list[float]] = field(default_factory=list)
    diverged: bool = False

    def visit(self, name: str, t: float) -> None:
        """The rollout is in region ``name`` at time ``t``."""
        self.visits[name] += 1
        if not self.modes or self.modes[-1] != name:
            if self.modes:
                self.switching.append(t)
            self.modes.append(name)


def evaluate_last_iterate(
    system: SwitchedSystem, algorithm: Any, max_abs_state: float = 1e6
) -> Evaluation | None:
    """:func:`evaluate` of ``algorithm.last_iterate()`` (module docstring), or None when
    the algorithm has no such method or it returns None (it evaluates its last iterate)."""
    method = getattr(algorithm, "last_iterate", None)
    policy = method() if callable(method) else None
    return None if policy is None else evaluate(system, policy, max_abs_state)

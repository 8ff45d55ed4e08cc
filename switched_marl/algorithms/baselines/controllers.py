"""Zero control and switching LQR, and the base class of every model-based reference.

A model-based reference implements the :class:`~switched_marl.algorithms.base.Algorithm`
protocol with ``kind = "model-based"``: it knows the card's dynamics and costs (never its
``[reference]`` table, which it drops on construction), has no parameters to learn and is
run by :func:`~switched_marl.algorithms.baselines.run.run_model_based` as one evaluation
episode. Its compute (seconds in :meth:`act`) is reported beside its J.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, ClassVar

import numpy as np
import torch

from switched_marl.algorithms.base import MODEL_BASED, AlgorithmConfig
from switched_marl.algorithms.baselines.config import LQRConfig, ZeroConfig
from switched_marl.optimal.lqr import riccati_gains
from switched_marl.systems import SwitchedSystem

__all__ = ["LQR", "ModelBasedController", "Zero", "riccati_gains", "without_reference"]


def without_reference(system: SwitchedSystem) -> SwitchedSystem:
    """``system`` with its card's ``[reference]`` table removed (what a reference may see)."""
    card = {k: v for k, v in system.card.items() if k != "reference"}
    return dataclasses.replace(system, card=card)


class ModelBasedController:
    """Protocol plumbing shared by the model-based references (subclasses write
    :meth:`control`: float64 controls for float64 states at step ``k``)."""

    kind: ClassVar[str] = MODEL_BASED
    config_class: ClassVar[type[AlgorithmConfig]] = AlgorithmConfig

    def __init__(self, system: SwitchedSystem, config: AlgorithmConfig, *, seed: int = 0) -> None:
        self.system = without_reference(system)
        self.config = config
        self.seed = seed
        self.steps = 0
        self.compute_s = 0.0  # wall seconds in act
        self.cpu_s = 0.0  # this process's CPU seconds in act (less sensitive to a shared machine)
        self.max_step_s = 0.0

    def control(self, x: np.ndarray, k: int, region: int) -> np.ndarray:
        """The control ``(m,)`` at state ``x`` ``(n,)``, step ``k``, region index ``region``."""
        raise NotImplementedError

    def act(self, observation: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
        """Controls ``(B, m)`` for observations ``[x, t]`` ``(B, n+1)`` (timed)."""
        t0, c0 = time.perf_counter(), time.process_time()
        obs = np.asarray(observation.detach().cpu(), dtype=np.float64).reshape(
            -1, self.system.state_dim + 1
        )
        q = np.asarray(region.detach().cpu()).reshape(-1)
        N, dt = self.system.horizon, self.system.dt
        out = np.empty((obs.shape[0], self.system.control_dim))
        for b in range(obs.shape[0]):
            k = min(max(int(np.rint(obs[b, -1] / dt)), 0), N - 1)
            out[b] = self.control(obs[b, :-1], k, int(q[b]))
        step_s = time.perf_counter() - t0
        self.cpu_s += time.process_time() - c0
        self.steps += obs.shape[0]
        self.compute_s += step_s
        self.max_step_s = max(self.max_step_s, step_s)
        return torch.as_tensor(out, dtype=torch.float32)

    def exploration_policy(self, env: Any) -> Any:
        """Not available: a model-based reference collects nothing and never trains."""
        raise TypeError(
            f"{type(self).__name__} is a model-based reference: it does not train; run it "
            "with switched_marl.algorithms.baselines.run_model_based (switched-marl train "
            "and bench do)"
        )

    def observe(self, batch: Any) -> dict[str, float]:
        """Nothing to learn (see :meth:`exploration_policy`)."""
        return {}

    def agent_stats(self) -> dict[str, dict[str, int]]:
        """Steps controlled (one agent, ``"all"``)."""
        return {"all": {"turns": self.steps, "transitions": 0, "updates": 0}}

    def compute_stats(self) -> dict[str, Any]:
        """Compute spent in :meth:`act` so far: wall and CPU seconds, steps, the slowest step."""
        return {
            "steps": self.steps,
            "seconds": self.compute_s,
            "cpu_seconds": self.cpu_s,
            "seconds_per_step": self.compute_s / self.steps if self.steps else None,
            "max_step_seconds": self.max_step_s,
        }

    def state_dicts(self) -> dict[str, dict[str, torch.Tensor]]:
        """No parameters (an LQR returns its gains)."""
        return {}


class Zero(ModelBasedController):
    """``u = 0`` everywhere (clipped to the control box, which need not contain 0)."""

    config_class = ZeroConfig

    def control(self, x: np.ndarray, k: int, region: int) -> np.ndarray:
        """Zero, clipped into the control box."""
        s = self.system
        return np.clip(np.zeros(s.control_dim), s.u_low, s.u_high)


class LQR(ModelBasedController):
    """Switching LQR: the active region's finite-horizon Riccati feedback
    (:func:`riccati_gains`), saturated to the control box."""

    config_class = LQRConfig

    def __init__(self, system: SwitchedSystem, config: LQRConfig, *, seed: int = 0) -> None:
        super().__init__(system, config, seed=seed)
        self.K, self.kff = riccati_gains(self.system)

    def control(self, x: np.ndarray, k: int, region: int) -> np.ndarray:
        """``clip(-K x - kff)`` with the gains of ``region`` at step ``k``."""
        s = self.system
        u = -self.K[region, k] @ x - self.kff[region, k]
        return np.clip(u, s.u_low, s.u_high)

    def state_dicts(self) -> dict[str, dict[str, torch.Tensor]]:
        """The gains, per region."""
        return {
            name: {"K": torch.as_tensor(self.K[i]), "kff": torch.as_tensor(self.kff[i])}
            for i, name in enumerate(self.system.region_names)
        }

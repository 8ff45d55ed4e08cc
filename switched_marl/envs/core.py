"""The episode logic shared by the single-environment adapters (PettingZoo and Gymnasium).

:class:`Episode` holds one running episode over the numpy backend of the one simulator:
start-state choice, action validation (the documented treatment of bad actions), the
step with its reward, the horizon, and the trajectory kept for rendering. The adapters
only translate it into their APIs.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from switched_marl.catalogue import as_system
from switched_marl.systems import SwitchedSystem

__all__ = ["Episode", "as_system"]


class Episode:
    """One episode of a switched system (see the module docstring).

    Reward convention: each step returns ``-L_q(x_k, u_k) * dt``; the step that reaches
    the horizon also subtracts the terminal cost, so the undiscounted return is ``-J``.
    """

    def __init__(self, system: SwitchedSystem, random_x0: bool = False, x0: Any = None) -> None:
        if random_x0 and system.x0_distribution is None:
            raise ValueError(f"{system.id}: random_x0=True but the card has no x0_distribution")
        if random_x0 and x0 is not None:
            raise ValueError(f"{system.id}: give either x0 or random_x0=True, not both")
        self.system = system
        self.random_x0 = random_x0
        self.x0 = system.x0 if x0 is None else self._check_x0(x0, "x0")
        self.sim = system.simulator("numpy")
        n, m = system.state_dim, system.control_dim
        inf = np.full(n, np.inf, dtype=np.float32)
        self.observation_space = spaces.Box(
            low=np.concatenate([-inf, [0.0]]).astype(np.float32),
            high=np.concatenate([inf, [system.tf]]).astype(np.float32),
            dtype=np.float32,
        )
        self.action_space = spaces.Box(
            low=system.u_low.astype(np.float32),
            high=system.u_high.astype(np.float32),
            shape=(m,),
            dtype=np.float32,
        )
        self.x = np.asarray(system.x0, dtype=np.float64).reshape(1, n)
        self.k = 0
        self._set_region()
        self.trajectory: list[np.ndarray] = [self.x[0].copy()]
        self.renderer: Any = None

    def reset(self, rng: np.random.Generator, options: dict[str, Any] | None = None) -> None:
        """Start from ``options["x0"]``, else a random draw, else the fixed x0."""
        system = self.system
        if options and options.get("x0") is not None:
            x0 = self._check_x0(options["x0"], "options['x0']")
        elif self.random_x0:
            low, high = system.x0_distribution
            x0 = rng.uniform(low, high)
        else:
            x0 = self.x0
        self.x = np.array(x0, dtype=np.float64).reshape(1, system.state_dim)
        self.k = 0
        self._set_region()
        self.trajectory = [self.x[0].copy()]

    def _check_x0(self, value: Any, name: str) -> np.ndarray:
        x0 = np.asarray(value, dtype=np.float64)
        if x0.shape != (self.system.state_dim,) or not np.all(np.isfinite(x0)):
            raise ValueError(
                f"{self.system.id}: {name} must be {self.system.state_dim} finite numbers, "
                f"got {value!r}"
            )
        return x0

    def _set_region(self) -> None:
        # The region of the current state is needed anyway (it names the acting agent);
        # it is handed to the next simulator step so it is computed once per step.
        self._q = self.sim.region(self.x)
        self.region = int(self._q[0])

    @property
    def time(self) -> float:
        """Current time t = k * dt."""
        return self.k * self.system.dt

    @property
    def done(self) -> bool:
        """Whether the horizon has been reached."""
        return self.k >= self.system.horizon

    def observation(self) -> np.ndarray:
        """The observation (x, t) as float32."""
        obs = np.empty(self.system.state_dim + 1, dtype=np.float32)
        obs[:-1] = self.x[0]
        obs[-1] = self.time
        return obs

    def validate(self, action: Any, who: str) -> np.ndarray:
        """Check an action; return it as a clipped float64 ``(1, m)`` array.

        Raises ``ValueError`` naming ``who`` for a wrong shape or a NaN/infinite entry.
        Entries outside the bounds are clipped (documented in every card).
        """
        m = self.system.control_dim
        try:
            u = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"{self.system.id}: action of {who} must be {m} numbers, got {action!r}"
            ) from None
        if u.size != m or u.ndim > 1:
            raise ValueError(
                f"{self.system.id}: action of {who} must have shape ({m},), "
                f"got shape {u.shape}: {action!r}"
            )
        if not np.all(np.isfinite(u)):
            raise ValueError(f"{self.system.id}: action of {who} is not finite: {action!r}")
        return self.sim.clip(u.reshape(1, m))

    def step(self, u: np.ndarray) -> float:
        """Advance one step with a validated control; return the reward."""
        x_next, cost, _ = self.sim.step(self.x, u, self._q)
        reward = -float(cost[0])
        self.k += 1
        if self.k >= self.system.horizon:
            reward -= float(self.sim.terminal_cost(x_next)[0])
        self.x = x_next
        self._set_region()
        self.trajectory.append(self.x[0].copy())
        return reward

    def render_frame(self) -> np.ndarray:
        """An RGB frame of the region partition and the trajectory so far."""
        if self.renderer is None:
            from switched_marl.envs.render import PartitionRenderer

            self.renderer = PartitionRenderer(self.system)
        return self.renderer.frame(self.trajectory)

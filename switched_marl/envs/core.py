"""The episode logic shared by the single-environment adapters (PettingZoo and Gymnasium).

:class:`Episode` holds one running episode over the numpy backend of the one simulator:
start-state choice, action validation (the documented treatment of bad actions), the
step with its reward, the horizon, and the trajectory kept for rendering. The adapters
only translate it into their APIs.

Two rules shared by every adapter (the TorchRL env included) also live here:

- **The horizon is a termination** (:data:`HORIZON_SIGNALS`): at t = tf the problem ends
  (time is in the observation, the terminal cost is in the last reward), so every adapter
  reports ``terminated=True`` on step N by default. ``horizon_signal="truncated"`` restores
  the old time-limit signal for a user who wants it (learners then bootstrap past tf).
- **Bounded observations** (:func:`observation_bounds`): t in [0, tf] and every state
  coordinate in [-R, R], where R bounds ``|x_k|_2`` for k <= N from any start state of norm
  at most r0 under any controls in bounds (the Euler growth bound of
  :func:`switched_marl.optimal.model.euler_growth`). r0 is the largest norm of the card's
  domain box corners, its x0, its ``x0_distribution`` corners and a given ``x0``; a start
  state of larger norm is refused with a ``ValueError``, so the state never leaves the box.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from switched_marl.catalogue import as_system
from switched_marl.systems import SwitchedSystem

__all__ = [
    "HORIZON_SIGNALS",
    "Episode",
    "adapter_episode",
    "as_system",
    "check_horizon_signal",
    "observation_bounds",
    "start_radius",
]

#: What the step reaching the horizon reports: ``"terminated"`` (default) or ``"truncated"``.
HORIZON_SIGNALS = ("terminated", "truncated")


def check_horizon_signal(value: str, env_id: str) -> str:
    """Return ``value`` if it is one of :data:`HORIZON_SIGNALS`, else raise ``ValueError``."""
    if value not in HORIZON_SIGNALS:
        raise ValueError(
            f"{env_id}: horizon_signal must be 'terminated' or 'truncated', got {value!r}"
        )
    return value


def start_radius(system: SwitchedSystem, x0: Any = None) -> float:
    """r0: the largest norm of the domain box corners, x0, x0_distribution corners, ``x0``."""
    lo, hi = np.asarray(system.domain_low, float), np.asarray(system.domain_high, float)
    norms = [np.linalg.norm(np.maximum(np.abs(lo), np.abs(hi))), np.linalg.norm(system.x0)]
    if system.x0_distribution is not None:
        dlo, dhi = (np.asarray(b, float) for b in system.x0_distribution)
        norms.append(np.linalg.norm(np.maximum(np.abs(dlo), np.abs(dhi))))
    if x0 is not None:
        norms.append(np.linalg.norm(np.asarray(x0, float)))
    return float(max(norms))


def observation_bounds(system: SwitchedSystem, x0: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """float32 ``(low, high)`` of the observation ``(x, t)`` (see the module docstring).

    ``|x_N| <= f^N r0 + dt beta sum_{j<N} f^j`` with ``(f, beta)`` the Euler growth bound;
    the bound is rounded up (relative 1e-6), so float32 observations stay inside.
    """
    from switched_marl.optimal.model import euler_growth

    f, beta = euler_growth(system)
    r = start_radius(system, x0)
    for _ in range(int(system.horizon)):
        r = f * r + system.dt * beta
    bound = np.float32(r * (1.0 + 1e-6) + 1e-6)
    n = system.state_dim
    low = np.concatenate([np.full(n, -bound), [0.0]]).astype(np.float32)
    high = np.concatenate([np.full(n, bound), [system.tf]]).astype(np.float32)
    if not np.all(np.isfinite(high)):
        raise ValueError(f"{system.id}: the observation bound {r!r} overflows float32")
    return low, high


class Episode:
    """One episode of a switched system (see the module docstring).

    Reward convention: each step returns ``-L_q(x_k, u_k) * dt``; the step that reaches
    the horizon also subtracts the terminal cost, so the undiscounted return is ``-J``.
    ``horizon_signal`` says whether that step is a termination (default) or a truncation.
    """

    def __init__(
        self,
        system: SwitchedSystem,
        random_x0: bool = False,
        x0: Any = None,
        horizon_signal: str = "terminated",
    ) -> None:
        if random_x0 and system.x0_distribution is None:
            raise ValueError(f"{system.id}: random_x0=True but the card has no x0_distribution")
        if random_x0 and x0 is not None:
            raise ValueError(f"{system.id}: give either x0 or random_x0=True, not both")
        self.system = system
        self.random_x0 = random_x0
        self.horizon_signal = check_horizon_signal(horizon_signal, system.id)
        self.x0 = system.x0 if x0 is None else self._check_x0(x0, "x0")
        self.start_radius = start_radius(system, self.x0)
        self.sim = system.simulator("numpy")
        n, m = system.state_dim, system.control_dim
        low, high = observation_bounds(system, self.x0)
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float32)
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
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"{system.id}: options must be a dict or None, got {options!r}")
        if options and options.get("x0") is not None:
            x0 = self._check_x0(options["x0"], "options['x0']")
            if np.linalg.norm(x0) > self.start_radius:
                raise ValueError(
                    f"{system.id}: options['x0'] = {options['x0']!r} has norm "
                    f"{np.linalg.norm(x0):.6g} > {self.start_radius:.6g}, the largest start "
                    "the bounded observation space allows (pass x0= to the constructor)"
                )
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
        try:
            raw = np.asarray(value)
            x0 = raw.astype(np.float64) if raw.dtype.kind in "iuf" else None
        except (TypeError, ValueError):
            x0 = None
        if x0 is None or x0.shape != (self.system.state_dim,) or not np.all(np.isfinite(x0)):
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

    @property
    def terminated(self) -> bool:
        """The episode's ``terminated`` flag: the horizon, unless it is signalled as truncation."""
        return self.done and self.horizon_signal == "terminated"

    @property
    def truncated(self) -> bool:
        """The episode's ``truncated`` flag (only with ``horizon_signal="truncated"``)."""
        return self.done and self.horizon_signal == "truncated"

    def observation(self) -> np.ndarray:
        """The observation (x, t) as float32."""
        obs = np.empty(self.system.state_dim + 1, dtype=np.float32)
        obs[:-1] = self.x[0]
        obs[-1] = self.time
        return obs

    def validate(self, action: Any, who: str) -> np.ndarray:
        """Check an action; return it as a clipped float64 ``(1, m)`` array.

        Raises ``ValueError`` naming ``who`` for a wrong shape, a NaN/infinite entry, or
        anything but real numbers (strings, bools and complex numbers are refused).
        Entries outside the bounds are clipped (documented in every card).
        """
        m = self.system.control_dim
        try:
            raw = np.asarray(action)
            # real numbers only: a string, bool or complex would be converted silently
            if raw.dtype.kind not in "iuf":
                raise TypeError(raw.dtype)
            u = raw.astype(np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"{self.system.id}: action of {who} must be {m} real numbers (int or float), "
                f"got {action!r}"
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


def adapter_episode(
    metadata: dict[str, Any],
    env: str | SwitchedSystem,
    render_mode: str | None,
    random_x0: bool,
    x0: Any,
    horizon_signal: str,
) -> Episode:
    """The :class:`Episode` an env adapter (AEC, parallel, Gymnasium) runs on, after checking
    ``render_mode`` against the adapter's ``metadata``."""
    if render_mode is not None and render_mode not in metadata["render_modes"]:
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
    return Episode(as_system(env), random_x0=random_x0, x0=x0, horizon_signal=horizon_signal)

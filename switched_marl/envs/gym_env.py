"""Gymnasium view: the single-agent control problem (one controller, whatever the region).

| | |
|---|---|
| Observation | ``Box`` float32 ``[x_1, ..., x_n, t]``, t = k dt in [0, tf], each x_i in [-R, R] (the Euler growth bound, ``switched_marl.envs.core.observation_bounds``) |
| Action | ``Box(u_low, u_high, (m,))`` float32; out-of-range entries are clipped; NaN, infinite or wrongly shaped actions raise ``ValueError`` |
| Reward | ``-L_q(x, u) dt``, minus the terminal cost on the last step; the return is ``-J`` |
| Start | the card's x0; ``reset(options={"x0": ...})`` (norm at most the bound's start radius); ``random_x0=True`` draws from the card's ``x0_distribution`` |
| Episode end | terminated after N = tf / dt steps (t = tf ends the problem: no bootstrap past it); ``horizon_signal="truncated"`` reports a truncation instead; stepping after the end raises |
| Info | ``{"region": index, "region_name": name, "step": k}`` of the state after the step |

Registered as ``switched_marl/<ID>`` for every catalogue id, e.g.
``gymnasium.make("switched_marl/FO-v0")`` after ``import switched_marl.envs``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from switched_marl.catalogue import env_ids
from switched_marl.envs.core import adapter_episode
from switched_marl.systems import SwitchedSystem

__all__ = ["SwitchedControlEnv", "register_envs"]

NAMESPACE = "switched_marl"


class SwitchedControlEnv(gym.Env):
    """Single-agent Gymnasium env of one switched system (see the module docstring).

    Args:
        env: catalogue id or loaded ``SwitchedSystem``.
        render_mode: ``None`` or ``"rgb_array"``.
        random_x0: draw the start state from the card's ``x0_distribution``.
        x0: a fixed start state replacing the card's (for every reset without options).
        horizon_signal: ``"terminated"`` (default) or ``"truncated"``: what step N reports.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        env: str | SwitchedSystem = "FO-v0",
        render_mode: str | None = None,
        random_x0: bool = False,
        x0: Any = None,
        horizon_signal: str = "terminated",
    ) -> None:
        self._episode = adapter_episode(
            self.metadata, env, render_mode, random_x0, x0, horizon_signal
        )
        self.system = self._episode.system
        self.render_mode = render_mode
        self.observation_space = self._episode.observation_space
        self.action_space = self._episode.action_space

    def _info(self) -> dict[str, Any]:
        q = self._episode.region
        return {"region": q, "region_name": self.system.region_names[q], "step": self._episode.k}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``options={"x0": ...}`` forces the start state."""
        super().reset(seed=seed)
        self._episode.reset(self.np_random, options)
        return self._episode.observation(), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply ``action``; returns ``(obs, reward, terminated, truncated, info)``."""
        if self._episode.done:
            raise RuntimeError(f"{self.system.id}: step() after the horizon; call reset()")
        u = self._episode.validate(action, "the controller")
        reward = self._episode.step(u)
        ep = self._episode
        return ep.observation(), reward, ep.terminated, ep.truncated, self._info()

    @property
    def state_vector(self) -> np.ndarray:
        """The current float64 state x (a copy)."""
        return self._episode.x[0].copy()

    def render(self) -> np.ndarray | None:
        """An RGB frame of the partition and the trajectory so far."""
        return None if self.render_mode is None else self._episode.render_frame()


def register_envs() -> list[str]:
    """Register every catalogue env with Gymnasium as ``switched_marl/<ID>``; return ids."""
    ids = []
    for env_id in env_ids():
        gym_id = f"{NAMESPACE}/{env_id}"
        if gym_id not in gym.registry:
            gym.register(
                id=gym_id,
                entry_point="switched_marl.envs.gym_env:SwitchedControlEnv",
                kwargs={"env": env_id},
                max_episode_steps=None,
                disable_env_checker=False,
            )
        ids.append(gym_id)
    return ids

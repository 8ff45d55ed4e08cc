"""PettingZoo parallel view: every region submits an action each step, only the active one acts.

The same episode as the AEC view (:mod:`switched_marl.envs.aec`; both are
:class:`~switched_marl.envs.agents.RegionAgents` over one :class:`Episode`), in the
Parallel API, so SuperSuit's vector constructors and Parallel-API MARL libraries apply.

| | |
|---|---|
| Agents | the card's region names (``system.region_names``); all live until the horizon |
| Observation (every agent) | ``Box`` float32 ``[x_1, ..., x_n, t, active]``: the AEC observation and a last entry 1.0 for the agent of the current region, 0.0 for the others |
| Action | ``Box(u_low, u_high, (m,))`` float32 from every live agent; only the active agent's action is used (validated and clipped as in the AEC view); the others' are ignored, whatever their value, and may be left out |
| Reward | team reward ``-L_q(x, u) dt`` (minus the terminal cost on step N) to every agent, so each agent's return is ``-J`` |
| Episode end | every agent is terminated on step N = tf / dt (``horizon_signal="truncated"``: truncated) and leaves ``agents`` |
| Info | ``{"region": index of the active region, "step": k, "active": bool}`` per agent |

Action masks: PettingZoo documents ``"action_mask"`` (a binary vector over actions) for
discrete spaces only; a continuous ``Box`` action is used whole or not at all, so its mask
is the one flag ``active`` (in the observation and the info). No ``"action_mask"`` key is
set: PettingZoo's tests would hand it to ``Box.sample``, which refuses masks.

Checked by ``pettingzoo.test.parallel_api_test``; equal to the AEC view on the same
actions (``tests/test_parallel_env.py``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from switched_marl.envs.agents import RegionAgents
from switched_marl.systems import SwitchedSystem

__all__ = ["SwitchedParallelEnv", "parallel_env"]


class SwitchedParallelEnv(RegionAgents, ParallelEnv):
    """Simultaneous-action view of one switched system (see the module docstring).

    Args:
        env: catalogue id, path to a ``.toml`` card, or a loaded ``SwitchedSystem``.
        render_mode: ``None`` or ``"rgb_array"``.
        random_x0: draw the start state from the card's ``x0_distribution``.
        x0: a fixed start state replacing the card's (for every reset without options).
        horizon_signal: ``"terminated"`` (default) or ``"truncated"``: what step N reports.
    """

    metadata = {
        "name": "switched_marl_parallel_v0",
        "render_modes": ["rgb_array"],
        "render_fps": 20,
    }

    def __init__(
        self,
        env: str | SwitchedSystem = "FO-v0",
        render_mode: str | None = None,
        random_x0: bool = False,
        x0: Any = None,
        horizon_signal: str = "terminated",
    ) -> None:
        self._init_agents(env, render_mode, random_x0, x0, horizon_signal)
        base = self._episode.observation_space
        space = spaces.Box(
            low=np.append(base.low, np.float32(0.0)),
            high=np.append(base.high, np.float32(1.0)),
            dtype=np.float32,
        )
        self.observation_spaces = dict.fromkeys(self.possible_agents, space)

    def _observations(self) -> dict[str, np.ndarray]:
        base = self._episode.observation()
        acting = self.acting_agent
        return {a: np.append(base, np.float32(a == acting)) for a in self.agents}

    def _infos(self) -> dict[str, dict[str, Any]]:
        info, acting = self._shared_info(), self.acting_agent
        return {a: {**info, "active": a == acting} for a in self.agents}

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Start an episode; ``options={"x0": ...}`` forces the start state."""
        self._reset_episode(seed, options)
        return self._observations(), self._infos()

    def step(self, actions: dict[str, Any]) -> tuple[dict[str, Any], ...]:
        """Apply the active agent's action; returns (obs, rewards, terminations,
        truncations, infos), each a dict over the agents live before the step."""
        if not self.agents:
            raise RuntimeError(f"{self.system.id}: step() after the horizon; call reset()")
        acting = self.acting_agent
        if not isinstance(actions, dict):
            raise ValueError(
                f"{self.system.id}: actions must be a dict of agent -> action, got {actions!r}"
            )
        if acting not in actions or actions[acting] is None:
            raise ValueError(
                f"{self.system.id}: agent {acting!r} is active and must submit an action; "
                f"got actions for {sorted(actions)}"
            )
        u = self._episode.validate(actions[acting], f"agent {acting!r}")
        reward = self._episode.step(u)
        ep = self._episode
        observations, infos = self._observations(), self._infos()
        rewards = dict.fromkeys(self.agents, reward)
        terminations = dict.fromkeys(self.agents, ep.terminated)
        truncations = dict.fromkeys(self.agents, ep.truncated)
        if ep.done:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The global state: the AEC observation ``(x, t)`` as float32."""
        return self._episode.observation()


def parallel_env(env: str | SwitchedSystem = "FO-v0", **kwargs: Any) -> SwitchedParallelEnv:
    """Build the parallel view of ``env`` (PettingZoo's ``parallel_env()`` convention)."""
    return SwitchedParallelEnv(env, **kwargs)

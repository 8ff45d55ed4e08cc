"""PettingZoo AEC view: every region is an agent, and only the region of the state acts.

Agents are the card's regions, in card order. ``agent_selection`` is always the region that
contains the current state (by the card's boundary-ownership rule), so an agent may act
many turns in a row or never. Only its action moves the system.

| | |
|---|---|
| Agents | the card's region names (``system.region_names``) |
| Observation (every agent) | ``Box`` float32 ``[x_1, ..., x_n, t]``, t = k dt in [0, tf], each x_i in [-R, R] (R: the Euler growth bound, ``switched_marl.envs.core.observation_bounds``) |
| Action | ``Box(u_low, u_high, (m,))`` float32; out-of-range entries are clipped; a NaN or infinite entry, or a wrong shape, raises ``ValueError`` naming the agent |
| Reward | team reward ``-L_q(x, u) dt`` to every agent each step, minus the terminal cost on the last step; ``last()`` gives an agent the reward accrued since its previous turn, and every agent's episode return is ``-J`` |
| Start | the card's x0; ``reset(options={"x0": ...})`` forces one (of norm at most the bound's start radius); ``random_x0=True`` draws from the card's ``x0_distribution`` with ``self.np_random`` |
| Episode end | all agents are terminated together after N = tf / dt steps (t = tf ends the problem) and then leave through ``step(None)``; ``horizon_signal="truncated"`` truncates them instead |
| Info | ``{"region": index of the acting region, "step": k}`` |

Checked by ``pettingzoo.test.api_test`` and ``seed_test`` for every catalogue env.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pettingzoo import AECEnv

from switched_marl.envs.agents import RegionAgents
from switched_marl.systems import SwitchedSystem

__all__ = ["SwitchedAECEnv", "aec_env"]


class SwitchedAECEnv(RegionAgents, AECEnv):
    """Turn-taking multi-agent view of one switched system (see the module docstring).

    Args:
        env: catalogue id (``"FO-v0"``) or a loaded ``SwitchedSystem``.
        render_mode: ``None`` or ``"rgb_array"`` (the partition and the trajectory so far).
        random_x0: draw the start state from the card's ``x0_distribution``.
        x0: a fixed start state replacing the card's (for every reset without options).
        horizon_signal: ``"terminated"`` (default) or ``"truncated"``: what step N reports.
    """

    metadata = {
        "name": "switched_marl_aec_v0",
        "render_modes": ["rgb_array"],
        # The parallel view is :func:`switched_marl.envs.parallel.parallel_env`, not
        # aec_to_parallel: that conversion assumes agents act in a fixed cycle.
        "is_parallelizable": False,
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
        super().__init__()
        self._init_agents(env, render_mode, random_x0, x0, horizon_signal)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        """Start an episode; see the module docstring for ``options``."""
        self._reset_episode(seed, options)
        self.rewards = dict.fromkeys(self.agents, 0.0)
        self._cumulative_rewards = dict.fromkeys(self.agents, 0.0)
        self.terminations = dict.fromkeys(self.agents, False)
        self.truncations = dict.fromkeys(self.agents, False)
        self._set_infos()
        self.agent_selection = self.acting_agent

    def _set_infos(self) -> None:
        info = self._shared_info()
        self.infos = {agent: dict(info) for agent in self.agents}

    def observe(self, agent: str) -> np.ndarray:
        """Observation (x, t) of ``agent`` (all agents observe the full state)."""
        return self._episode.observation()

    def step(self, action: Any) -> None:
        """Apply the acting agent's action (``None`` for a truncated agent leaving)."""
        agent = self.agent_selection
        if self.truncations[agent] or self.terminations[agent]:
            self._was_dead_step(action)
            return
        if action is None:
            raise ValueError(f"{self.system.id}: agent {agent!r} is acting; got action None")
        u = self._episode.validate(action, f"agent {agent!r}")
        self._cumulative_rewards[agent] = 0.0
        reward = self._episode.step(u)
        self.rewards = dict.fromkeys(self.agents, reward)
        if self._episode.done:
            self.terminations = dict.fromkeys(self.agents, self._episode.terminated)
            self.truncations = dict.fromkeys(self.agents, self._episode.truncated)
        self._set_infos()
        self.agent_selection = self.acting_agent
        self._accumulate_rewards()


def aec_env(env: str | SwitchedSystem = "FO-v0", **kwargs: Any) -> AECEnv:
    """The AEC env of ``env`` behind PettingZoo's ``OrderEnforcingWrapper`` (PettingZoo's
    ``env()`` factory convention): stepping or observing before ``reset`` is a clear error.
    :class:`SwitchedAECEnv` itself is the raw env, for fast paths that manage the order."""
    from pettingzoo.utils.wrappers import OrderEnforcingWrapper

    return OrderEnforcingWrapper(SwitchedAECEnv(env, **kwargs))

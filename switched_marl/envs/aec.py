"""PettingZoo AEC view: every region is an agent, and only the region of the state acts.

Agents are the card's regions, in card order. ``agent_selection`` is always the region that
contains the current state (by the card's boundary-ownership rule), so an agent may act
many turns in a row or never. Only its action moves the system.

| | |
|---|---|
| Agents | the card's region names (``system.region_names``) |
| Observation (every agent) | ``Box`` float32 ``[x_1, ..., x_n, t]``, t = k dt in [0, tf] |
| Action | ``Box(u_low, u_high, (m,))`` float32; out-of-range entries are clipped; a NaN or infinite entry, or a wrong shape, raises ``ValueError`` naming the agent |
| Reward | team reward ``-L_q(x, u) dt`` to every agent each step, minus the terminal cost on the last step; ``last()`` gives an agent the reward accrued since its previous turn, and every agent's episode return is ``-J`` |
| Start | the card's x0; ``reset(options={"x0": ...})`` forces one; ``random_x0=True`` draws from the card's ``x0_distribution`` with ``self.np_random`` |
| Episode end | all agents are truncated together after N = tf / dt steps (never terminated) and then leave through ``step(None)`` |
| Info | ``{"region": index of the acting region, "step": k}`` |

Checked by ``pettingzoo.test.api_test`` and ``seed_test`` for every catalogue env.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.utils import seeding
from pettingzoo import AECEnv

from switched_marl.envs.core import Episode, as_system
from switched_marl.systems import SwitchedSystem

__all__ = ["SwitchedAECEnv", "aec_env"]


class SwitchedAECEnv(AECEnv):
    """Turn-taking multi-agent view of one switched system (see the module docstring).

    Args:
        env: catalogue id (``"FO-v0"``) or a loaded ``SwitchedSystem``.
        render_mode: ``None`` or ``"rgb_array"`` (the partition and the trajectory so far).
        random_x0: draw the start state from the card's ``x0_distribution``.
        x0: a fixed start state replacing the card's (for every reset without options).
    """

    metadata = {
        "name": "switched_marl_aec_v0",
        "render_modes": ["rgb_array"],
        "is_parallelizable": False,
        "render_fps": 20,
    }

    def __init__(
        self,
        env: str | SwitchedSystem = "FO-v0",
        render_mode: str | None = None,
        random_x0: bool = False,
        x0: Any = None,
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.system = as_system(env)
        self.render_mode = render_mode
        self._episode = Episode(self.system, random_x0=random_x0, x0=x0)
        self.possible_agents = list(self.system.region_names)
        self.observation_spaces = dict.fromkeys(
            self.possible_agents, self._episode.observation_space
        )
        self.action_spaces = dict.fromkeys(self.possible_agents, self._episode.action_space)
        self.np_random, self.np_random_seed = seeding.np_random(None)
        self.agents: list[str] = []

    def observation_space(self, agent: str) -> Any:
        """The observation space of ``agent`` (the same object for every agent)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> Any:
        """The action space of ``agent`` (the same object for every agent)."""
        return self.action_spaces[agent]

    @property
    def state_vector(self) -> np.ndarray:
        """The current float64 state x (a copy)."""
        return self._episode.x[0].copy()

    @property
    def step_count(self) -> int:
        """Steps taken in this episode."""
        return self._episode.k

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        """Start an episode; see the module docstring for ``options``."""
        if seed is not None:
            self.np_random, self.np_random_seed = seeding.np_random(seed)
        self._episode.reset(self.np_random, options)
        self.agents = list(self.possible_agents)
        self.rewards = dict.fromkeys(self.agents, 0.0)
        self._cumulative_rewards = dict.fromkeys(self.agents, 0.0)
        self.terminations = dict.fromkeys(self.agents, False)
        self.truncations = dict.fromkeys(self.agents, False)
        self._set_infos()
        self.agent_selection = self.possible_agents[self._episode.region]

    def _set_infos(self) -> None:
        info = {"region": self._episode.region, "step": self._episode.k}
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
            self.truncations = dict.fromkeys(self.agents, True)
        self._set_infos()
        self.agent_selection = self.possible_agents[self._episode.region]
        self._accumulate_rewards()

    def render(self) -> np.ndarray | None:
        """An RGB frame of the partition and the trajectory (``render_mode="rgb_array"``)."""
        return None if self.render_mode is None else self._episode.render_frame()

    def close(self) -> None:
        """Release the renderer."""
        self._episode.renderer = None


def aec_env(env: str | SwitchedSystem = "FO-v0", **kwargs: Any) -> SwitchedAECEnv:
    """Build the AEC env of ``env`` (PettingZoo's ``env()`` factory convention)."""
    return SwitchedAECEnv(env, **kwargs)

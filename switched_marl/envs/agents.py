"""What the two PettingZoo views share: agents = regions, their spaces, seeding, rendering.

:class:`RegionAgents` is mixed into the AEC view (:mod:`switched_marl.envs.aec`) and the
parallel view (:mod:`switched_marl.envs.parallel`), so both hold one :class:`Episode` of
the one simulator and differ only in how actions come in and results go out.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.utils import seeding

from switched_marl.envs.core import adapter_episode
from switched_marl.systems import SwitchedSystem

__all__ = ["RegionAgents"]


class RegionAgents:
    """Agents = the card's regions in card order, over one :class:`Episode`."""

    metadata: dict[str, Any]

    def _init_agents(
        self,
        env: str | SwitchedSystem,
        render_mode: str | None,
        random_x0: bool,
        x0: Any,
        horizon_signal: str,
    ) -> None:
        self._episode = adapter_episode(
            self.metadata, env, render_mode, random_x0, x0, horizon_signal
        )
        self.system = self._episode.system
        self.render_mode = render_mode
        self.horizon_signal = self._episode.horizon_signal
        self.possible_agents = list(self.system.region_names)
        self.observation_spaces = dict.fromkeys(
            self.possible_agents, self._episode.observation_space
        )
        self.action_spaces = dict.fromkeys(self.possible_agents, self._episode.action_space)
        self.np_random, self.np_random_seed = seeding.np_random(None)
        self.agents: list[str] = []

    def observation_space(self, agent: str) -> Any:
        """The observation space of ``agent`` (the same object for every agent)."""
        return self.observation_spaces[self._known(agent)]

    def action_space(self, agent: str) -> Any:
        """The action space of ``agent`` (the same object for every agent)."""
        return self.action_spaces[self._known(agent)]

    def _known(self, agent: Any) -> str:
        """``agent`` if it is one of this env's agents, else ``ValueError`` naming them."""
        if not isinstance(agent, str) or agent not in self.observation_spaces:
            raise ValueError(
                f"{self.system.id}: no agent {agent!r} (agents: {', '.join(self.possible_agents)})"
            )
        return agent

    @property
    def state_vector(self) -> np.ndarray:
        """The current float64 state x (a copy)."""
        return self._episode.x[0].copy()

    @property
    def step_count(self) -> int:
        """Steps taken in this episode."""
        return self._episode.k

    @property
    def acting_agent(self) -> str:
        """The agent of the region that contains the current state."""
        return self.possible_agents[self._episode.region]

    def _reset_episode(self, seed: int | None, options: dict[str, Any] | None) -> None:
        if seed is not None:
            self.np_random, self.np_random_seed = seeding.np_random(seed)
        self._episode.reset(self.np_random, options)
        self.agents = list(self.possible_agents)

    def _shared_info(self) -> dict[str, Any]:
        return {"region": self._episode.region, "step": self._episode.k}

    def render(self) -> np.ndarray | None:
        """An RGB frame of the partition and the trajectory (``render_mode="rgb_array"``)."""
        return None if self.render_mode is None else self._episode.render_frame()

    def close(self) -> None:
        """Release the renderer."""
        self._episode.renderer = None

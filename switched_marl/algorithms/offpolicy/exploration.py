"""The Ornstein-Uhlenbeck exploration noise of a row-native core (``exploration = "ou"``):
one process per (row, env copy, learner), TorchRL's ``OrnsteinUhlenbeckProcessModule``
step, restarted from 0 at every episode start."""

from __future__ import annotations

import math

import torch

__all__ = ["OUNoise"]


class OUNoise:
    """``n_k = n_{k-1} - theta n_{k-1} dt + sigma sqrt(dt) W_k`` per (row, copy, learner).

    Args:
        sigma: ``(R, m)``: each row's ``sigma`` per control dimension (``noise`` times the
            control range).
        theta: the mean-reversion rate in 1/s.
        dt: the card's time step.
        n_agents: learners per row; each has its own process, all of a row's advance at
            every step, and the active one's is added to the action.
    """

    def __init__(self, sigma: torch.Tensor, theta: float, dt: float, n_agents: int) -> None:
        self.sigma, self.theta, self.dt, self.n_agents = sigma, float(theta), float(dt), n_agents
        #: the processes' values, ``(R, copies, n_agents, m)`` (None until the first step)
        self.state: torch.Tensor | None = None

    def step(
        self,
        r: int,
        generator: torch.Generator,
        active: torch.Tensor,
        start: torch.Tensor,
        dtype: torch.dtype,
    ) -> torch.Tensor:
        """Advance row ``r``'s processes one step (``start``: the env copies at an episode
        start, restarted from 0 first) with draws from ``generator``; the active
        learner's value per copy, ``(copies, m)``."""
        copies, m = active.shape[0], self.sigma.shape[-1]
        shape = (self.sigma.shape[0], copies, self.n_agents, m)
        if self.state is None or self.state.shape != shape:
            self.state = torch.zeros(shape, dtype=dtype)
        prev = torch.where(start.view(-1, 1, 1), 0.0, self.state[r])
        eps = torch.randn((copies, self.n_agents, m), generator=generator, dtype=dtype)
        new = prev - self.theta * prev * self.dt + self.sigma[r] * math.sqrt(self.dt) * eps
        self.state[r] = new
        return new[torch.arange(copies), active]

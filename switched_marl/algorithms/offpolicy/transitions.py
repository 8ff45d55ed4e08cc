"""From collected multi-group batches to per-agent replay transitions.

A collected batch has one of the PettingZoo wrapper's two layouts, described by an
:class:`EnvLayout` (``EnvLayout.of(env, region_names)`` reads it from the env's
``group_map``):

- ``"one_group_per_agent"`` (the wrapper's AEC default): one group per region, named as
  the region, each entry with a group dimension 1 and a ``mask`` marking the acting region;
- ``"all_in_one_group"`` (``MarlGroupMapType.ALL_IN_ONE_GROUP``): one group (``"agents"``)
  with an agent dimension R, agent i = region i, ``mask`` of shape ``(..., R)``.

:func:`read_steps` turns either into the same plain per-step tensors (:class:`Steps`; the
stacked layout is read without a loop over regions) and :class:`TransitionBuilder` turns
those into each agent's transitions, in one of two ways:

- ``"step"`` (DDPG, SMADDPG): every environment step is one transition
  ``(x_k, u_k, r_k, x_{k+1})`` of the agent that acted at step k.
- ``"own_turn"`` (IDDPG, AEC semantics): agent i's transition runs from one of its turns
  to its next turn: ``(x_k, u_k, sum_j gamma^j r_{k+j}, x_{k'})`` with k' its next turn,
  or the horizon if it gets none. The bootstrap discount is then ``gamma^(k'-k)``, so the
  transition carries its own ``("next", "discount")``. Pending transitions survive from one
  collected batch to the next.

Finite horizon: ``("next", "terminated")`` is the env's own flag (the suite's envs set it
at t = tf, where there is no future, so the target does not bootstrap there); ``done``
only ends episodes (own-turn transitions and n-step windows never span two).

Transition keys: ``observation``, ``action``, ``("next", "observation")``,
``("next", "reward")`` (1), ``("next", "done")`` (1), ``("next", "terminated")`` (1),
``("next", "discount")`` (1) and ``("next", "region")`` (the region of the next state).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.transforms import MultiStepTransform

from switched_marl.algorithms.base import EnvLayout

__all__ = ["EnvLayout", "Steps", "TransitionBuilder", "read_steps", "step_keys"]


def _as_layout(groups: EnvLayout | Sequence[str]) -> EnvLayout:
    if isinstance(groups, EnvLayout):
        return groups
    if isinstance(groups, str):
        raise ValueError(f"expected an EnvLayout or a list of group names, got {groups!r}")
    return EnvLayout.per_agent(list(groups))


@dataclass
class Steps:
    """Per-step tensors of a collected batch, all with leading shape ``(B, T)``."""

    observation: torch.Tensor  # (B, T, n+1)
    action: torch.Tensor  # (B, T, m), the acting region's action
    active: torch.Tensor  # (B, T) int64, index of the acting region
    reward: torch.Tensor  # (B, T) team reward
    next_observation: torch.Tensor  # (B, T, n+1)
    next_region: torch.Tensor  # (B, T) int64, region of the next state
    done: torch.Tensor  # (B, T) bool, the step reached the horizon
    terminated: torch.Tensor | None = None  # (B, T) bool, the env's flag; None: = done

    def __post_init__(self) -> None:
        if self.terminated is None:
            self.terminated = self.done


def step_keys(groups: EnvLayout | Sequence[str]) -> list[tuple[str, ...]]:
    """The entries of a collected batch that :func:`read_steps` reads.

    ``groups`` is an :class:`EnvLayout`, or (one group per agent) the region groups'
    names in card order.
    """
    layout = _as_layout(groups)
    groups = list(layout.groups)
    g0 = groups[0]
    keys: list[tuple[str, ...]] = [(g0, "observation"), ("next", g0, "observation")]
    keys += [("next", g0, "reward"), ("next", "done"), ("next", "terminated")]
    for g in groups:
        keys += [(g, "mask"), (g, "action"), ("next", g, "mask")]
    return keys


def read_steps(batch: TensorDictBase, groups: EnvLayout | Sequence[str]) -> Steps:
    """Extract :class:`Steps` from a collected batch (shape ``[T]`` or ``[B, T]``).

    ``groups`` is an :class:`EnvLayout`, or (one group per agent) the region groups'
    names in card order. Both layouts give the same :class:`Steps` for the same
    trajectory.
    """
    layout = _as_layout(groups)
    if batch.ndim == 1:
        batch = batch.unsqueeze(0)
    if layout.is_stacked:
        return _read_stacked(batch, layout)
    groups = list(layout.groups)
    g0 = groups[0]
    masks = torch.stack([batch[g, "mask"].reshape(*batch.shape) for g in groups], dim=-1)
    active = masks.to(torch.int64).argmax(-1)
    actions = torch.stack([batch[g, "action"][..., 0, :] for g in groups], dim=-2)
    action = actions.gather(-2, active[..., None, None].expand(*active.shape, 1, actions.shape[-1]))
    next_td = batch["next"]
    next_masks = torch.stack([next_td[g, "mask"].reshape(*batch.shape) for g in groups], dim=-1)
    return Steps(
        observation=batch[g0, "observation"][..., 0, :],
        action=action[..., 0, :],
        active=active,
        reward=next_td[g0, "reward"].reshape(*batch.shape),
        next_observation=next_td[g0, "observation"][..., 0, :],
        next_region=next_masks.to(torch.int64).argmax(-1),
        done=next_td["done"].reshape(*batch.shape),
        terminated=next_td["terminated"].reshape(*batch.shape),
    )


def _read_stacked(batch: TensorDictBase, layout: EnvLayout) -> Steps:
    # One group, agent dimension R right after the batch dims: no loop over regions.
    g, r, shape = layout.groups[0], layout.n_agents, batch.shape
    active = batch[g, "mask"].reshape(*shape, r).to(torch.int64).argmax(-1)
    actions = batch[g, "action"]  # (B, T, R, m)
    m = actions.shape[-1]
    action = actions.gather(-2, active[..., None, None].expand(*shape, 1, m))
    next_td = batch["next"]
    next_mask = next_td[g, "mask"].reshape(*shape, r)
    return Steps(
        observation=batch[g, "observation"][..., 0, :],
        action=action[..., 0, :],
        active=active,
        reward=next_td[g, "reward"][..., 0, :].reshape(*shape),
        next_observation=next_td[g, "observation"][..., 0, :],
        next_region=next_mask.to(torch.int64).argmax(-1),
        done=next_td["done"].reshape(*shape),
        terminated=next_td["terminated"].reshape(*shape),
    )


def _transitions(
    obs: torch.Tensor,
    act: torch.Tensor,
    reward: torch.Tensor,
    next_obs: torch.Tensor,
    done: torch.Tensor,
    discount: torch.Tensor,
    next_region: torch.Tensor,
) -> TensorDict:
    done = done.reshape(-1, 1).to(torch.bool)
    return TensorDict(
        {
            "observation": obs,
            "action": act,
            "next": {
                "observation": next_obs,
                "reward": reward.reshape(-1, 1).to(torch.float32),
                "done": done,
                "terminated": done.clone(),
                "discount": discount.reshape(-1, 1).to(torch.float32),
                "region": next_region.reshape(-1),
            },
        },
        batch_size=[obs.shape[0]],
    )


class TransitionBuilder:
    """Build each agent's transitions from :class:`Steps` (see the module docstring).

    Args:
        n_agents: number of learners (1 for a single agent over the whole state space).
        mode: ``"step"`` or ``"own_turn"``.
        gamma: discount factor.
        n_steps: ``"step"`` mode only: 1 (default) gives one-step transitions; ``n > 1``
            gives n-step ones from TorchRL's ``MultiStepTransform``, applied to every env
            copy's stream of steps (so they span collected batches): the transition of
            step k, owned by the agent that acted at k, is ``(x_k, u_k, sum_{j<L}
            gamma^j r_{k+j}, x_{k+L})`` with ``L = min(n, steps to the horizon)``, the
            bootstrap discount ``gamma^L`` and ``terminated`` when ``k + L`` is the
            horizon. A step's transition is emitted once the n - 1 steps after it are
            collected (the last n - 1 steps of a run are never emitted).
    """

    def __init__(self, n_agents: int, mode: str, gamma: float, n_steps: int = 1) -> None:
        if mode not in ("step", "own_turn"):
            raise ValueError(f"transitions must be 'step' or 'own_turn', got {mode!r}")
        if int(n_steps) != n_steps or n_steps < 1:
            raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
        if mode == "own_turn" and n_steps != 1:
            raise ValueError(
                f"n_steps={n_steps!r} applies to 'step' transitions; 'own_turn' transitions "
                "already run from a turn to the next"
            )
        self.n_agents, self.mode, self.gamma = n_agents, mode, gamma
        self.n_steps = int(n_steps)
        self._pending: dict[str, torch.Tensor] | None = None
        self._multi: MultiStepTransform | None = None
        if self.n_steps > 1:
            self._multi = MultiStepTransform(self.n_steps, gamma)

    def agent_of(self, active: torch.Tensor) -> torch.Tensor:
        """The learner owning each step: the acting region, or 0 for a single agent."""
        return active if self.n_agents > 1 else torch.zeros_like(active)

    def __call__(self, steps: Steps) -> list[TensorDict | None]:
        """Transitions completed by ``steps``, one entry per agent (``None``: none)."""
        td, agent, _ = self.build(steps)
        out: list[TensorDict | None] = []
        for i in range(self.n_agents):
            sel = agent == i
            out.append(td[sel] if td is not None and bool(sel.any()) else None)
        return out

    def build(self, steps: Steps) -> tuple[TensorDict | None, torch.Tensor, torch.Tensor]:
        """All transitions completed by ``steps``, in the order they complete, with the
        agent that owns each and the env copy (row of ``steps``) it comes from.

        Split by agent, this is :meth:`__call__`'s output (each agent's transitions keep
        their order). The lockstep trainer routes them by ``(copy, agent)`` instead.
        """
        if self.mode == "step":
            return self._by_step(steps)
        return self._by_turn(steps)

    def _by_step(self, s: Steps) -> tuple[TensorDict | None, torch.Tensor, torch.Tensor]:
        if self._multi is not None:
            return self._by_n_steps(s)
        agent = self.agent_of(s.active).reshape(-1)
        n_envs, horizon = s.active.shape
        flat = _transitions(
            s.observation.reshape(agent.numel(), -1),
            s.action.reshape(agent.numel(), -1),
            s.reward.reshape(-1),
            s.next_observation.reshape(agent.numel(), -1),
            s.terminated.reshape(-1),
            torch.full((agent.numel(),), self.gamma),
            s.next_region.reshape(-1),
        )
        return flat, agent, torch.arange(n_envs).repeat_interleave(horizon)

    def _by_n_steps(self, s: Steps) -> tuple[TensorDict | None, torch.Tensor, torch.Tensor]:
        n_envs, horizon = s.active.shape
        done = s.done.reshape(n_envs, horizon, 1).to(torch.bool)
        stream = TensorDict(
            {
                "observation": s.observation,
                "action": s.action,
                "agent": self.agent_of(s.active),
                "copy": torch.arange(n_envs)[:, None].expand(n_envs, horizon),
                "next": {
                    "observation": s.next_observation,
                    "reward": s.reward.reshape(n_envs, horizon, 1).to(torch.float32),
                    "done": done,
                    # not a done key, so MultiStepTransform moves it to the window's end
                    "horizon": s.terminated.reshape(n_envs, horizon, 1).to(torch.bool),
                    "region": s.next_region,
                },
            },
            batch_size=[n_envs, horizon],
        )
        if self._multi is None:  # pragma: no cover - guarded by _by_step
            raise RuntimeError("n-step transitions need n_steps > 1")
        out = self._multi.inv(stream)
        if out is None or out.numel() == 0:
            empty = torch.zeros(0, dtype=torch.int64)
            return None, empty, empty
        flat = out.reshape(-1)  # copy-major, in time order within a copy
        td = _transitions(
            flat["observation"],
            flat["action"],
            flat["next", "reward"].reshape(-1),
            flat["next", "observation"],
            flat["next", "horizon"].reshape(-1),
            flat["gamma"].reshape(-1).to(torch.float32),
            flat["next", "region"].reshape(-1),
        )
        return td, flat["agent"].reshape(-1), flat["copy"].reshape(-1)

    def _by_turn(self, s: Steps) -> tuple[TensorDict | None, torch.Tensor, torch.Tensor]:
        n_envs, horizon = s.active.shape
        m = self.n_agents
        if self._pending is None or self._pending["has"].shape[1] != n_envs:
            self._pending = {
                "obs": s.observation.new_zeros(m, n_envs, s.observation.shape[-1]),
                "act": s.action.new_zeros(m, n_envs, s.action.shape[-1]),
                "ret": torch.zeros(m, n_envs),
                "disc": torch.ones(m, n_envs),
                "has": torch.zeros(m, n_envs, dtype=torch.bool),
            }
        p = self._pending
        envs = torch.arange(n_envs)
        emitted: list[tuple[TensorDict, torch.Tensor, torch.Tensor]] = []

        def emit(agents: torch.Tensor, env_idx: torch.Tensor, next_obs, done, next_region) -> None:
            td = _transitions(
                p["obs"][agents, env_idx],
                p["act"][agents, env_idx],
                p["ret"][agents, env_idx],
                next_obs,
                done,
                p["disc"][agents, env_idx],
                next_region,
            )
            emitted.append((td, agents, env_idx))

        for t in range(horizon):
            agent = self.agent_of(s.active[:, t])
            obs_t = s.observation[:, t]
            # The acting agent's previous turn ends here: its next observation is this one.
            closing = p["has"][agent, envs]
            if bool(closing.any()):
                b = envs[closing]
                emit(agent[b], b, obs_t[b], torch.zeros(len(b), dtype=torch.bool), agent[b])
            p["obs"][agent, envs] = obs_t
            p["act"][agent, envs] = s.action[:, t]
            p["ret"][agent, envs] = 0.0
            p["disc"][agent, envs] = 1.0
            p["has"][agent, envs] = True
            # Every open turn accrues this step's team reward (discounted from its start).
            p["ret"] += torch.where(p["has"], p["disc"] * s.reward[:, t], 0.0)
            p["disc"] = torch.where(p["has"], p["disc"] * self.gamma, p["disc"])
            done_t = s.done[:, t]
            if bool(done_t.any()):
                # The horizon ends every open turn, with no bootstrap beyond it.
                ends = p["has"] & done_t[None, :]
                agents_idx, env_idx = ends.nonzero(as_tuple=True)
                emit(
                    agents_idx,
                    env_idx,
                    s.next_observation[env_idx, t],
                    s.terminated[env_idx, t],
                    s.next_region[env_idx, t],
                )
                p["has"] &= ~done_t[None, :]
        if not emitted:
            empty = torch.zeros(0, dtype=torch.int64)
            return None, empty, empty
        tds, agents, copies = zip(*emitted, strict=True)
        return torch.cat(tds), torch.cat(agents), torch.cat(copies)

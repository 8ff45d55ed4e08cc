"""TorchRL native batched environment over the one simulator.

:class:`SwitchedTorchEnv` steps a whole batch of independent copies of one switched system
with the torch backend of :class:`~switched_marl.systems.simulator.Simulator` (float64
state, so costs and evaluation are exact to double precision). Its key layout, dtypes and
shapes are exactly those that ``torchrl.envs.PettingZooWrapper(aec_env(env_id),
use_mask=True, categorical_actions=False, group_map=...)`` produces for the PettingZoo AEC
env (in either of its two group layouts, below), plus the batch dimensions in front, so an algorithm written against the wrapped AEC env runs
unchanged (and about four orders of magnitude faster) on this env.

Two layouts, chosen by ``group_map`` (those of the wrapper's ``group_map`` argument).
``*B`` = ``batch_size``, R = number of regions, n = state dim, m = control dim.

``group_map="one_group_per_agent"`` (default; the wrapper's default for AEC envs): one
group per region, named as the region, card order; a group holds one agent::

    (g, "observation")      float32 (*B, 1, n+1)  [x_1..x_n, t], t = k * dt, same for all g
    (g, "action")           float32 (*B, 1, m)    only the acting group's action is used
    (g, "mask")             bool    (*B, 1)       True for the group of the current region
    (g, "info", "region")   float32 (*B, 1)       region index of the current state
    (g, "info", "step")     float32 (*B, 1)       step counter k
    ("next", g, "reward")   float32 (*B, 1, 1)    team reward -L*dt (- terminal cost at N)
    (g, "done"|"terminated"|"truncated")  bool (*B, 1, 1)
    "done"|"terminated"|"truncated"       bool (*B, 1)       (root = all groups)
    "state"                 float64 (*B, n)       the exact state x (extra entry, see below)

``group_map="all_in_one_group"`` (the wrapper's ``MarlGroupMapType.ALL_IN_ONE_GROUP``):
one group ``"agents"`` holding every region as an agent dimension, agent i = region i in
card order (``group_map == {"agents": region_names}``). Same entries, with the agent
dimension R where the per-agent layout has its group dimension 1; the per-step cost no
longer grows with the number of groups::

    ("agents", "observation")      float32 (*B, R, n+1)  one row, repeated for every agent
    ("agents", "action")           float32 (*B, R, m)    only the acting agent's row is used
    ("agents", "mask")             bool    (*B, R)       True for the agent of the region
    ("agents", "info", "region")   float32 (*B, R)       same value for every agent
    ("agents", "info", "step")     float32 (*B, R)       same value for every agent
    ("next", "agents", "reward")   float32 (*B, R, 1)    team reward, same for every agent
    ("agents", "done"|"terminated"|"truncated")  bool (*B, R, 1)
    "done"|"terminated"|"truncated"              bool (*B, 1)
    "state"                        float64 (*B, n)

``"state"`` is this env's only addition to the wrapper's layout (it is what
``PettingZooWrapper(..., return_state=True)`` would name the global state). It carries the
float64 state from step to step: the env is stateless in TorchRL's sense (``_step`` reads
``"state"`` and the step and region from ``(g, "info")``), so float32 observations never
round the dynamics. Algorithms written for the wrapped AEC env never read it.

Episodes: all groups are terminated together on step N = tf / dt, as in the AEC env
(``horizon_signal="truncated"`` reports a truncation instead); TorchRL's auto-reset
(``rollout(break_when_any_done=False)``, collectors) resets the finished copies. Stepping
a copy that is already at the horizon (without that reset) raises ``RuntimeError``: the
env refuses to run past tf rather than auto-resetting on its own. Observations are
``Bounded``: t in [0, tf], x in the Euler growth box of
:func:`switched_marl.envs.core.observation_bounds`. Start state: the card's x0, or with
``random_x0=True`` a uniform draw from the card's ``x0_distribution`` using this env's own
generator (seeded by :meth:`set_seed`; without a seed, torch's global generator). A given
start state is honoured by ``reset(td, set_state=True)`` with ``"state"`` in ``td``.

Actions: the acting group's action is cast to float64 and clipped to the card's bounds
(as in the AEC env); a NaN or infinite acting action raises ``ValueError`` naming the
agent, the batch index and the value (``validate_actions=False`` skips the check, which
saves a device synchronisation per step on GPU). Actions of non-acting groups are ignored,
whatever their value. With ``validate_actions=False`` the horizon check is skipped too.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import MarlGroupMapType

from switched_marl.catalogue import as_system
from switched_marl.envs.core import check_horizon_signal, observation_bounds, start_radius
from switched_marl.systems import SwitchedSystem

__all__ = ["GROUP_MAPS", "SwitchedTorchEnv", "group_map_kind"]

#: The accepted layouts (``group_map`` values), as torchrl's ``MarlGroupMapType`` names.
GROUP_MAPS = ("one_group_per_agent", "all_in_one_group")
#: Name of the one group of the stacked layout (as ``MarlGroupMapType.ALL_IN_ONE_GROUP``).
STACKED_GROUP = "agents"


def group_map_kind(group_map: str | MarlGroupMapType, env_id: str = "") -> str:
    """Normalise a layout choice to ``"one_group_per_agent"`` or ``"all_in_one_group"``.

    Accepts exactly those strings and torchrl's ``MarlGroupMapType.ONE_GROUP_PER_AGENT``
    and ``MarlGroupMapType.ALL_IN_ONE_GROUP``; anything else (an explicit dict group map
    included) raises ``ValueError`` naming ``env_id`` and the value.
    """
    if isinstance(group_map, MarlGroupMapType):
        return group_map.name.lower()
    if isinstance(group_map, str) and group_map in GROUP_MAPS:
        return group_map
    where = f"{env_id}: " if env_id else ""
    raise ValueError(
        f"{where}group_map must be 'one_group_per_agent', 'all_in_one_group' or a "
        f"MarlGroupMapType member, got {group_map!r}"
    )


class SwitchedTorchEnv(EnvBase):
    """Batched TorchRL env of a switched system, laid out like the wrapped AEC env.

    See the module docstring for the key layout, the episode and the action treatment.

    Args:
        env: a catalogue id (``"MR-v0"``) or a loaded :class:`SwitchedSystem`.
        batch_size: number of independent copies, e.g. ``()``, ``(1,)``, ``(4096,)``
            (any shape; the copies are simulated as one flat batch).
        device: torch device of the simulation and of every output.
        random_x0: start each episode from a uniform draw in the card's
            ``x0_distribution`` instead of the card's x0.
        seed: optional seed of this env's generator (same as calling :meth:`set_seed`).
        x0: a fixed start state replacing the card's x0 for every reset (as the AEC env's
            ``x0`` argument); incompatible with ``random_x0``.
        validate_actions: raise on a NaN or infinite acting action (default True).
        horizon_signal: ``"terminated"`` (default) or ``"truncated"``: what step N reports.
        group_map: the key layout: ``"one_group_per_agent"`` (default, one group per
            region) or ``"all_in_one_group"`` (one group ``"agents"`` with an agent
            dimension), or the ``torchrl.envs.utils.MarlGroupMapType`` member of that
            name. See the module docstring.

    Attributes:
        layout: the normalised ``group_map`` choice (``"one_group_per_agent"`` or
            ``"all_in_one_group"``).
        group_map: the wrapper's group map of that layout: ``{r: [r]}`` per region, or
            ``{"agents": region_names}``.
    """

    _supports_set_state = True
    # The outputs are built directly in their final shapes and dtypes.
    _run_type_checks = False

    def __init__(
        self,
        env: str | SwitchedSystem,
        batch_size: tuple[int, ...] | torch.Size | int = (),
        device: str | torch.device = "cpu",
        random_x0: bool = False,
        seed: int | None = None,
        validate_actions: bool = True,
        x0: Any = None,
        group_map: str | MarlGroupMapType = "one_group_per_agent",
        horizon_signal: str = "terminated",
    ) -> None:
        system = as_system(env)
        layout = group_map_kind(group_map, system.id)
        self_signal = check_horizon_signal(horizon_signal, system.id)
        if isinstance(batch_size, int):
            batch_size = (batch_size,)
        batch_size = torch.Size(batch_size)
        if random_x0 and system.x0_distribution is None:
            raise ValueError(f"{system.id}: random_x0=True but the card has no x0_distribution")
        if random_x0 and x0 is not None:
            raise ValueError(f"{system.id}: give either random_x0=True or x0, not both")
        start = system.x0 if x0 is None else x0
        start = torch.as_tensor(start, dtype=torch.float64)
        if start.shape != (system.state_dim,) or not bool(torch.isfinite(start).all()):
            raise ValueError(
                f"{system.id}: x0 must be {system.state_dim} finite numbers, got {x0!r}"
            )
        super().__init__(device=device, batch_size=batch_size)
        self.system = system
        self.random_x0 = random_x0
        self.validate_actions = validate_actions
        self.horizon_signal = self_signal
        self._obs_low, self._obs_high = observation_bounds(system, start.numpy())
        self._start_radius = start_radius(system, start.numpy())
        self.rng: torch.Generator | None = None
        self.layout = layout
        self._stacked = layout == "all_in_one_group"
        if self._stacked:
            self.group_map = {STACKED_GROUP: list(system.region_names)}
        else:
            self.group_map = {name: [name] for name in system.region_names}
        self._groups = list(self.group_map)
        self._agents = list(system.region_names)
        dev = self.device
        self.sim = system.simulator("torch", device=dev, dtype=torch.float64)
        self._n, self._m, self._r = system.state_dim, system.control_dim, system.n_regions
        self._flat = math.prod(batch_size)
        self._horizon = int(system.horizon)
        self._dt = float(system.dt)
        self._x0 = start.to(dev)
        if system.x0_distribution is not None:
            low, high = system.x0_distribution
            self._x0_low = torch.as_tensor(low, dtype=torch.float64, device=dev)
            self._x0_span = torch.as_tensor(high, dtype=torch.float64, device=dev) - self._x0_low
        self._region_ids = torch.arange(self._r, device=dev)
        self._rows = torch.arange(self._flat, device=dev)
        self._group_size = torch.Size((*batch_size, self._r if self._stacked else 1))
        self._td_device = torch.device(dev)
        self._has_terminal = system.terminal_P is not None
        # The flag that the horizon does not set stays False: one constant per shape.
        false = torch.zeros((*batch_size, 1), dtype=torch.bool, device=dev)
        false_g = torch.zeros((*self._group_size, 1), dtype=torch.bool, device=dev)
        self._false = (false, false_g)
        self._terminates = self_signal == "terminated"
        u_low = torch.as_tensor(system.u_low, dtype=torch.float32, device=dev)
        self._u_low32 = u_low
        self._u_span32 = torch.as_tensor(system.u_high, dtype=torch.float32, device=dev) - u_low
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    # ---------------------------------------------------------------- specs
    def _make_specs(self) -> None:
        bs, dev, n, m = self.batch_size, self.device, self._n, self._m
        # A group of one agent (one group per agent) or of all R agents (one group).
        g1 = tuple(self._group_size)
        obs_low = torch.as_tensor(self._obs_low).expand(*g1, n + 1)
        obs_high = torch.as_tensor(self._obs_high).expand(*g1, n + 1)
        u_low = torch.as_tensor(self.system.u_low, dtype=torch.float32).expand(*g1, m)
        u_high = torch.as_tensor(self.system.u_high, dtype=torch.float32).expand(*g1, m)

        def flag(shape: tuple[int, ...]) -> Categorical:
            return Categorical(n=2, shape=shape, dtype=torch.bool, device=dev)

        obs, act, rew = Composite(shape=bs), Composite(shape=bs), Composite(shape=bs)
        done = Composite({k: flag((*bs, 1)) for k in ("done", "terminated", "truncated")}, shape=bs)
        for g in self._groups:
            obs[g] = Composite(
                observation=Bounded(
                    obs_low.to(dev), obs_high.to(dev), dtype=torch.float32, device=dev
                ),
                mask=flag(g1),
                info=Composite(
                    region=Unbounded(shape=g1, dtype=torch.float32, device=dev),
                    step=Unbounded(shape=g1, dtype=torch.float32, device=dev),
                    shape=g1,
                ),
                shape=g1,
            )
            act[g] = Composite(
                action=Bounded(u_low.to(dev), u_high.to(dev), dtype=torch.float32, device=dev),
                shape=g1,
            )
            rew[g] = Composite(
                reward=Unbounded(shape=(*g1, 1), dtype=torch.float32, device=dev), shape=g1
            )
            done[g] = Composite(
                {k: flag((*g1, 1)) for k in ("done", "terminated", "truncated")}, shape=g1
            )
        obs["state"] = Unbounded(shape=(*bs, n), dtype=torch.float64, device=dev)
        # Composites keep device=None, leaves carry the device: the wrapper's convention,
        # so the specs compare equal to its specs.
        self.observation_spec = obs
        self.action_spec = act
        self.reward_spec = rew
        self.done_spec = done

    # ---------------------------------------------------------------- seeding
    def _set_seed(self, seed: int | None) -> None:
        # Each env owns its generator, so seeding one env never disturbs another's draws.
        rng = torch.Generator(device=self.device)
        if seed is None:
            rng.seed()
        else:
            rng.manual_seed(int(seed))
        self.rng = rng

    # ---------------------------------------------------------------- outputs
    def _build(
        self,
        x: torch.Tensor,
        k: torch.Tensor,
        q: torch.Tensor,
        done: torch.Tensor,
        reward: torch.Tensor | None,
    ) -> TensorDictBase:
        """The output TensorDict of flat state ``x``, step ``k``, region ``q``.

        ``done`` has shape ``(*B, 1)``; ``reward`` (step outputs only) ``(*B, 1, 1)``.
        The entries are built in their final shapes, dtypes and device, so the checks of
        TensorDict's public constructor are skipped (``_new_unsafe``): they cost as much
        as the simulation itself at batch 1024.
        """
        if self._stacked:
            return self._build_stacked(x, k, q, done, reward)
        bs, g1, n, dev = self.batch_size, self._group_size, self._n, self._td_device
        new = TensorDict._new_unsafe
        obs = torch.empty((self._flat, 1, n + 1), dtype=torch.float32, device=self.device)
        obs[:, 0, :n] = x
        # t = k * dt in float64 first, then rounded once to float32, as the AEC env does.
        obs[:, 0, n] = k.to(torch.float64) * self._dt
        obs = obs.view(*g1, n + 1)
        mask = (q.unsqueeze(-1) == self._region_ids).view(*bs, self._r)
        region = q.to(torch.float32).view(g1)
        step = k.to(torch.float32).view(g1)
        done_g = done.unsqueeze(-1)
        term, trunc, term_g, trunc_g = self._flags(done, done_g)
        # Every group sees the same observation, info, reward and done flags, so one
        # tensor serves all groups: TorchRL copies when it stacks or stores, and never
        # writes into a step's outputs.
        groups: dict[str, Any] = {}
        for i, g in enumerate(self._groups):
            info = new({"region": region, "step": step}, batch_size=g1, device=dev, nested=False)
            entries = {
                "observation": obs,
                "mask": mask[..., i : i + 1],
                "info": info,
                "done": done_g,
                "terminated": term_g,
                "truncated": trunc_g,
            }
            if reward is not None:
                entries["reward"] = reward
            groups[g] = new(entries, batch_size=g1, device=dev, nested=False)
        groups["state"] = x.view(*bs, n)
        groups["done"] = done
        groups["terminated"] = term
        groups["truncated"] = trunc
        return new(groups, batch_size=bs, device=dev, nested=False)

    def _build_stacked(
        self,
        x: torch.Tensor,
        k: torch.Tensor,
        q: torch.Tensor,
        done: torch.Tensor,
        reward: torch.Tensor | None,
    ) -> TensorDictBase:
        """:meth:`_build` for the one-group layout: every entry is built for all agents at
        once (no loop over regions). ``reward`` has shape ``(*B, 1, 1)`` here too."""
        bs, ga, n, r, dev = self.batch_size, self._group_size, self._n, self._r, self._td_device
        new = TensorDict._new_unsafe
        row = torch.empty((self._flat, 1, n + 1), dtype=torch.float32, device=self.device)
        row[:, 0, :n] = x
        row[:, 0, n] = k.to(torch.float64) * self._dt
        # Every agent observes the same row: one expand, one copy (``contiguous``: a
        # reshape of an expanded tensor may stay a stride-0 view), so the entries own their
        # memory and TorchRL or a user may write into them as into the wrapper's.
        obs = row.expand(self._flat, r, n + 1).contiguous().view(*ga, n + 1)
        mask = (q.unsqueeze(-1) == self._region_ids).view(ga)
        info_rows = torch.stack([q.to(torch.float32), k.to(torch.float32)], dim=-1)
        info_all = info_rows.unsqueeze(1).expand(self._flat, r, 2).contiguous().view(*ga, 2)
        info = new(
            {"region": info_all[..., 0], "step": info_all[..., 1]},
            batch_size=ga,
            device=dev,
            nested=False,
        )
        done_g = done.unsqueeze(-2).expand(*ga, 1).clone()
        term, trunc, term_g, trunc_g = self._flags(done, done_g)
        entries = {
            "observation": obs,
            "mask": mask,
            "info": info,
            "done": done_g,
            "terminated": term_g,
            "truncated": trunc_g,
        }
        if reward is not None:
            entries["reward"] = reward.expand(*ga, 1).clone()
        out = {
            STACKED_GROUP: new(entries, batch_size=ga, device=dev, nested=False),
            "state": x.view(*bs, n),
            "done": done,
            "terminated": term,
            "truncated": trunc,
        }
        return new(out, batch_size=bs, device=dev, nested=False)

    def _flags(self, done: torch.Tensor, done_g: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(terminated, truncated)`` at the root and per group: the horizon sets one."""
        false, false_g = self._false
        if self._terminates:
            return done, false, done_g, false_g
        return false, done, false_g, done_g

    def rand_action(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        """Uniform random actions for every group, written into ``tensordict``.

        Same distribution as TorchRL's default (uniform in each group's ``Bounded`` action
        spec, from torch's global generator), drawn with one call instead of one spec
        sample per group, so random-policy rollouts measure the env and not the sampler.
        """
        shape = (*self.batch_size, self._r, 1, self._m)
        u = torch.rand(shape, device=self.device)
        u = self._u_low32 + self._u_span32 * u
        if self._stacked:
            # The same draws as the per-agent layout, as one (*B, R, m) entry.
            actions = {
                STACKED_GROUP: TensorDict._new_unsafe(
                    {"action": u.view(*self._group_size, self._m)},
                    batch_size=self._group_size,
                    device=self._td_device,
                    nested=False,
                )
            }
        else:
            actions = {
                g: TensorDict._new_unsafe(
                    {"action": u[..., i, :, :]},
                    batch_size=self._group_size,
                    device=self._td_device,
                    nested=False,
                )
                for i, g in enumerate(self._groups)
            }
        if tensordict is None:
            return TensorDict._new_unsafe(
                actions, batch_size=self.batch_size, device=self._td_device, nested=False
            )
        for g, td in actions.items():
            tensordict.set((g, "action"), td.get("action"))
        return tensordict

    # ---------------------------------------------------------------- reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        flat, dev = self._flat, self.device
        x = None
        if kwargs.get("set_state") and tensordict is not None:
            given = tensordict.get("state", None)
            if given is not None:
                x = self._check_state(given)
        if x is None:
            if self.random_x0:
                u = torch.rand((flat, self._n), generator=self.rng, dtype=torch.float64, device=dev)
                x = self._x0_low + self._x0_span * u
            else:
                x = self._x0.expand(flat, self._n).clone()
        k = torch.zeros(flat, dtype=torch.int64, device=dev)
        q = self.sim.region(x)
        done = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=dev)
        # Partial resets (only some copies done) are merged by TorchRL itself
        # (``_update_during_reset`` keeps the entries whose ``_reset`` is False), so fresh
        # values for the whole batch are returned here.
        return self._build(x, k, q, done, None)

    def _check_state(self, given: torch.Tensor) -> torch.Tensor:
        x = given.to(device=self.device, dtype=torch.float64)
        if x.shape != (*self.batch_size, self._n):
            raise ValueError(
                f"{self.system.id}: 'state' must have shape "
                f"{(*self.batch_size, self._n)}, got {tuple(x.shape)}"
            )
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{self.system.id}: 'state' is not finite: {x}")
        if bool((torch.linalg.vector_norm(x, dim=-1) > self._start_radius).any()):
            raise ValueError(
                f"{self.system.id}: a 'state' has norm > {self._start_radius:.6g}, the "
                "largest start the bounded observation spec allows (pass x0= instead)"
            )
        return x.reshape(self._flat, self._n).clone()

    # ---------------------------------------------------------------- step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        flat, n, m, sim = self._flat, self._n, self._m, self.sim
        x = tensordict.get("state").reshape(flat, n)
        # k and q(x) travel in the info entries (float32 holds these small integers
        # exactly); reading them back saves recomputing the region and carrying copies.
        # (In the one-group layout every agent carries the same values: agent 0's are read.)
        info = tensordict.get((self._groups[0], "info"))
        k = info.get("step").reshape(flat, -1)[:, 0].to(torch.int64)
        q = info.get("region").reshape(flat, -1)[:, 0].to(torch.int64)
        if self._stacked:
            actions = tensordict.get((STACKED_GROUP, "action")).reshape(flat, self._r, m)
        else:
            actions = torch.cat(
                [tensordict.get((g, "action")).reshape(flat, 1, m) for g in self._groups], dim=1
            )
        u = actions[self._rows, q].to(torch.float64)
        if self.validate_actions:
            if not bool(torch.isfinite(u).all()):
                self._raise_bad_action(u, q)
            if bool((k >= self._horizon).any()):
                bad = int((k >= self._horizon).nonzero()[0, 0])
                where = "" if not self.batch_size else f" (batch index {bad})"
                raise RuntimeError(
                    f"{self.system.id}: step past the horizon{where}: the episode ended at "
                    f"t = tf; reset it (TorchRL's step_and_maybe_reset and collectors do)"
                )
        u = sim.clip(u)
        x_next, cost, _ = sim.step(x, u, q)
        k_next = k + 1
        at_horizon = k_next >= self._horizon
        reward = -cost
        if self._has_terminal:
            # Only the step that reaches the horizon pays psi(x_N), as in the AEC env.
            reward = torch.where(at_horizon, reward - sim.terminal_cost(x_next), reward)
        q_next = sim.region(x_next)
        reward = reward.to(torch.float32).view(*self.batch_size, 1, 1)
        return self._build(x_next, k_next, q_next, at_horizon.view(*self.batch_size, 1), reward)

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        # EnvBase reshapes rewards and fills in missing done keys here; ``_build`` already
        # returns every reward and done entry in its spec's shape, so this pass (a third
        # of the step time at batch 1024) is skipped.
        return next_tensordict_out

    def _raise_bad_action(self, u: torch.Tensor, q: torch.Tensor) -> None:
        bad = (~torch.isfinite(u)).any(-1).nonzero()[0, 0]
        agent = self._agents[int(q[bad])]
        where = "" if not self.batch_size else f" at batch index {int(bad)}"
        raise ValueError(
            f"{self.system.id}: action of {agent}{where} is not finite: {u[bad].tolist()}"
        )

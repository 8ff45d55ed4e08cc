"""A faster drop-in for ``torchrl.envs.PettingZooWrapper`` over AEC environments.

:class:`FastPettingZooWrapper` produces exactly the outputs of the stock wrapper (same
keys, specs, values, dtypes; a test compares whole rollouts) and is several times faster
per step on AEC envs. It changes no behaviour, only where time went in TorchRL 0.15:

* Attributes of the wrapped env (``agent_selection``, ``agents``, ...) were reached through
  ``_EnvWrapper.__getattr__``, which builds ``nn.Module.__dir__()`` (a sorted list of every
  attribute) on each access: about 40% of a step. Here they are explicit properties.
* Per-agent specs were re-derived on every step by indexing stacked specs
  (``observation_spec[group, "observation"][index]`` creates a new spec object each
  time); here they are looked up once, after the specs are built.
* ``rand_action`` sampled through ``Composite.rand``, which rebuilds nested TensorDicts
  from dicts; here the same leaf specs are sampled in the same order (so the same random
  numbers come out) and assembled directly.
* ``EnvBase._step_proc_data`` completes missing done entries and reshapes rewards; the
  wrapper's outputs start from a zeroed template of every reward and done entry, so that
  pass never changes anything and is skipped (kept when ``run_type_checks`` is on).
* ``_update_action_mask`` deep-copied the observation and info dicts on every step even
  when no group has an action mask; the fast path skips it in that case (the copies were
  only needed to strip ``"action_mask"`` entries).

Only the AEC path without action masks is specialised; parallel envs and envs with action
masks use the stock code unchanged. The class is written to be upstreamable: it uses only
the wrapper's own attributes and helpers.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite
from torchrl.envs import PettingZooWrapper
from torchrl.envs.libs.pettingzoo import _extract_nested_with_index

__all__ = ["FastPettingZooWrapper"]


class FastPettingZooWrapper(PettingZooWrapper):
    """``PettingZooWrapper`` with the same outputs and a faster AEC step and reset.

    Takes exactly the arguments of :class:`torchrl.envs.PettingZooWrapper` (for AEC envs,
    ``use_mask=True`` is required, as there). See the module docstring for what is faster
    and why.
    """

    # ---- explicit forwarding: avoids _EnvWrapper.__getattr__ on the hot path
    @property
    def agent_selection(self) -> Any:
        """The wrapped env's ``agent_selection``."""
        return self._env.agent_selection

    @property
    def agents(self) -> list[Any]:
        """The wrapped env's live ``agents``."""
        return self._env.agents

    @property
    def possible_agents(self) -> list[Any]:
        """The wrapped env's ``possible_agents``."""
        return self._env.possible_agents

    def observation_space(self, agent: Any) -> Any:
        """The wrapped env's observation space of ``agent``."""
        return self._env.observation_space(agent)

    def action_space(self, agent: Any) -> Any:
        """The wrapped env's action space of ``agent``."""
        return self._env.action_space(agent)

    # ---- caches built once the specs exist
    def _init_env(self) -> None:
        super()._init_env()
        self._build_fast_caches()

    def _build_fast_caches(self) -> None:
        obs_spec = self.observation_spec
        self._fast_location = {
            agent: (group, index)
            for group, agents in self.group_map.items()
            for index, agent in enumerate(agents)
        }
        self._fast_obs_encoders = {
            group: [obs_spec[group, "observation"][i] for i in range(len(agents))]
            for group, agents in self.group_map.items()
        }
        self._fast_action_specs = {
            group: self.input_spec["full_action_spec", group, "action"] for group in self.group_map
        }
        self._fast_state_spec = obs_spec["state"] if self.return_state else None
        self._fast_path = not self.parallel and not any(self.has_action_mask.values())

    def _fast_agent_mask(self, td: TensorDictBase) -> None:
        # Same result as the stock _update_agent_mask: True only for the acting agent.
        acting = self._env.agent_selection
        for group, agents in self.group_map.items():
            mask = td.get((group, "mask"))
            for index, agent in enumerate(agents):
                mask[index] = agent == acting

    def _fast_leaves(self, spec: Any) -> list[Any]:
        # (key, shape of the sub-Composite or None for a leaf, leaf spec or sub-list)
        return [
            (key, sub.shape, self._fast_leaves(sub))
            if isinstance(sub, Composite)
            else (key, None, sub)
            for key, sub in spec.items()
        ]

    def rand_action(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        """Random actions from the action spec, exactly as ``EnvBase.rand_action``."""
        if not self.__dict__.get("_fast_path", False) or not self.batch_locked:
            return super().rand_action(tensordict)
        leaves = self.__dict__.get("_fast_action_leaves")
        if leaves is None:
            leaves = self._fast_action_leaves = self._fast_leaves(
                self.input_spec["full_action_spec"]
            )

        def sample(items: list[Any], shape: torch.Size) -> TensorDictBase:
            # Same traversal order as Composite.rand, hence the same random stream.
            source = {}
            for key, sub_shape, leaf in items:
                if sub_shape is None:
                    source[key] = leaf.rand()
                else:
                    source[key] = sample(leaf, sub_shape)
            return TensorDict._new_unsafe(source, batch_size=shape, device=self.device)

        r = sample(leaves, self.batch_size)
        if tensordict is None:
            return r
        tensordict.update(r)
        return tensordict

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> Any:
        if self.run_type_checks or not self._fast_path:
            return super()._step_proc_data(next_tensordict_out)
        # Outputs are clones of a template holding every reward and done entry in its
        # spec's shape, so EnvBase's completion pass would change nothing.
        return next_tensordict_out

    # ---- reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        if not self.__dict__.get("_fast_path", False):
            return super()._reset(tensordict, **kwargs)
        if tensordict is not None:
            _reset = tensordict.get("_reset", None)
            if _reset is not None and not _reset.all():
                raise RuntimeError(
                    f"An attempt to call {type(self)}._reset was made when no "
                    f"reset signal could be found. Expected '_reset' entry to "
                    f"be `tensor(True)` or `None` but got `{_reset}`."
                )
        env = self._env
        env.reset(**kwargs)
        td = self.cached_reset_output_zero.clone()
        self._fast_agent_mask(td)
        infos = env.infos
        for group, agents in self.group_map.items():
            group_obs = td.get((group, "observation"))
            group_info = td.get((group, "info"), None)
            encoders = self._fast_obs_encoders[group]
            for index, agent in enumerate(agents):
                group_obs[index] = encoders[index].encode(env.observe(agent))
                if group_info is not None:
                    for key, value in infos[agent].items():
                        group_info.get(key)[index] = torch.as_tensor(value, device=self.device)
        if self.return_state:
            td.set("state", self._fast_state_spec.encode(env.state()))
        return td

    # ---- step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self._fast_path:
            return super()._step(tensordict)
        env = self._env
        group, index = self._fast_location[env.agent_selection]
        group_action = tensordict.get((group, "action"))
        action_np = self._fast_action_specs[group].to_numpy(group_action)
        env.step(_extract_nested_with_index(action_np, index))

        terminations, truncations = env.terminations, env.truncations
        rewards, infos = env.rewards, env.infos
        td = self.cached_step_output_zero.clone()
        self._fast_agent_mask(td)
        device = self.device
        for group, agents in self.group_map.items():
            group_td = td.get(group)
            group_obs = group_td.get("observation")
            group_reward = group_td.get("reward")
            group_done = group_td.get("done")
            group_terminated = group_td.get("terminated")
            group_truncated = group_td.get("truncated")
            group_info = group_td.get("info", None)
            encoders = self._fast_obs_encoders[group]
            for index, agent in enumerate(agents):
                # The stock wrapper observes every possible agent, so none is "dead" here.
                group_obs[index] = encoders[index].encode(env.observe(agent))
                group_reward[index] = torch.tensor(
                    rewards[agent], device=device, dtype=torch.float32
                )
                term, trunc = terminations[agent], truncations[agent]
                group_done[index] = torch.tensor(term or trunc, device=device, dtype=torch.bool)
                group_truncated[index] = torch.tensor(trunc, device=device, dtype=torch.bool)
                group_terminated[index] = torch.tensor(term, device=device, dtype=torch.bool)
                if group_info is not None:
                    for key, value in infos[agent].items():
                        group_info.get(key)[index] = torch.tensor(value, device=device)

        done, terminated, truncated = self._aggregate_done(td, use_any=self.done_on_any)
        td.set("done", done)
        td.set("terminated", terminated)
        td.set("truncated", truncated)
        if self.return_state:
            td.set("state", self._fast_state_spec.encode(env.state()))
        return td

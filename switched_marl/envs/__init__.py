"""Adapters over the one simulator: PettingZoo AEC, Gymnasium and TorchRL.

- :func:`aec_env` / :class:`SwitchedAECEnv`: PettingZoo AEC, one agent per region.
- :func:`parallel_env` / :class:`SwitchedParallelEnv`: PettingZoo Parallel, every region
  submits an action, the active one acts.
- :class:`SwitchedControlEnv`: Gymnasium single-agent view, registered as
  ``switched_marl/<ID>`` (``gymnasium.make("switched_marl/FO-v0")``).
- ``switched_marl.envs.torchrl_env``: the batched TorchRL env (imported lazily, since
  importing torchrl takes seconds).
"""

from switched_marl.envs.aec import SwitchedAECEnv, aec_env
from switched_marl.envs.gym_env import SwitchedControlEnv, register_envs
from switched_marl.envs.parallel import SwitchedParallelEnv, parallel_env

register_envs()

__all__ = [
    "SwitchedAECEnv",
    "SwitchedControlEnv",
    "SwitchedParallelEnv",
    "aec_env",
    "parallel_env",
    "register_envs",
]

"""Replay the stored optimal controls through every adapter: each gives back the stored J*.

The PettingZoo and Gymnasium envs take float64 actions and return float64 rewards, so
their returns match J* to 1e-8 relative. The TorchRL layout (PettingZooWrapper's) has
float32 actions and rewards; there the float64 ``state`` must follow the stored
trajectory and the float32 return must match J* to float32 accuracy.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from switched_marl.catalogue import env_ids, load_system
from switched_marl.envs import SwitchedControlEnv, aec_env
from switched_marl.optimal.store import load_trajectory, replay_controls

WITH_REFERENCE = [i for i in env_ids() if load_system(i).reference.get("trajectory")]


@pytest.mark.parametrize("env_id", WITH_REFERENCE)
def test_replay_in_every_adapter(env_id: str) -> None:
    system = load_system(env_id)
    j_star = float(system.reference["J_star"])
    traj = load_trajectory(env_id)
    u = np.asarray(traj["u"], dtype=np.float64)
    assert replay_controls(env_id) == pytest.approx(j_star, rel=1e-8)

    env = SwitchedControlEnv(env_id)
    env.reset()
    total = sum(env.step(a)[1] for a in u)
    assert -total == pytest.approx(j_star, rel=1e-8)

    aec = aec_env(env_id)
    aec.reset()
    returns = dict.fromkeys(aec.possible_agents, 0.0)
    k = 0
    for agent in aec.agent_iter():
        _, reward, term, trunc, _ = aec.last()
        returns[agent] += reward
        if term or trunc:
            aec.step(None)
        else:
            aec.step(u[k])
            k += 1
    for agent, ret in returns.items():
        assert -ret == pytest.approx(j_star, rel=1e-8), agent

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from switched_marl.envs.torchrl_env import SwitchedTorchEnv

        tenv = SwitchedTorchEnv(env_id)
    group = next(iter(tenv.group_map))  # the team reward is the same in every group
    td = tenv.reset()
    states, ret = [td["state"].clone()], 0.0
    for a in u:
        for g in tenv.group_map:
            td.set((g, "action"), torch.as_tensor(a, dtype=torch.float32).view(1, -1))
        td = tenv.step(td)
        ret += float(td["next", group, "reward"].sum())
        td = td["next"].clone()
        states.append(td["state"].clone())
    x = torch.stack(states).numpy()
    # float32 actions: the state follows the stored one to float32 rounding of u, times dt.
    np.testing.assert_allclose(x, traj["x"], rtol=0, atol=1e-6 * max(1.0, np.abs(traj["x"]).max()))
    assert -ret == pytest.approx(j_star, rel=1e-5)

"""Third-party clients on the suite's envs, used as their users would (issue 23).

Stable-Baselines3 (its env checker, TD3, its replay buffer's timeout handling), Tianshou
(``PettingZooEnv`` and its ``Collector``) and SuperSuit (``normalize_obs_v0``, the vector
constructors), with zero glue beyond their own documented wrappers.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from pettingzoo.test import api_test, parallel_api_test

import switched_marl.envs  # noqa: F401  (registers the Gymnasium ids)
from switched_marl.catalogue import load_system
from switched_marl.envs import SwitchedControlEnv, aec_env, parallel_env

# the fast subset (`pytest -m "not slow"`) leaves this module out: it trains SB3 and Tianshou on the envs
pytestmark = pytest.mark.slow

sb3 = pytest.importorskip("stable_baselines3", reason="pip install 'switched-marl[test]'")
ss = pytest.importorskip("supersuit", reason="pip install 'switched-marl[test]'")
tianshou = pytest.importorskip("tianshou", reason="pip install 'switched-marl[test]'")


@pytest.fixture(autouse=True)
def _quiet() -> None:
    warnings.filterwarnings("ignore", message=".*recommend.*")
    warnings.filterwarnings("ignore", message=".*only 1D sequences.*")


# ---------------------------------------------------------------- Stable-Baselines3
@pytest.mark.parametrize("env_id", ["FO-v0", "MR-v0"])
def test_sb3_env_checker(env_id: str) -> None:
    from stable_baselines3.common.env_checker import check_env

    check_env(gym.make(f"switched_marl/{env_id}").unwrapped, warn=True)


def _sb3_one_episode_buffer(horizon_signal: str):
    from stable_baselines3 import TD3

    env = gym.make("switched_marl/FO-v0", horizon_signal=horizon_signal)
    # learning_starts beyond the budget: one episode of random actions fills the buffer
    # exactly as SB3 collects it, and no update runs.
    model = TD3("MlpPolicy", env, learning_starts=1000, seed=0, device="cpu")
    model.learn(total_timesteps=100)
    buf = model.replay_buffer
    return buf.dones[:100, 0], buf.timeouts[:100, 0]


def test_the_horizon_is_a_termination_for_sb3s_replay_buffer() -> None:
    # SB3 bootstraps through a step whose info says TimeLimit.truncated (timeouts = 1):
    # the target at t = tf must not, so the last step must be stored done and no timeout.
    dones, timeouts = _sb3_one_episode_buffer("terminated")
    assert dones.tolist() == [0.0] * 99 + [1.0]
    assert not timeouts.any()
    # What the option restores (the old signal): SB3 then treats tf as a time limit.
    dones, timeouts = _sb3_one_episode_buffer("truncated")
    assert timeouts.tolist() == [0.0] * 99 + [1.0]


def test_sb3_td3_trains_on_a_short_budget() -> None:
    from stable_baselines3 import TD3

    torch.manual_seed(0)
    env = gym.make("switched_marl/FO-v0")
    model = TD3(
        "MlpPolicy",
        env,
        gamma=1.0,
        learning_starts=100,
        buffer_size=1000,
        policy_kwargs={"net_arch": [32, 32]},
        seed=0,
        device="cpu",
    )
    model.learn(total_timesteps=200)
    system = load_system("FO-v0")
    ev = SwitchedControlEnv("FO-v0")
    obs, _ = ev.reset()
    controls, done = [], False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        controls.append(action)
        obs, _, done, truncated, _ = ev.step(action)
        assert not truncated
    J = system.rollout(np.array(controls))["J"]
    assert np.isfinite(J) and J >= system.reference["lower_bound"] - 1e-9


# ---------------------------------------------------------------- Tianshou
def test_tianshou_collects_episodes_whose_returns_are_minus_J() -> None:
    from tianshou.algorithm.algorithm_base import RandomActionPolicy
    from tianshou.algorithm.multiagent.marl import MultiAgentPolicy
    from tianshou.data import Collector, VectorReplayBuffer
    from tianshou.env import DummyVectorEnv, PettingZooEnv

    def make() -> PettingZooEnv:
        return PettingZooEnv(aec_env("MR-v0"))

    env = make()
    policy = MultiAgentPolicy({a: RandomActionPolicy(env.action_space) for a in env.agents})
    buf = VectorReplayBuffer(1000, 1)
    collector = Collector(policy, DummyVectorEnv([make]), buf)
    collector.reset()
    stats = collector.collect(n_episode=1)
    system = load_system("MR-v0")
    steps = buf[: system.horizon]
    assert stats.lens.tolist() == [system.horizon]
    # Tianshou reads the horizon as a termination, never as a truncation.
    assert steps.terminated.tolist() == [False] * (system.horizon - 1) + [True]
    assert not steps.truncated.any()
    J = system.rollout(np.asarray(steps.act, dtype=np.float64))["J"]
    # every agent's return (the team reward) is -J
    np.testing.assert_allclose(stats.returns[0], -J, rtol=1e-12)


# ---------------------------------------------------------------- SuperSuit
@pytest.mark.parametrize("env_id", ["FO-v0", "MR-v0"])
def test_supersuit_normalize_obs_passes_the_api_tests(env_id: str) -> None:
    api_test(ss.normalize_obs_v0(aec_env(env_id)), num_cycles=250)
    penv = ss.normalize_obs_v0(parallel_env(env_id))
    parallel_api_test(penv, num_cycles=250)
    obs, _ = penv.reset(seed=0)
    for value in obs.values():
        assert np.all(value >= 0.0) and np.all(value <= 1.0)


def test_supersuit_vector_constructors_run_the_parallel_view() -> None:
    system = load_system("MR-v0")
    vec = ss.pettingzoo_env_to_vec_env_v1(parallel_env("MR-v0"))
    vec = ss.concat_vec_envs_v1(vec, 2, num_cpus=0, base_class="gymnasium")
    obs, _ = vec.reset(seed=0)
    n_agents = system.n_regions
    assert obs.shape == (2 * n_agents, system.state_dim + 2)
    total = np.zeros(2 * n_agents)
    for _ in range(system.horizon):
        obs, reward, terminated, truncated, _ = vec.step(
            np.zeros((vec.num_envs, system.control_dim), dtype=np.float32)
        )
        total += reward
    assert terminated.all() and not truncated.any()
    np.testing.assert_allclose(total, -system.zero_control_cost(), rtol=1e-5)

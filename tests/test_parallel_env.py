"""The PettingZoo parallel view, the horizon signal and the bounded observation spaces."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from switched_marl.catalogue import env_ids, load_system
from switched_marl.envs import SwitchedControlEnv, aec_env, parallel_env
from switched_marl.envs.core import observation_bounds, start_radius

ALL_IDS = env_ids()


@pytest.fixture(autouse=True)
def _quiet() -> None:
    warnings.filterwarnings("ignore", message=".*recommend.*")


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_parallel_api_test(env_id: str) -> None:
    parallel_api_test(parallel_env(env_id), num_cycles=400)


def test_parallel_seed_test() -> None:
    parallel_seed_test(lambda: parallel_env("MR-v0", random_x0=True), num_cycles=50)


@pytest.mark.parametrize("env_id", ["FO-v0", "MR-v0", "SEA-v0", "GRID-3-v0"])
def test_parallel_equals_aec_on_the_same_actions(env_id: str) -> None:
    system = load_system(env_id)
    rng = np.random.default_rng(1)
    controls = rng.uniform(system.u_low, system.u_high, (system.horizon, system.control_dim))
    controls = controls.astype(np.float32)
    aec, par = aec_env(env_id), parallel_env(env_id)
    aec.reset(seed=0)
    obs, infos = par.reset(seed=0)
    k = 0
    for agent in aec.agent_iter():
        _, _, term, trunc, _ = aec.last()
        if term or trunc:
            aec.step(None)
            continue
        # The active agent is the AEC's acting agent, in the observation and the info.
        for a in par.agents:
            assert obs[a][-1] == float(a == agent) and infos[a]["active"] == (a == agent)
            np.testing.assert_array_equal(obs[a][:-1], aec.observe(a))
        # The other agents' actions are ignored, whatever they are (NaN here).
        actions = {a: np.full(system.control_dim, np.nan, np.float32) for a in par.agents}
        actions[agent] = controls[k]
        aec.step(controls[k])
        obs, rewards, terms, truncs, infos = par.step(actions)
        k += 1
        np.testing.assert_array_equal(par.state_vector, aec.state_vector)
        assert set(rewards.values()) == {aec.rewards[agent]}
        assert all(t == aec.terminations[a] for a, t in terms.items())
        assert not any(truncs.values())
    assert k == system.horizon and par.agents == []
    assert all(terms.values())


def test_parallel_bad_input_and_the_end() -> None:
    env = parallel_env("FO-v0")
    env.reset()
    with pytest.raises(ValueError, match="'R1' is active"):
        env.step({"R2": np.zeros(1, np.float32)})
    with pytest.raises(ValueError, match="agent 'R1'.*not finite"):
        env.step({"R1": np.array([np.nan], np.float32)})
    for _ in range(100):
        env.step({"R1": np.zeros(1, np.float32)})
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"R1": np.zeros(1, np.float32)})


def test_horizon_signal_option_in_every_view() -> None:
    n = load_system("FO-v0").horizon
    for signal in ("terminated", "truncated"):
        gym_env = SwitchedControlEnv("FO-v0", horizon_signal=signal)
        gym_env.reset()
        for _ in range(n):
            _, _, term, trunc, _ = gym_env.step(np.zeros(1, np.float32))
        assert (term, trunc) == (signal == "terminated", signal == "truncated")
        aec = aec_env("FO-v0", horizon_signal=signal)
        aec.reset()
        for _ in range(n):
            aec.step(np.zeros(1, np.float32))
        assert all(v == (signal == "terminated") for v in aec.terminations.values())
        assert all(v == (signal == "truncated") for v in aec.truncations.values())
        par = parallel_env("FO-v0", horizon_signal=signal)
        par.reset()
        for _ in range(n):
            _, _, terms, truncs, _ = par.step({"R1": np.zeros(1, np.float32)})
        assert all(v == (signal == "terminated") for v in terms.values())
        assert all(v == (signal == "truncated") for v in truncs.values())
    with pytest.raises(ValueError, match="horizon_signal.*'timeout'"):
        aec_env("FO-v0", horizon_signal="timeout")


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_the_state_cannot_leave_the_observation_box(env_id: str) -> None:
    # Constant extreme controls from the corners of the start set push the state as far
    # as it goes; every observation must stay inside the (finite) space.
    system = load_system(env_id)
    env = SwitchedControlEnv(env_id)
    space = env.observation_space
    assert np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))
    assert space.low[-1] == 0.0 and space.high[-1] == np.float32(system.tf)
    lo, hi = np.asarray(system.domain_low), np.asarray(system.domain_high)
    corners = [np.array(c) for c in itertools.product(*zip(lo, hi, strict=True))]
    for x0, u in itertools.product(corners, (system.u_low, system.u_high)):
        obs, _ = env.reset(options={"x0": x0})
        done = False
        while not done:
            obs, _, done, _, _ = env.step(np.asarray(u, np.float32))
            assert space.contains(obs), (x0, u, obs)


def test_starts_beyond_the_bound_are_refused() -> None:
    system = load_system("FO-v0")
    r0 = start_radius(system)
    assert r0 == 20.0  # the domain box [-20, 20]
    env = SwitchedControlEnv("FO-v0")
    with pytest.raises(ValueError, match=r"options\['x0'\].*norm 25 > 20"):
        env.reset(options={"x0": [25.0]})
    # A constructor x0 widens the box instead.
    wide = SwitchedControlEnv("FO-v0", x0=[25.0])
    assert wide.observation_space.high[0] > env.observation_space.high[0]
    low, high = observation_bounds(system, [25.0])
    np.testing.assert_array_equal(wide.observation_space.high, high)

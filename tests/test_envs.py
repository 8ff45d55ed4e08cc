"""PettingZoo AEC and Gymnasium adapters: the libraries' own checkers, semantics, bad input."""

from __future__ import annotations

import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import api_test, seed_test

from switched_marl.catalogue import card_path, env_ids, env_label, is_card_path, load_system
from switched_marl.envs import SwitchedControlEnv, aec_env

ALL_IDS = env_ids()
BOUNDARY_STARTS = {"FO-v0": [1.0], "EX1-v0": [1.0], "MR-v0": [-3.0, -3.0], "SEA-v0": [3.0, 5.0]}


@pytest.fixture(autouse=True)
def _quiet() -> None:
    warnings.filterwarnings("ignore", message=".*infinity.*")
    warnings.filterwarnings("ignore", message=".*recommend.*")


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_pettingzoo_api_and_seed_tests(env_id: str) -> None:
    api_test(aec_env(env_id), num_cycles=250)
    seed_test(lambda: aec_env(env_id, random_x0=True), num_cycles=60)


def test_api_test_with_an_agent_that_never_acts() -> None:
    # From x = 15 the FO drift 2x dominates any |u| <= 10: R2 never gets a turn.
    env = aec_env("FO-v0", x0=[15.0])
    api_test(env, num_cycles=250)
    env.reset(seed=1)
    turns = {a: 0 for a in env.possible_agents}
    for agent in env.agent_iter():
        obs, reward, term, trunc, info = env.last()
        if term:
            assert not trunc
            env.step(None)
            continue
        turns[agent] += 1
        env.step(env.action_space(agent).sample())
    assert turns == {"R1": 100, "R2": 0}


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_gymnasium_checker(env_id: str) -> None:
    check_env(gym.make(f"switched_marl/{env_id}").unwrapped, skip_render_check=True)
    check_env(SwitchedControlEnv(env_id, random_x0=True), skip_render_check=True)


def _aec_rollout(env_id: str, controls: np.ndarray, x0=None) -> dict:
    env = aec_env(env_id)
    env.reset(options={"x0": x0} if x0 is not None else None)
    states, rewards, actors, dones = [env.state_vector], [], [], []
    returns = dict.fromkeys(env.possible_agents, 0.0)
    k = 0
    for agent in env.agent_iter():
        _, reward, term, trunc, _ = env.last()
        returns[agent] += reward
        if term or trunc:
            env.step(None)
            continue
        actors.append(agent)
        env.step(controls[k])
        k += 1
        rewards.append(env.rewards[agent])
        states.append(env.state_vector)
        # The horizon is a termination, never a truncation (issue 23).
        assert not env.truncations[env.agent_selection]
        dones.append(env.terminations[env.agent_selection])
    return {
        "x": np.array(states),
        "r": np.array(rewards),
        "actors": actors,
        "done": dones,
        "returns": returns,
    }


def _gym_rollout(env_id: str, controls: np.ndarray, x0=None) -> dict:
    env = SwitchedControlEnv(env_id)
    _, info = env.reset(options={"x0": x0} if x0 is not None else None)
    names = env.system.region_names
    states, rewards, actors, dones = [env.state_vector], [], [], []
    for u in controls:
        actors.append(names[info["region"]])
        _, reward, term, trunc, info = env.step(u)
        assert not trunc
        states.append(env.state_vector)
        rewards.append(reward)
        dones.append(term)
    return {"x": np.array(states), "r": np.array(rewards), "actors": actors, "done": dones}


def _controls(env_id: str, seed: int = 0) -> np.ndarray:
    system = load_system(env_id)
    rng = np.random.default_rng(seed)
    return rng.uniform(
        system.u_low, system.u_high, size=(system.horizon, system.control_dim)
    ).astype(np.float32)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_aec_and_gym_agree_and_return_is_minus_J(env_id: str) -> None:
    system = load_system(env_id)
    controls = _controls(env_id)
    for x0 in (None, BOUNDARY_STARTS.get(env_id)):
        a = _aec_rollout(env_id, controls, x0)
        g = _gym_rollout(env_id, controls, x0)
        np.testing.assert_array_equal(a["x"], g["x"])
        np.testing.assert_array_equal(a["r"], g["r"])
        assert a["actors"] == g["actors"]
        assert a["done"] == g["done"] == [False] * (system.horizon - 1) + [True]
        ref = system.rollout(controls, x0=None if x0 is None else np.array(x0))
        np.testing.assert_array_equal(a["x"], ref["x"])
        assert [system.region_names[q] for q in ref["region"]] == a["actors"]
        # Team reward: every agent's return (accrued through last()) is -J.
        for agent, ret in a["returns"].items():
            assert ret == pytest.approx(-ref["J"], rel=1e-12, abs=1e-12), agent


def test_boundary_start_belongs_to_the_first_listed_region() -> None:
    env = aec_env("MR-v0")
    env.reset(options={"x0": [-3.0, -3.0]})
    assert env.agent_selection == "R2"
    env.reset(options={"x0": [0.0, -2.0]})
    assert env.agent_selection == "R3"
    env = aec_env("FO-v0", x0=[1.0])
    env.reset()
    assert env.agent_selection == "R1"


def test_last_reports_the_cost_accrued_since_the_agents_previous_turn() -> None:
    env = aec_env("FO-v0", x0=[1.05])
    env.reset()
    seen: dict[str, list[float]] = {"R1": [], "R2": []}
    team: list[float] = []
    turns: list[str] = []
    for agent in env.agent_iter():
        _, reward, term, _, _ = env.last()
        seen[agent].append(reward)
        if term:
            env.step(None)
            continue
        turns.append(agent)
        # push down across x = 1 for a few steps, then up again
        env.step(np.array([-10.0 if len(turns) < 8 else 10.0], dtype=np.float32))
        team.append(env.rewards[agent])
    assert "R2" in turns
    first_r2 = turns.index("R2")
    # R2's first turn reports every team reward since the episode started.
    assert seen["R2"][0] == pytest.approx(sum(team[:first_r2]), rel=1e-12)


def test_bad_actions() -> None:
    env = aec_env("MR-v0")
    env.reset()
    with pytest.raises(ValueError, match=r"agent 'R1'.*not finite.*nan"):
        env.step(np.array([np.nan], dtype=np.float32))
    with pytest.raises(ValueError, match=r"agent 'R1'.*shape \(1,\)"):
        env.step(np.zeros(2, dtype=np.float32))
    with pytest.raises(ValueError, match=r"agent 'R1'.*inf"):
        env.step([np.inf])
    with pytest.raises(ValueError, match="acting"):
        env.step(None)
    genv = SwitchedControlEnv("MR-v0")
    genv.reset()
    with pytest.raises(ValueError, match="the controller.*not finite"):
        genv.step(np.array([np.nan]))
    # Out-of-range actions are clipped to the bounds (documented).
    a, b = SwitchedControlEnv("MR-v0"), SwitchedControlEnv("MR-v0")
    a.reset()
    b.reset()
    ra = a.step(np.array([1e6], dtype=np.float32))[1]
    rb = b.step(np.array([10.0], dtype=np.float32))[1]
    assert ra == rb
    np.testing.assert_array_equal(a.state_vector, b.state_vector)
    with pytest.raises(ValueError, match="x0"):
        aec_env("MR-v0", x0=[1.0])
    with pytest.raises(ValueError, match="render_mode"):
        aec_env("MR-v0", render_mode="human")


def test_step_after_horizon_raises_in_gym() -> None:
    env = SwitchedControlEnv("FO-v0")
    env.reset()
    for _ in range(100):
        env.step(np.zeros(1, dtype=np.float32))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1, dtype=np.float32))


@pytest.mark.parametrize("env_id", ["FO-v0", "MR-v0", "SEA-v0"])
def test_rgb_array_render(env_id: str) -> None:
    env = aec_env(env_id, render_mode="rgb_array")
    env.reset()
    for _ in range(5):
        env.step(env.action_space(env.agent_selection).sample())
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 0  # not a blank image
    genv = gym.make(f"switched_marl/{env_id}", render_mode="rgb_array")
    genv.reset(seed=0)
    assert genv.render().shape == frame.shape


def test_random_x0_is_seeded_and_inside_the_box() -> None:
    env = SwitchedControlEnv("MR-v0", random_x0=True)
    first = [env.reset(seed=3)[0] for _ in range(2)]
    np.testing.assert_array_equal(first[0], first[1])
    low, high = env.system.x0_distribution
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        assert np.all(obs[:2] >= low) and np.all(obs[:2] <= high)


# ---------------------------------------------------------------- user cards by path
def _user_card(folder) -> str:
    """A copy of FO-v0 as the user's own card ``MY-v0`` (no reference optimum yet)."""
    text = card_path("FO-v0").read_text(encoding="utf-8")
    text = text.replace('id = "FO-v0"', 'id = "MY-v0"')
    text = text[: text.index("[reference]")] + '[reference]\nstatus = "pending"\n'
    path = folder / "MY-v0.toml"
    path.write_text(text, encoding="utf-8")
    return str(path)


def test_a_card_path_works_wherever_an_id_does(tmp_path, monkeypatch) -> None:
    path = _user_card(tmp_path)
    assert is_card_path(path) and not is_card_path("FO-v0") and env_label(path) == "MY-v0"
    system = load_system(path)
    assert system.id == "MY-v0" and card_path(path) == (tmp_path / "MY-v0.toml").resolve()
    api_test(aec_env(path), num_cycles=120)
    check_env(SwitchedControlEnv(path), skip_render_check=True)
    # a relative path is relative to the working directory
    monkeypatch.chdir(tmp_path)
    assert load_system("MY-v0.toml").id == "MY-v0"
    with pytest.raises(KeyError, match="no card file 'nope/MY-v1.toml'"):
        load_system("nope/MY-v1.toml")


def test_a_suite_accepts_card_paths(tmp_path) -> None:
    from switched_marl.bench.suite import SuiteError, load_suite

    path = _user_card(tmp_path)
    body = f'name = "mine"\ndescription = "a user card"\nenvs = ["FO-v0", "{path}"]\n'
    body += 'algorithms = ["ddpg"]\nseeds = 1\nepisodes = 2\n'
    body += "eval_every = 1\n"
    (tmp_path / "mine.toml").write_text(body, encoding="utf-8")
    suite = load_suite(tmp_path / "mine.toml", algorithms=["ddpg"])
    assert suite.envs == ("FO-v0", path)
    bad = body.replace("MY-v0.toml", "MY-v9.toml").replace('"mine"', '"bad"')
    (tmp_path / "bad.toml").write_text(bad, encoding="utf-8")
    with pytest.raises(SuiteError, match=r"envs\[1\].*no card file"):
        load_suite(tmp_path / "bad.toml", algorithms=["ddpg"])


@pytest.mark.slow
def test_train_cli_takes_a_card_path(tmp_path, monkeypatch) -> None:
    from switched_marl.cli import main

    path = _user_card(tmp_path)
    monkeypatch.chdir(tmp_path)
    code = main(
        ["train", "--env", path, "--algo", "ddpg", "--episodes", "2", "--no-progress",
         "--set", "frames_per_batch=100"]
    )  # fmt: skip
    assert code == 0
    summary = json.loads((tmp_path / "runs" / "MY-v0-ddpg-s0" / "summary.json").read_text())
    assert summary["final"]["J"] > 0


def test_aec_env_is_order_enforced_and_the_raw_class_stays_available() -> None:
    """``aec_env()`` follows PettingZoo's factories: stepping before ``reset`` is
    PettingZoo's clear error, not an ``AttributeError``; the raw class is the fast path."""
    from pettingzoo.utils.env import AECEnv
    from pettingzoo.utils.wrappers import OrderEnforcingWrapper

    from switched_marl.envs import SwitchedAECEnv

    env = aec_env("FO-v0")
    assert isinstance(env, OrderEnforcingWrapper) and isinstance(env.unwrapped, SwitchedAECEnv)
    with pytest.raises(AttributeError, match="reset"):
        env.agent_selection  # noqa: B018  (PettingZoo: "... before reset()")
    with pytest.raises(AssertionError, match="reset"):  # PettingZoo's own error type
        env.step(np.zeros(1, dtype=np.float32))
    env.reset(seed=0)
    assert env.agent_selection == "R1" and isinstance(SwitchedAECEnv("FO-v0"), AECEnv)

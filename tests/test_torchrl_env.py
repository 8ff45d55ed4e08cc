"""The TorchRL native env and the fast PettingZoo wrapper.

The native env must be a drop-in for ``PettingZooWrapper(aec_env(...), use_mask=True)``:
same keys, specs and values for the same actions, on every catalogue env, and the same
trajectories as the numpy simulator.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

pytest.importorskip("torchrl")

from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import PettingZooWrapper
from torchrl.envs.utils import MarlGroupMapType, check_env_specs, step_mdp

from switched_marl.catalogue import env_ids, load_system
from switched_marl.envs.aec import aec_env
from switched_marl.envs.torchrl_env import SwitchedTorchEnv
from switched_marl.envs.torchrl_wrap import FastPettingZooWrapper

# the fast subset (`pytest -m "not slow"`) leaves this module out: it rolls out every catalogue env through TorchRL's wrappers
pytestmark = pytest.mark.slow

ALL = env_ids()
# Start states on region boundaries (ownership decided by card order).
BOUNDARY_STARTS = [("FO-v0", [1.0]), ("MR-v0", [-3.0, -3.0]), ("MR-v0", [-5.0, -5.0])]


@pytest.fixture(autouse=True)
def _quiet():
    # TorchRL warns that PettingZoo 1.28 is untested and about deprecated internals.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def _wrapped(env_id: str, fast: bool = False, **kw) -> PettingZooWrapper:
    cls = FastPettingZooWrapper if fast else PettingZooWrapper
    return cls(aec_env(env_id, **kw), use_mask=True, categorical_actions=False)


def _actions(system, steps: int, seed: int) -> np.ndarray:
    # 1.2x the bounds, so clipping is exercised too.
    rng = np.random.default_rng(seed)
    lo, hi = system.u_low * 1.2, system.u_high * 1.2
    return rng.uniform(lo, hi, size=(steps, system.control_dim)).astype(np.float32)


def _set_actions(env, td, u: torch.Tensor) -> None:
    # Every group gets the same action; only the acting group's one is used.
    for g in env.group_map:
        shape = td.get((g, "observation")).shape[:-1] + u.shape[-1:]
        td.set((g, "action"), u.expand(shape).clone())


def _run(env, actions: np.ndarray, td=None) -> list:
    """Step ``env`` through ``actions`` with auto-reset; return the stepped tensordicts."""
    td = env.reset() if td is None else td
    out = []
    for a in actions:
        _set_actions(env, td, torch.as_tensor(a).unsqueeze(0))
        stepped, td = env.step_and_maybe_reset(td)
        out.append(stepped.clone())
    return out


@pytest.mark.parametrize("env_id", ALL)
def test_check_env_specs(env_id):
    check_env_specs(SwitchedTorchEnv(env_id), seed=0)


@pytest.mark.parametrize("batch_size", [(1,), (5,), (2, 3)])
def test_check_env_specs_batched(batch_size):
    check_env_specs(SwitchedTorchEnv("MR-v0", batch_size=batch_size, random_x0=True), seed=1)


def _same_leaves(native_spec, wrapped_spec, skip=()) -> None:
    # Leaf by leaf: the native env's Composites carry device "cpu", the wrapper's None.
    keys = [k for k in native_spec.keys(True, True) if k not in skip]
    assert sorted(map(str, keys)) == sorted(map(str, wrapped_spec.keys(True, True)))
    for key in keys:
        assert native_spec[key] == wrapped_spec[key], key


@pytest.mark.parametrize("env_id", ["FO-v0", "MR-v0", "SEA-v0", "GRID-3-v0"])
def test_specs_match_the_wrapper(env_id):
    native, wrapped = SwitchedTorchEnv(env_id), _wrapped(env_id)
    _same_leaves(native.full_observation_spec, wrapped.full_observation_spec, skip=("state",))
    _same_leaves(native.full_action_spec, wrapped.full_action_spec)
    _same_leaves(native.full_reward_spec, wrapped.full_reward_spec)
    _same_leaves(native.full_done_spec, wrapped.full_done_spec)
    assert native.reset_keys == wrapped.reset_keys
    assert native.group_map == wrapped.group_map


def _compare(native_tds, wrapped_tds, tag) -> None:
    for k, (a, b) in enumerate(zip(native_tds, wrapped_tds, strict=True)):
        a = a.exclude("state", ("next", "state"))
        assert set(a.keys(True, True)) == set(b.keys(True, True)), (tag, k)
        for key in b.keys(True, True):
            va, vb = a.get(key), b.get(key)
            assert va.dtype == vb.dtype and va.shape == vb.shape, (tag, k, key)
            assert torch.equal(va, vb), (tag, k, key, va, vb)


@pytest.mark.parametrize("env_id", ALL)
def test_native_equals_wrapped_aec(env_id):
    system = load_system(env_id)
    actions = _actions(system, system.horizon + 3, seed=3)  # crosses one auto-reset
    native = SwitchedTorchEnv(env_id)
    wrapped = _wrapped(env_id, fast=system.n_regions > 4)  # stock wrapper where cheap
    _compare(_run(native, actions), _run(wrapped, actions), env_id)


@pytest.mark.parametrize(("env_id", "x0"), BOUNDARY_STARTS)
def test_native_equals_wrapped_aec_from_a_boundary(env_id, x0):
    system = load_system(env_id)
    actions = _actions(system, system.horizon + 2, seed=4)
    native, wrapped = SwitchedTorchEnv(env_id, x0=x0), _wrapped(env_id, x0=x0)
    _compare(_run(native, actions), _run(wrapped, actions), (env_id, x0))
    # The start state is owned by the first listed region containing it.
    mask0 = native.reset()
    acting = [g for g in native.group_map if bool(mask0.get((g, "mask")).all())]
    assert acting == [system.region_names[int(system.region_of(np.array([x0]))[0])]]


@pytest.mark.parametrize("env_id", ["FO-v0", "MR-v0", "COULOMB-v0", "SEA-v0"])
def test_batched_rollout_equals_numpy_simulator(env_id):
    system = load_system(env_id)
    batch, steps = 4, system.horizon
    env = SwitchedTorchEnv(env_id, batch_size=(batch,), random_x0=True, seed=5)
    rng = np.random.default_rng(6)
    u = rng.uniform(system.u_low * 1.2, system.u_high * 1.2, (steps, batch, system.control_dim))
    u = u.astype(np.float32)
    td = env.reset()
    x0 = td.get("state").numpy().copy()
    xs, rewards = [], []
    for k in range(steps):
        _set_actions(env, td, torch.as_tensor(u[k]).unsqueeze(1))
        td = env.step(td)
        xs.append(td.get(("next", "state")).numpy().copy())
        rewards.append(td.get(("next", system.region_names[0], "reward")).numpy()[:, 0, 0])
        td = step_mdp(td)
    for b in range(batch):
        ref = system.rollout(u[:, b].astype(np.float64), x0=x0[b])
        traj = np.stack([x[b] for x in xs])
        np.testing.assert_allclose(traj, ref["x"][1:], rtol=1e-12, atol=1e-12)
        ret = float(np.sum([r[b] for r in rewards], dtype=np.float64))
        np.testing.assert_allclose(-ret, ref["J"], rtol=1e-5)  # rewards are float32


def test_seeding_is_per_env_and_deterministic():
    def starts(seed, other=None):
        env = SwitchedTorchEnv("MR-v0", batch_size=(8,), random_x0=True, seed=seed)
        if other is not None:
            other.set_seed(123)  # seeding another env must not disturb this one
        return torch.stack([env.reset().get("state") for _ in range(3)])

    a = starts(7)
    b = starts(7, other=SwitchedTorchEnv("MR-v0", batch_size=(8,), random_x0=True))
    assert torch.equal(a, b)
    assert not torch.equal(a, starts(8))
    assert not torch.equal(a[0], a[1])  # successive resets draw new starts


def test_random_x0_inside_the_distribution_box():
    system = load_system("SEA-v0")
    env = SwitchedTorchEnv("SEA-v0", batch_size=(4096,), random_x0=True, seed=0)
    x = env.reset().get("state")
    low, high = (torch.as_tensor(v) for v in system.x0_distribution)
    assert bool(((x >= low) & (x <= high)).all())
    assert x.std(0).min() > 0.1 * (high - low).min()
    fixed = SwitchedTorchEnv("SEA-v0", batch_size=(3,)).reset().get("state")
    assert torch.equal(fixed, torch.as_tensor(system.x0).expand(3, -1))


def test_set_state_reset_and_partial_auto_reset():
    env = SwitchedTorchEnv("MR-v0", batch_size=(2,))
    x = torch.tensor([[-3.0, -3.0], [1.0, 2.0]], dtype=torch.float64)
    td = env.reset(TensorDict({"state": x}, batch_size=(2,)), set_state=True)
    assert torch.equal(td.get("state"), x)
    # Desynchronise the copies: copy 0 is 5 steps from the horizon.
    for g in env.group_map:
        td.get((g, "info", "step"))[0] = env.system.horizon - 5
    roll = env.rollout(10, auto_reset=False, tensordict=td, break_when_any_done=False)
    done = roll.get(("next", "done"))[..., 0]
    assert done[0].tolist() == [False] * 4 + [True] + [False] * 5
    assert not bool(done[1].any())
    # After its reset, copy 0 restarts from the card's x0 at t = 0; copy 1 is untouched.
    obs = roll.get(("R1", "observation"))[:, :, 0]
    assert obs[0, 5].tolist() == [-8.0, -6.0, 0.0]
    assert torch.equal(roll.get("state")[1, 5], roll.get(("next", "state"))[1, 4])


def test_bad_actions():
    env = SwitchedTorchEnv("MR-v0", batch_size=(3,))
    td = env.reset()
    acting = next(g for g in env.group_map if bool(td.get((g, "mask")).all()))
    _set_actions(env, td, torch.zeros(3, 1, 1))
    other = next(g for g in env.group_map if g != acting)
    td.get((other, "action"))[:] = float("nan")  # ignored: that agent is not acting
    env.step(td.clone())
    td.get((acting, "action"))[1] = float("inf")
    with pytest.raises(ValueError, match=rf"{acting} at batch index 1 is not finite"):
        env.step(td)
    with pytest.raises(ValueError, match="x0 must be 2 finite numbers"):
        SwitchedTorchEnv("MR-v0", x0=[0.0, float("nan")])
    with pytest.raises(ValueError, match="no x0_distribution|random_x0"):
        SwitchedTorchEnv("MR-v0", x0=[0.0, 0.0], random_x0=True)


def test_out_of_bounds_actions_are_clipped():
    env = SwitchedTorchEnv("FO-v0", batch_size=(2,))
    td = env.reset()
    _set_actions(env, td, torch.tensor([[[1e6]], [[float(env.system.u_high[0])]]]))
    nxt = env.step(td).get(("next", "state"))
    assert torch.equal(nxt[0], nxt[1])


def test_collector_runs_with_auto_reset():
    env = SwitchedTorchEnv("FO-v0", batch_size=(16,), random_x0=True, seed=0)
    collector = Collector(
        env,
        None,
        frames_per_batch=16 * 60,
        total_frames=16 * 240,
        auto_register_policy_transforms=False,
    )
    horizon = env.system.horizon
    batches = 0
    for data in collector:
        step = data.get(("next", "R1", "info", "step"))[..., 0]
        done = data.get(("next", "done"))[..., 0]
        assert bool((step <= horizon).all())
        assert torch.equal(done, step == horizon)
        batches += 1
    collector.shutdown()
    assert batches == 4


@pytest.mark.parametrize("stacked", [False, True], ids=["per_agent", "stacked"])
@pytest.mark.parametrize("env_id", ["FO-v0", "MR-v0", "COULOMB-v0", "GRID-3-v0"])
def test_fast_wrapper_equals_stock_wrapper(env_id, stacked):
    make = _wrapped_stacked if stacked else _wrapped
    stock, fast = make(env_id), make(env_id, fast=True)
    check_env_specs(fast, seed=0)
    assert stock.group_map == fast.group_map
    assert stock.full_observation_spec == fast.full_observation_spec
    assert stock.full_action_spec == fast.full_action_spec
    assert stock.full_done_spec == fast.full_done_spec
    steps = load_system(env_id).horizon + 7
    torch.manual_seed(0)
    a = stock.rollout(steps, break_when_any_done=False)
    torch.manual_seed(0)
    b = fast.rollout(steps, break_when_any_done=False)
    assert set(a.keys(True, True)) == set(b.keys(True, True)) and (a == b).all()
    torch.manual_seed(1)
    ra = stock.rand_action()
    torch.manual_seed(1)
    assert (ra == fast.rand_action()).all()


# ---------------------------------------------------------------- stacked layout
# ``group_map="all_in_one_group"``: one group "agents" with an agent dimension, exactly as
# ``PettingZooWrapper(..., group_map=MarlGroupMapType.ALL_IN_ONE_GROUP)``.

STACKED = "all_in_one_group"


def _wrapped_stacked(env_id: str, fast: bool = False, **kw) -> PettingZooWrapper:
    cls = FastPettingZooWrapper if fast else PettingZooWrapper
    return cls(
        aec_env(env_id, **kw),
        use_mask=True,
        categorical_actions=False,
        group_map=MarlGroupMapType.ALL_IN_ONE_GROUP,
    )


def _agent_actions(system, steps: int, seed: int, batch: tuple[int, ...] = ()) -> torch.Tensor:
    # A different action for every agent (1.2x the bounds): (steps, *batch, R, m).
    rng = np.random.default_rng(seed)
    lo, hi = system.u_low * 1.2, system.u_high * 1.2
    shape = (steps, *batch, system.n_regions, system.control_dim)
    return torch.as_tensor(rng.uniform(lo, hi, size=shape).astype(np.float32))


def _set_agent_actions(env, td, u: torch.Tensor) -> None:
    # u: (*B, R, m), row i for agent i, written in either layout.
    if len(env.group_map) == 1 and len(next(iter(env.group_map.values()))) > 1:
        (group,) = env.group_map
        td.set((group, "action"), u.clone())
    else:
        for i, g in enumerate(env.group_map):
            td.set((g, "action"), u[..., i : i + 1, :].clone())


def _run_agents(env, actions: torch.Tensor) -> list:
    td = env.reset()
    out = []
    for a in actions:
        _set_agent_actions(env, td, a)
        stepped, td = env.step_and_maybe_reset(td)
        out.append(stepped.clone())
    return out


def test_stacked_layout_is_the_wrappers():
    env = SwitchedTorchEnv("MR-v0", batch_size=(3,), group_map=STACKED)
    assert env.group_map == {"agents": ["R1", "R2", "R3", "R4"]}
    td = env.rand_action(env.reset())
    assert td.get(("agents", "observation")).shape == (3, 4, 3)
    assert td.get(("agents", "action")).shape == (3, 4, 1)
    assert td.get(("agents", "mask")).shape == (3, 4)
    assert td.get(("agents", "info", "step")).shape == (3, 4)
    assert td.get(("agents", "done")).shape == (3, 4, 1)
    assert td.get("done").shape == (3, 1)
    nxt = env.step(td).get("next")
    assert nxt.get(("agents", "reward")).shape == (3, 4, 1)
    assert nxt.get(("agents", "mask")).sum(-1).tolist() == [1, 1, 1]
    # Real tensors (no stride-0 expanded views), so they can be written like the wrapper's.
    for out in (td, nxt):
        for key in out.keys(True, True):
            t = out.get(key)
            assert all(st != 0 or sz == 1 for st, sz in zip(t.stride(), t.shape, strict=True)), key
    # The enum members are the same layouts as their names.
    assert SwitchedTorchEnv("MR-v0", group_map=MarlGroupMapType.ALL_IN_ONE_GROUP).group_map == (
        env.group_map
    )
    per_agent = SwitchedTorchEnv("MR-v0", group_map=MarlGroupMapType.ONE_GROUP_PER_AGENT)
    assert per_agent.group_map == SwitchedTorchEnv("MR-v0").group_map


@pytest.mark.parametrize("env_id", ALL)
def test_check_env_specs_stacked(env_id):
    check_env_specs(SwitchedTorchEnv(env_id, group_map=STACKED), seed=0)


@pytest.mark.parametrize("batch_size", [(1,), (5,), (2, 3)])
def test_check_env_specs_batched_stacked(batch_size):
    env = SwitchedTorchEnv("GRID-3-v0", batch_size=batch_size, random_x0=True, group_map=STACKED)
    check_env_specs(env, seed=1)


@pytest.mark.parametrize("env_id", ["FO-v0", "MR-v0", "SEA-v0", "GRID-3-v0"])
def test_specs_match_the_wrapper_stacked(env_id):
    native, wrapped = SwitchedTorchEnv(env_id, group_map=STACKED), _wrapped_stacked(env_id)
    _same_leaves(native.full_observation_spec, wrapped.full_observation_spec, skip=("state",))
    _same_leaves(native.full_action_spec, wrapped.full_action_spec)
    _same_leaves(native.full_reward_spec, wrapped.full_reward_spec)
    _same_leaves(native.full_done_spec, wrapped.full_done_spec)
    for name in ("full_observation_spec", "full_action_spec", "full_reward_spec"):
        assert getattr(native, name)["agents"].shape == getattr(wrapped, name)["agents"].shape
    assert native.reset_keys == wrapped.reset_keys
    assert native.group_map == wrapped.group_map
    assert list(native.group_map) == list(wrapped.group_map)


@pytest.mark.parametrize("env_id", ["FO-v0", "MR-v0", "SEA-v0", "COULOMB-v0", "GRID-3-v0"])
def test_native_equals_wrapped_aec_stacked(env_id):
    system = load_system(env_id)
    actions = _agent_actions(system, system.horizon + 3, seed=3)  # crosses one auto-reset
    native = SwitchedTorchEnv(env_id, group_map=STACKED)
    wrapped = _wrapped_stacked(env_id)
    _compare(_run_agents(native, actions), _run_agents(wrapped, actions), env_id)


@pytest.mark.parametrize(("env_id", "x0"), BOUNDARY_STARTS)
def test_native_equals_wrapped_aec_from_a_boundary_stacked(env_id, x0):
    system = load_system(env_id)
    actions = _agent_actions(system, 20, seed=4)
    native = SwitchedTorchEnv(env_id, x0=x0, group_map=STACKED)
    wrapped = _wrapped_stacked(env_id, x0=x0)
    _compare(_run_agents(native, actions), _run_agents(wrapped, actions), (env_id, x0))


@pytest.mark.parametrize("env_id", ["FO-v0", "MR-v0", "GRID-3-v0"])
def test_stacked_equals_per_agent_layout(env_id):
    # Same trajectory; each per-agent group is one row of the stacked group.
    system = load_system(env_id)
    actions = _agent_actions(system, system.horizon + 3, seed=5, batch=(2,))
    kw = {"batch_size": (2,), "random_x0": system.x0_distribution is not None, "seed": 0}
    stacked = _run_agents(SwitchedTorchEnv(env_id, group_map=STACKED, **kw), actions)
    per_agent = _run_agents(SwitchedTorchEnv(env_id, **kw), actions)
    for k, (a, b) in enumerate(zip(stacked, per_agent, strict=True)):
        for key in a.keys(True, True):
            if "agents" not in key:
                assert torch.equal(a.get(key), b.get(key)), (k, key)
                continue
            pos = key.index("agents")
            for i, g in enumerate(system.region_names):
                row = a.get(key)[:, i : i + 1]
                other = b.get((*key[:pos], g, *key[pos + 1 :]))
                assert torch.equal(row, other), (k, key, g)


def test_collector_runs_with_auto_reset_stacked():
    env = SwitchedTorchEnv("MR-v0", batch_size=(8,), random_x0=True, seed=0, group_map=STACKED)
    horizon = env.system.horizon
    collector = Collector(
        env,
        None,
        frames_per_batch=8 * 100,
        total_frames=8 * 400,
        auto_register_policy_transforms=False,
    )
    batches = 0
    for data in collector:
        step = data.get(("next", "agents", "info", "step"))
        done = data.get(("next", "done"))[..., 0]
        assert step.shape == (8, 100, 4)
        assert bool((step <= horizon).all())
        assert torch.equal(done, step[..., 0] == horizon)
        assert torch.equal(
            data.get(("next", "agents", "done"))[..., 0], done[..., None].expand(-1, -1, 4)
        )
        assert bool((data.get(("agents", "mask")).sum(-1) == 1).all())
        batches += 1
    collector.shutdown()
    assert batches == 4


def test_set_state_reset_and_partial_auto_reset_stacked():
    env = SwitchedTorchEnv("MR-v0", batch_size=(2,), group_map=STACKED)
    x = torch.tensor([[-3.0, -3.0], [1.0, 2.0]], dtype=torch.float64)
    td = env.reset(TensorDict({"state": x}, batch_size=(2,)), set_state=True)
    assert torch.equal(td.get("state"), x)
    td.get(("agents", "info", "step"))[0] = env.system.horizon - 5  # every agent's copy
    roll = env.rollout(10, auto_reset=False, tensordict=td, break_when_any_done=False)
    done = roll.get(("next", "done"))[..., 0]
    assert done[0].tolist() == [False] * 4 + [True] + [False] * 5
    assert not bool(done[1].any())
    assert torch.equal(
        roll.get(("next", "agents", "done"))[..., 0], done[..., None].expand(2, 10, 4)
    )
    obs = roll.get(("agents", "observation"))
    assert obs[0, 5].tolist() == [[-8.0, -6.0, 0.0]] * 4  # copy 0 restarted, every agent
    assert roll.get(("agents", "info", "step"))[0, 5].tolist() == [0.0] * 4
    assert torch.equal(roll.get("state")[1, 5], roll.get(("next", "state"))[1, 4])
    assert bool((roll.get(("agents", "mask")).sum(-1) == 1).all())


def test_bad_actions_and_group_map_stacked():
    env = SwitchedTorchEnv("MR-v0", batch_size=(3,), group_map=STACKED)
    td = env.reset()
    mask = td.get(("agents", "mask"))[0]
    acting = int(mask.to(torch.int64).argmax())
    _set_agent_actions(env, td, torch.zeros(3, 4, 1))
    other = (acting + 1) % 4
    td.get(("agents", "action"))[:, other] = float("nan")  # ignored: not acting
    env.step(td.clone())
    td.get(("agents", "action"))[2, acting] = float("nan")
    name = env.system.region_names[acting]
    with pytest.raises(ValueError, match=rf"action of {name} at batch index 2 is not finite"):
        env.step(td)
    for bad in ("agents", "ALL_IN_ONE_GROUP", None, {"agents": ["R1", "R2", "R3", "R4"]}):
        with pytest.raises(ValueError, match=r"MR-v0: group_map must be .* got"):
            SwitchedTorchEnv("MR-v0", group_map=bad)


# ---------------------------------------------------------------- read_steps over layouts


def _rollout_with(env, actions: torch.Tensor):
    # actions: (T, B, R, m); returns the [B, T] rollout with those actions.
    it = iter(actions)

    def policy(td):
        _set_agent_actions(env, td, next(it))
        return td

    return env.rollout(actions.shape[0], policy=policy, break_when_any_done=False)


@pytest.mark.parametrize("env_id", ["FO-v0", "MR-v0", "GRID-3-v0"])
def test_read_steps_is_the_same_from_both_layouts(env_id):
    from switched_marl.algorithms.offpolicy.transitions import EnvLayout, read_steps, step_keys

    system = load_system(env_id)
    actions = _agent_actions(system, system.horizon + 9, seed=6, batch=(3,))
    kw = {"batch_size": (3,), "random_x0": system.x0_distribution is not None, "seed": 1}
    per_env = SwitchedTorchEnv(env_id, **kw)
    st_env = SwitchedTorchEnv(env_id, group_map=STACKED, **kw)
    per_layout = EnvLayout.of(per_env, system.region_names)
    st_layout = EnvLayout.of(st_env, system.region_names)
    assert per_layout == EnvLayout.per_agent(system.region_names)
    assert st_layout == EnvLayout("all_in_one_group", ("agents",), system.n_regions)
    per_batch, st_batch = _rollout_with(per_env, actions), _rollout_with(st_env, actions)
    ref = read_steps(per_batch, list(system.region_names))  # the list form still works
    for steps in (
        read_steps(per_batch, per_layout),
        read_steps(st_batch, st_layout),
        read_steps(st_batch.select(*step_keys(st_layout)), st_layout),
        read_steps(st_batch[1], st_layout),  # one copy, [T]
    ):
        for field in ref.__dataclass_fields__:
            want = getattr(ref, field)
            if steps.active.shape[0] == 1:
                want = want[1:2]
            got = getattr(steps, field)
            assert got.dtype == want.dtype and torch.equal(got, want), field
    # The trajectory really switches regions and crosses the horizon.
    assert ref.done.any() and (ref.active != ref.active[:, :1]).any()


def test_env_layout_of_the_wrappers_and_bad_group_maps():
    from switched_marl.algorithms.offpolicy.transitions import EnvLayout

    names = load_system("MR-v0").region_names
    assert EnvLayout.of(_wrapped("MR-v0"), names) == EnvLayout.per_agent(names)
    assert EnvLayout.of(_wrapped_stacked("MR-v0", fast=True), names).groups == ("agents",)
    assert EnvLayout.of(_wrapped_stacked("MR-v0"), names).is_stacked

    class Fake:
        def __init__(self, group_map):
            self.group_map = group_map

    bad = [
        {"agents": list(reversed(names))},  # wrong agent order
        {"agents": names[:3]},  # a region missing
        {"a": names[:2], "b": names[2:]},  # neither layout
        {names[0]: [names[1]], names[1]: [names[0]], **{r: [r] for r in names[2:]}},
        {},
    ]
    for group_map in bad:
        with pytest.raises(ValueError, match="group_map"):
            EnvLayout.of(Fake(group_map), names)
    with pytest.raises(ValueError, match="group_map"):
        EnvLayout.of(object(), names)
    with pytest.raises(ValueError, match="group name"):
        EnvLayout("all_in_one_group", ("a", "b"), 2)
    with pytest.raises(ValueError, match="kind"):
        EnvLayout("stacked", ("a",), 2)


def test_make_env_group_map():
    from switched_marl.training.env import make_env

    names = load_system("MR-v0").region_names
    for backend in ("native", "pettingzoo"):
        for gm in ("all_in_one_group", MarlGroupMapType.ALL_IN_ONE_GROUP):
            env = make_env("MR-v0", backend, group_map=gm)
            assert env.group_map == {"agents": names}, (backend, gm)
        assert make_env("MR-v0", backend).group_map == {r: [r] for r in names}
        with pytest.raises(ValueError, match="MR-v0: group_map must be"):
            make_env("MR-v0", backend, group_map="stacked")
    native = make_env("MR-v0", "native", group_map=STACKED, batch_size=(2,))
    assert isinstance(native, SwitchedTorchEnv) and native.batch_size == (2,)

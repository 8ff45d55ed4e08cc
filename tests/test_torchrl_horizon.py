"""TorchRL side of issue 23: the horizon as termination (native env and through TorchRL's
wrapper), bounded observation specs, no stepping past tf, and the mask-aware replay
transform with a TorchRL loss."""

from __future__ import annotations

import warnings

import pytest
import torch

pytest.importorskip("torchrl")

from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import PettingZooWrapper
from torchrl.envs.utils import check_env_specs
from torchrl.objectives import DDPGLoss, ValueEstimators

from switched_marl.envs.aec import aec_env
from switched_marl.envs.torchrl_env import SwitchedTorchEnv
from switched_marl.envs.torchrl_mask import ActedTransitions, acted_steps


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def _last_step_flags(td, group: str) -> tuple[bool, bool, bool, bool]:
    nxt = td[..., -1]["next"]
    return (
        bool(nxt["terminated"].all()),
        bool(nxt["truncated"].any()),
        bool(nxt[group, "terminated"].all()),
        bool(nxt[group, "truncated"].any()),
    )


@pytest.mark.parametrize("group_map", ["one_group_per_agent", "all_in_one_group"])
def test_native_env_terminates_at_the_horizon(group_map: str) -> None:
    env = SwitchedTorchEnv("FO-v0", batch_size=(3,), group_map=group_map)
    group = next(iter(env.group_map))
    td = env.rollout(100, break_when_any_done=False)
    assert _last_step_flags(td, group) == (True, False, True, False)
    assert not bool(td[..., :-1]["next", "terminated"].any())
    old = SwitchedTorchEnv(
        "FO-v0", batch_size=(3,), group_map=group_map, horizon_signal="truncated"
    )
    td = old.rollout(100, break_when_any_done=False)
    assert _last_step_flags(td, group) == (False, True, False, True)
    check_env_specs(env)
    check_env_specs(old)


def test_torchrls_wrapper_sees_the_termination() -> None:
    env = PettingZooWrapper(aec_env("FO-v0"), use_mask=True, categorical_actions=False)
    td = env.rollout(200, break_when_any_done=True)
    assert td.shape == (100,)
    assert _last_step_flags(td, "R1") == (True, False, True, False)


def test_native_env_refuses_to_step_past_the_horizon() -> None:
    env = SwitchedTorchEnv("FO-v0", batch_size=(2,))
    td = env.reset()
    for _ in range(100):
        td = env.rand_action(td)
        td = env.step(td)["next"]
    with pytest.raises(RuntimeError, match="past the horizon.*batch index 0"):
        env.step(env.rand_action(td))
    # TorchRL's own auto-reset resets instead.
    stepped, after = env.step_and_maybe_reset(env.rand_action(env.reset()))
    assert int(after["R1", "info", "step"].max()) == 1


def test_observation_spec_is_bounded() -> None:
    env = SwitchedTorchEnv("MR-v0")
    spec = env.observation_spec["R1", "observation"]
    assert torch.isfinite(spec.space.low).all() and torch.isfinite(spec.space.high).all()
    assert float(spec.space.high[0, -1]) == env.system.tf
    with pytest.raises(ValueError, match="norm > "):
        env.reset(
            env.reset().set("state", torch.tensor([1e3, 0.0], dtype=torch.float64)), set_state=True
        )


def _batch():
    # Random starts in MR-v0's x0 box visit several regions.
    env = SwitchedTorchEnv("MR-v0", batch_size=(8,), random_x0=True, seed=0)
    return env, env.rollout(200, break_when_any_done=False)


def test_acted_transitions_keep_only_the_groups_own_steps() -> None:
    env, td = _batch()
    counts = {g: int(td[g, "mask"].sum()) for g in env.group_map}
    assert sum(counts.values()) == td.numel()
    for g, count in counts.items():
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(td.numel()), batch_size=32, transform=ActedTransitions(g)
        )
        rb.extend(td)
        assert len(rb) == count
        if count:
            assert bool(rb.sample()[g, "mask"].all())
    stacked = SwitchedTorchEnv("MR-v0", batch_size=(2,), group_map="all_in_one_group")
    with pytest.raises(ValueError, match="group of one agent"):
        acted_steps(stacked.rollout(3), "agents")
    with pytest.raises(KeyError, match="'R9', 'mask'"):
        acted_steps(td, "R9")


def test_acted_transitions_feed_a_torchrl_loss_without_bootstrap_at_tf() -> None:
    env, td = _batch()
    g = max(env.group_map, key=lambda g: int(td[g, "mask"].sum()))
    data = acted_steps(td, g)
    n, m = env.system.state_dim, env.system.control_dim
    actor = TensorDictModule(
        torch.nn.Sequential(torch.nn.Linear(n + 1, 16), torch.nn.Tanh(), torch.nn.Linear(16, m)),
        in_keys=[(g, "observation")],
        out_keys=[(g, "action")],
    )

    class Critic(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = torch.nn.Linear(n + 1 + m, 1)

        def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
            return self.net(torch.cat([obs, act], -1))

    critic = TensorDictModule(
        Critic(), in_keys=[(g, "observation"), (g, "action")], out_keys=[(g, "state_action_value")]
    )
    loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
    loss.set_keys(
        reward=(g, "reward"),
        done=(g, "done"),
        terminated=(g, "terminated"),
        state_action_value=(g, "state_action_value"),
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=1.0)
    out = loss(data)
    assert torch.isfinite(out["loss_actor"]) and torch.isfinite(out["loss_value"])
    # TD0 stops bootstrapping at the horizon: the target there is the reward alone.
    target = loss.value_estimator.value_estimate(data.clone())
    last = data["next", g, "terminated"].reshape(-1)
    assert bool(last.any())
    torch.testing.assert_close(
        target.reshape(-1)[last], data["next", g, "reward"].reshape(-1)[last]
    )

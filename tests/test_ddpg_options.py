"""Options of the DDPG family on the row-native core: learning-rate and noise schedules,
the critic's activation, OU exploration, n-step transitions, denormal flushing.

Budgets are tiny (a few episodes of FO-v0 or MR-v0).
"""

from __future__ import annotations

import math

import pytest
import torch

from switched_marl.algorithms.ddpg import DDPG, SMADDPG, DDPGConfig, IDDPGConfig, SMADDPGConfig
from switched_marl.algorithms.offpolicy import RowActorCritic
from switched_marl.algorithms.offpolicy.transitions import Steps, TransitionBuilder, read_steps
from switched_marl.catalogue import load_system
from switched_marl.training.api import train

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

TINY = {"episodes": 2, "eval_every": 1}


# ---- learning-rate schedule and critic activation ---------------------------------------
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("lr_schedule", "step"),
        ("lr_final", -0.1),
        ("lr_final", 1.5),
        ("noise_schedule", "exp"),
        ("noise_final", -0.1),
        ("noise_final", 1.5),
        ("critic_activation", "gelu"),
    ],
)
def test_schedule_and_activation_validation_names_field_and_value(field, value):
    with pytest.raises(ValueError, match=rf"{field}.*{value!r}".replace("(", r"\(")):
        SMADDPGConfig(**{field: value})


def test_schedule_and_activation_defaults_are_table_i():
    for cls in (DDPGConfig, SMADDPGConfig, IDDPGConfig):
        cfg = cls()
        assert (cfg.lr_schedule, cfg.critic_activation) == ("constant", "relu"), cls
        assert cfg.noise_schedule == "constant", cls
    assert SMADDPG(load_system("FO-v0"), SMADDPGConfig()).config.critic_activation == "relu"


def test_lr_factor_shapes():
    from switched_marl.algorithms.ddpg import lr_factor

    assert lr_factor("constant", 0.7, 0.0) == 1.0
    assert lr_factor("linear", 0.0, 0.1) == 1.0
    assert lr_factor("linear", 0.5, 0.0) == pytest.approx(0.5)
    assert lr_factor("linear", 1.0, 0.1) == pytest.approx(0.1)
    assert lr_factor("cosine", 0.5, 0.0) == pytest.approx(0.5)
    assert lr_factor("cosine", 1.0, 0.2) == pytest.approx(0.2)
    assert lr_factor("cosine", 0.25, 0.0) == pytest.approx((1 + math.cos(math.pi / 4)) / 2)


def _train_two_batches(cls: type, config: DDPGConfig, algo: str) -> RowActorCritic:
    """Train ``cls(FO-v0, config)`` (as ``algo``) (``frames_per_batch = 100``) for 4 episodes on 2 env
    copies: two collected batches of 200 frames, the second from progress 0.5."""
    learner = cls(load_system("FO-v0"), config, seed=0)
    train_cfg = {"episodes": 4, "eval_every": 0, "num_envs": 2}
    result = train("FO-v0", algo, seed=0, train_overrides=train_cfg, algorithm=learner)
    assert result.summary["status"] == "completed"
    return learner


@pytest.mark.slow
@pytest.mark.parametrize("schedule", ["linear", "cosine"])
def test_lr_schedule_follows_training_progress(schedule):
    """Each batch's Adam steps run at lr = initial * f(frames before / total)."""
    from switched_marl.algorithms.ddpg import lr_factor
    from switched_marl.algorithms.offpolicy.stacked import RowAdam

    overrides = {"frames_per_batch": 100, "lr_schedule": schedule, "lr_final": 0.1}
    seen: list[tuple[int, set[float]]] = []
    step = RowAdam.step

    def spy(self, grads, lr, index):
        seen[-1][1].update(lr.tolist())
        return step(self, grads, lr, index)

    class Spy(SMADDPG):
        def observe(self, batch):
            seen.append((self.frames_seen, set()))
            return super().observe(batch)

    RowAdam.step = spy
    try:
        algo = _train_two_batches(Spy, SMADDPGConfig(**overrides), "smaddpg")
    finally:
        RowAdam.step = step
    assert algo.total_frames == 400 and [f for f, _ in seen] == [0, 200]
    for frames, lrs in seen:
        k = lr_factor(schedule, frames / 400, 0.1)
        assert sorted(lrs) == pytest.approx([1e-4 * k, 2e-4 * k])
    assert max(seen[1][1]) < 2e-4  # the second batch really ran at a lower rate


@pytest.mark.slow
def test_noise_schedule_scales_the_collected_noise():
    """With ``noise_schedule = "linear"`` to 0 the second of two batches is collected at
    half the noise: the row's multiplier is 0.5 and the actions' deviations from the actor
    (the noise actually added) shrink to about half."""
    from switched_marl.algorithms.ddpg import lr_factor

    overrides = {"frames_per_batch": 100, "noise_schedule": "linear", "noise": 0.02}
    seen: list[tuple[int, float, float]] = []

    class Spy(DDPG):
        def observe(self, batch):
            rows = read_steps(batch, self.layout)
            obs = rows.observation.reshape(1, -1, self.obs_dim)
            with torch.no_grad():
                mu = self.actor_forward(self.actor, obs)[0]
            dev = (rows.action.reshape(-1, self.m) - mu).std().item()
            seen.append((self.frames_seen, float(self.noise_factor[0]), dev))
            return super().observe(batch)

    algo = _train_two_batches(Spy, DDPGConfig(**overrides), "ddpg")
    assert [f for f, _, _ in seen] == [0, 200]
    for frames, scale, _ in seen:
        assert scale == pytest.approx(lr_factor("linear", frames / 400, 0.0))
    std = 0.02 * 20.0  # noise * the FO control range
    assert seen[0][2] == pytest.approx(std, rel=0.2)
    assert seen[1][2] == pytest.approx(std / 2, rel=0.2)
    assert float(algo.noise_factor[0]) == 0.0  # the end of the run
    with pytest.raises(RuntimeError, match="set_training_budget"):
        DDPG(load_system("FO-v0"), DDPGConfig(noise_schedule="cosine"))._apply_noise_schedule()


def test_lr_schedule_needs_the_budget_and_constant_is_untouched():
    system = load_system("FO-v0")
    algo = SMADDPG(system, SMADDPGConfig(lr_schedule="linear"))
    with pytest.raises(RuntimeError, match="set_training_budget"):
        algo._factors("lr")
    assert SMADDPG(system, SMADDPGConfig())._factors("lr").tolist() == [1.0]


@pytest.mark.slow
def test_constant_schedule_is_bitwise_the_default_run():
    kw = {"seed": 2, "train_overrides": TINY}
    base = train("FO-v0", "smaddpg", overrides={"batch_size": 16}, **kw)
    same = train(
        "FO-v0", "smaddpg", overrides={"batch_size": 16, "lr_final": 0.3}, **kw
    )  # lr_final is ignored by the default "constant" schedule
    assert [r["J"] for r in base.curve] == [r["J"] for r in same.curve]
    a, b = base.algorithm.state_dicts(), same.algorithm.state_dicts()
    assert all(torch.equal(a[k][n], b[k][n]) for k in a for n in a[k])


@pytest.mark.parametrize("name", ["elu", "silu"])
def test_critic_activation_is_used(name):
    """The critics' hidden layers use ``critic_activation``; the actor keeps ReLU."""
    import torch.nn.functional as F

    result = train(
        "FO-v0",
        "smaddpg",
        seed=0,
        train_overrides=TINY,
        overrides={"critic_activation": name, "batch_size": 16},
    )
    assert result.summary["status"] == "completed"
    core = result.algorithm
    act = {"elu": F.elu, "silu": F.silu}[name]
    obs, u = torch.randn(1, 5, core.obs_dim), torch.randn(1, 5, core.m)
    w1, b1, w2, b2, w3, b3 = (p[:1] for p in core.critics[0])
    z = torch.cat([(obs - core.obs_loc) / core.obs_scale, (u - core.act_loc) / core.act_scale], -1)
    h = act(act(z @ w1[0].T + b1[0]) @ w2[0].T + b2[0])
    expected = core.value_scale[0] * (h @ w3[0].T + b3[0])
    q = core.critic_forward([w1, b1, w2, b2, w3, b3], core.value_scale[:1], obs, u)
    torch.testing.assert_close(q, expected)
    a = [p[:1] for p in core.actor]
    x = (obs - core.obs_loc) / core.obs_scale
    for k in range(0, len(a) - 2, 2):
        x = F.relu(x @ a[k][0].T + a[k + 1][0])
    mu = core.u_center + core.u_half * torch.tanh(x @ a[-2][0].T + a[-1][0])
    torch.testing.assert_close(core.actor_forward(a, obs), mu)


# ---- OU exploration ------------------------------------------------------------------------
def _state_dicts_equal(a, b) -> None:
    sa, sb = a.algorithm.state_dicts(), b.algorithm.state_dicts()
    assert sa.keys() == sb.keys()
    for key in sa:
        for name in sa[key]:
            assert torch.equal(sa[key][name], sb[key][name]), (key, name)


def _collected_noise(core):
    """One batch of 2 episodes on 4 FO copies: R1's collected noise (action minus its
    actor; R1 acts throughout from x0 = 2 at these settings) and the batch."""
    from torchrl.collectors import Collector

    from switched_marl.training.env import make_env

    env = make_env("FO-v0", batch_size=(4,), seed=0, group_map="all_in_one_group")
    col = Collector(
        env,
        core.exploration_policy(env),
        frames_per_batch=800,
        total_frames=800,
        auto_register_policy_transforms=False,
    )
    batch = next(iter(col))
    col.shutdown()
    obs = batch["agents", "observation"][..., 0, :]
    with torch.no_grad():
        det = core.actor_forward([p[:1] for p in core.actor], obs.reshape(1, -1, 2))[0]
    noise = batch["agents", "action"][..., 0, :].reshape(-1, 1) - det
    return noise.reshape(4, 200), batch


@pytest.mark.slow
def test_ou_exploration_is_time_correlated_and_restarts_each_episode():
    ou = SMADDPG(load_system("FO-v0"), SMADDPGConfig(exploration="ou", noise=0.05), seed=0)
    n, batch = _collected_noise(ou)
    lag1 = torch.corrcoef(torch.stack([n[:, :-1].flatten(), n[:, 1:].flatten()]))[0, 1]
    assert lag1 > 0.9
    # sigma = 0.05 * 20 = 1: one step of the process from 0 has std sigma sqrt(dt) = 0.1,
    # so the first noise of each episode (steps 0 and 100, where t = 0) is small, while it
    # has wandered off by the end of the episode
    starts = batch["agents", "observation"][..., 0, -1] == 0
    assert bool(starts[:, 0].all()) and bool(starts[:, 100].all()) and int(starts.sum()) == 8
    first = n[:, [0, 100]].abs()
    late = n[:, 60:100].abs().mean()
    assert float(first.max()) < 0.5 and float(late) > 2 * float(first.mean())
    gauss = SMADDPG(load_system("FO-v0"), SMADDPGConfig(noise=0.05), seed=0)
    g, _ = _collected_noise(gauss)
    lag1_g = torch.corrcoef(torch.stack([g[:, :-1].flatten(), g[:, 1:].flatten()]))[0, 1]
    assert abs(float(lag1_g)) < 0.2


@pytest.mark.slow
def test_ou_training_is_deterministic_and_not_the_gaussian_run():
    over = {
        "exploration": "ou",
        "noise": 0.1,
        "batch_size": 16,
        "actor_hidden": [16],
        "critic_hidden": [16],
    }
    kw = {"seed": 4, "train_overrides": {**TINY, "random_x0": True}}
    runs = [train("MR-v0", "smaddpg", overrides=over, **kw) for _ in range(2)]
    assert runs[0].summary["updates"] > 0
    _state_dicts_equal(runs[0], runs[1])
    gauss = train("MR-v0", "smaddpg", overrides={**over, "exploration": "gaussian"}, **kw)
    assert gauss.curve[-1]["J"] != runs[0].curve[-1]["J"]


def test_ou_exploration_validation():
    with pytest.raises(ValueError, match="exploration"):
        SMADDPGConfig(exploration="brownian")
    with pytest.raises(ValueError, match="ou_theta"):
        SMADDPGConfig(exploration="ou", ou_theta=0.0)


# ---- n-step transitions ---------------------------------------------------------------------
def _toy_steps(n_envs: int = 2, horizon: int = 7, done_at: int = 4) -> Steps:
    obs = torch.arange(n_envs * horizon * 2, dtype=torch.float32).reshape(n_envs, horizon, 2)
    done = torch.zeros(n_envs, horizon, dtype=torch.bool)
    done[:, done_at] = True
    return Steps(
        observation=obs,
        action=torch.arange(n_envs * horizon, dtype=torch.float32).reshape(n_envs, horizon, 1),
        active=(torch.arange(horizon) % 2).expand(n_envs, horizon).clone(),
        reward=torch.arange(n_envs * horizon, dtype=torch.float32).reshape(n_envs, horizon),
        next_observation=obs + 100,
        next_region=torch.ones(n_envs, horizon, dtype=torch.int64),
        done=done,
    )


def test_n_step_transitions_sum_rewards_and_stop_at_the_horizon():
    td, agent, copy = TransitionBuilder(2, "step", 0.5, n_steps=3).build(_toy_steps())
    # copy 0: rewards 0..6, the horizon is reached at step 4; steps 4..6 wait for 2 more
    assert copy.tolist() == [0, 0, 0, 0, 1, 1, 1, 1]
    assert agent.tolist() == [0, 1, 0, 1] * 2  # the agent acting at each window's start
    c0 = td[:4]
    assert c0["next", "reward"].flatten().tolist() == [1.0, 2.75, 4.5, 5.0]
    assert c0["next", "discount"].flatten().tolist() == [0.125, 0.125, 0.125, 0.25]
    assert c0["next", "terminated"].flatten().tolist() == [False, False, True, True]
    assert c0["next", "observation"][:, 0].tolist() == [104.0, 106.0, 108.0, 108.0]
    assert c0["observation"][:, 0].tolist() == [0.0, 2.0, 4.0, 6.0]
    one = TransitionBuilder(2, "step", 0.5).build(_toy_steps())[0]
    assert one.shape[0] == 14 and bool((one["next", "discount"] == 0.5).all())


def test_n_step_transitions_span_collected_batches():
    """One step per collected batch (the paper's regime) gives the same transitions as
    the whole trajectory at once (TorchRL's MultiStepTransform keeps the window)."""
    steps = _toy_steps(horizon=12, done_at=6)
    whole = TransitionBuilder(1, "step", 0.9, n_steps=4).build(steps)[0]
    builder = TransitionBuilder(1, "step", 0.9, n_steps=4)
    parts = []
    for t in range(12):
        one = Steps(*(getattr(steps, f)[:, t : t + 1] for f in Steps.__dataclass_fields__))
        td = builder.build(one)[0]
        if td is not None:
            parts.append(td)
    # per step: copy 0 then copy 1, so order by copy to compare with the whole batch
    got = torch.cat(parts)
    order = torch.cat([torch.arange(0, got.shape[0], 2), torch.arange(1, got.shape[0], 2)])
    assert (got[order] == whole).all()


def test_n_step_validation():
    with pytest.raises(ValueError, match="n_steps"):
        SMADDPGConfig(n_steps=0)
    with pytest.raises(ValueError, match="transitions='step'"):
        IDDPGConfig(n_steps=3)
    with pytest.raises(ValueError, match="own_turn"):
        TransitionBuilder(2, "own_turn", 1.0, n_steps=2)


@pytest.mark.slow
def test_denormals_are_flushed_during_training_only_and_change_no_run(monkeypatch):
    from switched_marl.training.api import train_lockstep
    from switched_marl.training.numerics import denormals_flushed, training_numerics

    if not torch.set_flush_denormal(False):
        pytest.skip("this CPU cannot flush denormals")
    # the magnitude where float32 holds a decaying Adam moment: 0.9 * 4 ulp rounds to 4 ulp
    stuck = torch.tensor([4 * 2.0**-149])
    assert torch.equal(stuck * 0.9, stuck)
    with training_numerics(None, True):
        assert float(torch.tensor([4 * 2.0**-149]) * 0.9) == 0.0
    assert not denormals_flushed()

    seen: list[bool] = []
    observe = RowActorCritic.observe

    def spy_observe(self, *args, **kwargs):
        seen.append(denormals_flushed())
        return observe(self, *args, **kwargs)

    monkeypatch.setattr(RowActorCritic, "observe", spy_observe)
    kwargs = {"train_overrides": TINY, "overrides": {"batch_size": 16}}
    runs = {}
    for flush in (True, False):
        seen.clear()
        plain = train("FO-v0", "ddpg", seed=1, flush_denormal=flush, **kwargs)
        grouped = train_lockstep("FO-v0", "ddpg", seeds=[1, 2], flush_denormal=flush, **kwargs)
        assert seen and set(seen) == {flush}
        assert not denormals_flushed()  # restored after each run
        runs[flush] = [r.algorithm.state_dicts() for r in (plain, *grouped)]
    for on, off in zip(runs[True], runs[False], strict=True):
        for net in on:
            for name in on[net]:
                assert torch.equal(on[net][name], off[net][name]), (net, name)

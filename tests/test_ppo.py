"""The row-native PPO core: its loss is TorchRL's ``ClipPPOLoss``, its advantages TorchRL's
``GAE`` with the horizon's termination, R stacked rows are R single runs, a killed group
resumes bitwise, the presets follow the rule of the other algorithms, and PPO and SMAPPO
learn on FO-v0."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from test_offpolicy import _params
from torch import nn

from switched_marl.algorithms.ddpg.config import DDPGConfig, SMADDPGConfig
from switched_marl.algorithms.onpolicy import PPOConfig, SMAPPOConfig
from switched_marl.algorithms.onpolicy.policy import SAMPLE_KEY
from switched_marl.algorithms.onpolicy.variants import PPO, SMAPPO
from switched_marl.algorithms.presets import default_preset_path, resolve
from switched_marl.catalogue import load_system
from switched_marl.training import Callbacks, Row, train, train_rows

TINY = {"actor_hidden": [16, 16], "critic_hidden": [16, 16], "batch_size": 16}


# ---- the loss and the advantages against TorchRL ----------------------------------------
class _Actor(nn.Module):
    """The core's row-0 actors as one torch module: ``(loc, scale)`` of the acting region's
    Gaussian (the composite policy for per-region actors)."""

    def __init__(self, core, actor, log_std):
        super().__init__()
        self.core, self.actor, self.log_std = core, actor, log_std

    def forward(self, obs, region):
        mean, log_std = self.core.active_policy(
            list(self.actor), self.log_std, obs[None], region[None]
        )
        return mean[0], log_std[0].exp()


class _Critic(nn.Module):
    def __init__(self, core, critic):
        super().__init__()
        self.core, self.critic = core, critic

    def forward(self, obs):
        return self.core.value(list(self.critic), obs[None])[0]


def _torchrl_modules(core):
    from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

    actor_params = nn.ParameterList([nn.Parameter(p.clone()) for p in core.actor])
    log_std = nn.Parameter(core.log_std.clone())
    net = TensorDictModule(
        _Actor(core, actor_params, log_std),
        in_keys=["observation", "region"],
        out_keys=["loc", "scale"],
    )
    actor = ProbabilisticActor(
        net,
        in_keys=["loc", "scale"],
        distribution_class=IndependentNormal,
        return_log_prob=True,
    )
    critic_params = nn.ParameterList([nn.Parameter(p.clone()) for p in core.critic])
    critic = ValueOperator(_Critic(core, critic_params), in_keys=["observation"])
    return actor, critic, [*actor_params, log_std], list(critic_params)


@pytest.mark.parametrize("normalize", [False, True])
@pytest.mark.parametrize("cls", [PPO, SMAPPO], ids=["ppo", "smappo"])
def test_loss_equals_torchrl_clip_ppo_loss(float64, cls, normalize):
    """The core's per-row losses and their gradients are ClipPPOLoss's (l2 critic, no
    entropy bonus) on the same minibatch and parameters, with clipping active."""
    from torchrl.objectives import ClipPPOLoss

    system = load_system("MR-v0")
    core = cls(system, cls.config_class(**TINY, normalize_advantage=normalize), seed=0)
    g = torch.Generator().manual_seed(1)
    b = 64
    obs = torch.cat([torch.rand(b, 2, generator=g) * -10, torch.rand(b, 1, generator=g) * 2], -1)
    region = torch.as_tensor(system.region_of(obs[:, :2].numpy()), dtype=torch.int64)
    with torch.no_grad():
        mean, log_std = core.active_policy(core.actor, core.log_std, obs[None], region[None])
    sample = mean[0] + torch.randn(b, 1, generator=g) * log_std[0].exp()
    from switched_marl.algorithms.onpolicy.losses import normal_log_prob

    # old log-probs off the current ones by up to +-0.6: both clip sides are exercised
    old = normal_log_prob(mean[0], log_std[0], sample) + (torch.rand(b, generator=g) - 0.5) * 1.2
    mb = {
        "obs": obs[None],
        "sample": sample[None],
        "active": region[None],
        "old_log_prob": old[None],
        "advantage": torch.randn(1, b, generator=g),
        "value_target": -20 * torch.rand(1, b, 1, generator=g),
    }
    actor, critic, actor_params, critic_params = _torchrl_modules(core)
    loss = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=0.2,
        entropy_bonus=False,
        loss_critic_type="l2",
        critic_coeff=1.0,
        normalize_advantage=normalize,
    )
    td = TensorDict(
        {
            "observation": obs,
            "region": region,
            "action": sample,
            "action_log_prob": old,
            "advantage": mb["advantage"][0, :, None],
            "value_target": mb["value_target"][0],
        },
        batch_size=[b],
    )
    out = loss(td)
    assert 0 < float(out["clip_fraction"]) < 1
    leaves = [p.detach().requires_grad_() for p in (*core.actor, core.log_std)]
    critic_leaves = [p.detach().requires_grad_() for p in core.critic]
    objective, value_loss, clip_fraction = core.losses(leaves[:-1], leaves[-1], critic_leaves, mb)
    assert float(objective[0].detach()) == pytest.approx(
        float(out["loss_objective"]), abs=1e-6, rel=1e-6
    )
    assert float(value_loss[0].detach()) == pytest.approx(
        float(out["loss_critic"]), abs=1e-6, rel=1e-6
    )
    assert float(clip_fraction[0]) == pytest.approx(float(out["clip_fraction"]))
    theirs = torch.autograd.grad(out["loss_objective"], actor_params)
    mine = torch.autograd.grad(objective.sum(), leaves)
    for a, t in zip(mine, theirs, strict=True):
        torch.testing.assert_close(a, t, atol=1e-6, rtol=1e-6)
    theirs = torch.autograd.grad(out["loss_critic"], critic_params)
    mine = torch.autograd.grad(value_loss.sum(), critic_leaves)
    for a, t in zip(mine, theirs, strict=True):
        torch.testing.assert_close(a, t, atol=1e-6, rtol=1e-6)


def _rollout(core, system, frames: int):
    """A real collected batch of ``frames`` steps of one env copy under ``core``'s policy."""
    from torchrl.collectors import Collector

    from switched_marl.training.env import make_env

    env = make_env(system, seed=0, group_map="all_in_one_group")
    collector = Collector(
        env, core.exploration_policy(env), frames_per_batch=frames, total_frames=frames
    )
    batch = next(iter(collector))
    collector.shutdown()
    return batch


@pytest.mark.parametrize("gamma", [1.0, 0.97])
def test_gae_equals_torchrl_gae_with_the_horizons_termination(float64, gamma):
    """Over a batch that crosses the horizon (150 steps, 100 per episode): the advantages
    and value targets are TorchRL's GAE module's on the same batch and critic; the step at
    tf is terminated, so its advantage is r - V(x) (nothing bootstrapped past tf), while
    the batch's last step (mid-episode) bootstraps."""
    from torchrl.modules import ValueOperator
    from torchrl.objectives.value import GAE

    system = load_system("FO-v0")
    core = PPO(system, PPOConfig(**TINY, gamma=gamma, frames_per_batch=150), seed=0)
    batch = _rollout(core, system, 150)
    data = core.rollout(batch)
    g = "agents"
    td = TensorDict(
        {
            "observation": batch[g, "observation"][:, 0].double(),
            ("next", "observation"): batch["next", g, "observation"][:, 0].double(),
            ("next", "reward"): batch["next", g, "reward"][:, 0].double(),
            ("next", "done"): batch["next", "done"],
            ("next", "terminated"): batch["next", "terminated"],
        },
        batch_size=[150],
    )
    assert bool(td["next", "terminated"][99]) and not bool(td["next", "terminated"][149])
    critic = ValueOperator(_Critic(core, core.critic), in_keys=["observation"])
    gae = GAE(gamma=gamma, lmbda=0.95, value_network=critic)
    out = gae(td)
    torch.testing.assert_close(data["advantage"][0], out["advantage"][:, 0])
    torch.testing.assert_close(data["value_target"][0], out["value_target"])
    with torch.no_grad():
        v = core.value(core.critic, td["observation"][None])[0, :, 0]
        v_next = core.value(core.critic, td["next", "observation"][None])[0, :, 0]
    r = td["next", "reward"][:, 0]
    torch.testing.assert_close(data["advantage"][0, 99], r[99] - v[99])
    torch.testing.assert_close(data["advantage"][0, 149], r[149] + gamma * v_next[149] - v[149])
    # the behaviour log-probs are those of the stored (unclipped) samples
    assert batch[SAMPLE_KEY].shape == (150, 1)


# ---- stacked rows, checkpoints ----------------------------------------------------------
@pytest.mark.parametrize("algo", ["ppo", "smappo"])
def test_rows_equal_single_runs(float64, algo):
    """Each row of a stacked group is the run of its seed alone (float64): curves, counts
    and every parameter; rows with their own learning rates and clip range too."""
    kw = {
        "preset": None,
        "overrides": {**TINY, "frames_per_batch": 50, "epochs": 2},
        "train_overrides": {"episodes": 3, "eval_every": 1},
    }
    own = [{}, {"actor_lr": 1e-3, "clip_epsilon": 0.1}, {"critic_lr": 1e-3, "gae_lambda": 0.8}]
    rows = train_rows("MR-v0", algo, [Row(s, o) for s, o in zip([0, 1, 2], own, strict=True)], **kw)
    for seed, extra, stacked in zip([0, 1, 2], own, rows, strict=True):
        alone_kw = {**kw, "overrides": {**kw["overrides"], **extra}}
        alone = train("MR-v0", algo, seed=seed, logger=None, **alone_kw)
        assert [c["J"] for c in stacked.curve] == pytest.approx([c["J"] for c in alone.curve])
        assert stacked.algorithm.agent_stats() == alone.algorithm.agent_stats()
        a, b = _params(stacked), _params(alone)
        assert a.keys() == b.keys()
        for key in a:
            torch.testing.assert_close(a[key], b[key], rtol=1e-12, atol=1e-12, msg=key)
    assert not torch.equal(_params(rows[0])["critic/0.weight"], _params(rows[1])["critic/0.weight"])


class _Killed(BaseException):
    """Stands for the process being killed (not caught by the loop)."""


class _KillAt(Callbacks):
    def __init__(self, episode: int | None) -> None:
        self.episode = episode

    def on_evaluated(self, slot: int, row: dict) -> None:
        if self.episode is not None and row["episode"] >= self.episode:
            raise _Killed


@pytest.mark.parametrize("algo", ["ppo", "smappo"])
def test_a_killed_group_resumes_from_its_checkpoint_bitwise(algo, tmp_path):
    """Rollouts that end mid-episode (150 steps, 100 per episode) and a linear learning
    rate: the resumed group ends as the uninterrupted one, bitwise."""
    rows = [Row(0, {"actor_lr": 1e-4}), Row(1, {"actor_lr": 3e-4})]
    kw = {
        "overrides": {**TINY, "frames_per_batch": 150, "epochs": 2, "lr_schedule": "linear"},
        "train_overrides": {"episodes": 6, "eval_every": 2},
    }
    plain = train_rows("FO-v0", algo, rows, **kw)
    ckpt = tmp_path / "group.pt"
    with pytest.raises(_Killed):
        train_rows("FO-v0", algo, rows, checkpoint=ckpt, callbacks=_KillAt(4), **kw)
    assert ckpt.is_file()
    torch.load(ckpt, weights_only=True)  # plain data: nothing in it can run code
    resumed = train_rows("FO-v0", algo, rows, checkpoint=ckpt, **kw)
    assert not ckpt.exists()
    for a, b in zip(plain, resumed, strict=True):
        assert [c["J"] for c in a.curve] == [c["J"] for c in b.curve]
        assert a.algorithm.agent_stats() == b.algorithm.agent_stats()
        for key, value in _params(a).items():
            assert torch.equal(value, _params(b)[key]), key


# ---- configuration and presets -----------------------------------------------------------
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("clip_epsilon", 1.5),
        ("gae_lambda", 0.0),
        ("epochs", 0),
        ("agents", "both"),
        ("batch_size", 2.5),
    ],
)
def test_bad_config_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        PPOConfig(**{field: value})


def test_presets_share_the_ddpg_counterparts_configuration():
    """On FO-v0, MR-v0 and a card no preset names, every field PPO shares with DDPG
    resolves as in its counterpart's preset (PPO: DDPG's, SMAPPO: SMADDPG's), except the
    rollout length (PPO's own regime); PPO's own fields are its paper's."""
    ddpg_fields = {f.name for f in dataclasses.fields(DDPGConfig)} - {"frames_per_batch"}
    for algo, cls, counterpart, their_cls in (
        ("ppo", PPOConfig, "ddpg", DDPGConfig),
        ("smappo", SMAPPOConfig, "smaddpg", SMADDPGConfig),
    ):
        for env_id in ("FO-v0", "MR-v0", "EX1-v0"):
            ours, train_cfg = resolve(cls, env_id, default_preset_path(algo))
            theirs, their_train = resolve(their_cls, env_id, default_preset_path(counterpart))
            shared = {f.name for f in dataclasses.fields(ours)} & ddpg_fields
            assert {n: getattr(ours, n) for n in shared} == {
                n: getattr(theirs, n) for n in shared
            }, (algo, env_id)
            assert train_cfg == their_train
            assert (ours.frames_per_batch, ours.epochs, ours.clip_epsilon) == (2048, 10, 0.2)
            assert (ours.gae_lambda, ours.activation, ours.init_log_std) == (0.95, "tanh", 0.0)


@pytest.mark.parametrize(("algo", "cls"), [("ppo", PPOConfig), ("smappo", SMAPPOConfig)])
def test_search_space_has_the_common_knobs_ppo_has_and_its_own(algo, cls):
    """The common space minus the knobs PPO lacks, plus PPO's own; every range holds the
    preset's value."""
    from switched_marl.algorithms.base import TrainConfig
    from switched_marl.catalogue import data_dir
    from switched_marl.tune.space import load_search_space

    search = data_dir("algorithms") / "search"
    space = load_search_space(search / f"{algo}.toml")
    space.check_fields(cls, TrainConfig)
    common = {p.name for p in load_search_space(search / "common.toml").params}
    names = {p.name for p in space.params}
    assert names & common == common - {"noise", "noise_schedule", "tau"}
    assert names - common == {
        "clip_epsilon",
        "gae_lambda",
        "epochs",
        "init_log_std",
        "normalize_advantage",
    }
    preset, _ = resolve(cls, "FO-v0", default_preset_path(algo))
    for p in space.params:
        if p.kind in ("float", "int") and p.target != "train" and p.unit is None:
            assert p.spec["low"] <= getattr(preset, p.name) <= p.spec["high"], p.name


@pytest.mark.parametrize(("algo", "cls"), [("ppo", PPOConfig), ("smappo", SMAPPOConfig)])
def test_a_catalogue_preset_is_one_configuration_for_every_card(algo, cls):
    import tomllib

    from switched_marl.bench.protocol import preset_track
    from switched_marl.catalogue import data_dir, env_ids

    path = data_dir("algorithms") / "catalogue" / f"{algo}.toml"
    data = tomllib.loads(path.read_text())
    assert data["track"] == "catalogue" and "envs" not in data
    assert preset_track(path)[0] == "catalogue"
    configs = {env: resolve(cls, env, path)[0] for env in env_ids()}
    assert all(c == cls() for c in configs.values())  # the dataclass: the paper's values
    assert configs["FO-v0"].actor_hidden == (256, 256) == configs["FO-v0"].critic_hidden


def test_registered_and_the_configs_load_without_torch():
    import subprocess
    import sys

    from switched_marl.algorithms.registry import get_algorithm, get_config_class

    for name in ("ppo", "smappo"):
        assert get_config_class(name) is get_algorithm(name).config_class
    code = (
        "import sys\n"
        "from switched_marl.algorithms.registry import get_config_class\n"
        "print(get_config_class('smappo')().agents, 'torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["per_region", "False"], out.stdout + out.stderr


# ---- learning ---------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo", "smappo"])
def test_learns_to_beat_zero_control_on_fo(algo):
    """200 episodes (10 env copies, one update per episode of each copy), seed 0: the
    final deterministic policy costs less than zero control on FO-v0."""
    result = train(
        "FO-v0",
        algo,
        seed=0,
        logger=None,
        overrides={"frames_per_batch": 100},
        train_overrides={"episodes": 200, "eval_every": 0, "num_envs": 10},
    )
    j_zero = load_system("FO-v0").zero_control_cost()
    assert result.summary["status"] == "completed"
    assert result.summary["final"]["J"] < j_zero

"""MADDPG on the row-native core: its losses are TorchRL's ``DDPGLoss`` with a composite
actor and a centralised critic, R stacked rows are R single runs, it resumes bitwise, and
its preset follows the rule for algorithms beyond the paper."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from switched_marl.algorithms import registry
from switched_marl.algorithms.ddpg import DDPGConfig, SMADDPGConfig
from switched_marl.algorithms.offpolicy.maddpg import MADDPG
from switched_marl.algorithms.offpolicy.maddpg_config import MADDPGConfig
from switched_marl.algorithms.presets import default_preset_path, resolve
from switched_marl.catalogue import load_system
from switched_marl.training import Callbacks, Row, train_rows

#: Fields that make the algorithm what it is (MADDPG fixes them), not hyperparameters.
IDENTITY = {"agents", "transitions", "bootstrap"}
TINY = {"actor_hidden": [16, 16], "critic_hidden": [16, 16], "batch_size": 16}


@pytest.fixture
def float64():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def _params(result) -> dict[str, torch.Tensor]:
    return {
        f"{net}/{k}": v for net, sd in result.algorithm.state_dicts().items() for k, v in sd.items()
    }


# ---- R rows are R single runs ----------------------------------------------------------
def test_rows_equal_single_runs(float64, rows_are_single_runs):
    """Each row of a stacked group (one with its own learning rates) is bitwise the run of
    its seed alone (float64): curves, counts and every parameter."""
    rows = [Row(0), Row(1, {"actor_lr": 3e-4, "tau": 0.1}), Row(2)]
    kw = {
        "preset": None,
        "overrides": {**TINY, "frames_per_batch": 10},
        "train_overrides": {"episodes": 2, "eval_every": 1},
    }
    stacked = rows_are_single_runs("MR-v0", "maddpg", rows, kw)
    stats = stacked[0].algorithm.agent_stats()
    assert stats["critic"]["updates"] > 0
    # the critic learns from every step; each step is one region's actor's turn
    assert sum(s["turns"] for k, s in stats.items() if k != "critic") == stats["critic"]["turns"]
    assert stats["critic"]["transitions"] == stats["critic"]["turns"]
    # the rows are different runs
    assert not torch.equal(
        _params(stacked[0])["R1/actor/0.weight"], _params(stacked[2])["R1/actor/0.weight"]
    )


# ---- the losses are TorchRL's ----------------------------------------------------------
class CompositeActor(nn.Module):
    """``mu_{q}(x)``: one tanh MLP per region, each sample through its region's."""

    def __init__(self, core: MADDPG) -> None:
        super().__init__()
        self.core = core
        sizes = [core.obs_dim, *core.config.actor_hidden, core.m]
        self.nets = nn.ModuleList([_mlp(sizes) for _ in range(core.n_actors)])

    def forward(self, observation: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
        c = self.core
        z = (observation - c.obs_loc) / c.obs_scale
        every = torch.stack([c.u_center + c.u_half * torch.tanh(net(z)) for net in self.nets], -2)
        pick = region.reshape(-1, 1, 1).expand(-1, 1, c.m)
        return every.gather(-2, pick).squeeze(-2)


class CentralCritic(nn.Module):
    """``Q(x, e_q, u)`` on the normalised inputs, times the value scale."""

    def __init__(self, core: MADDPG) -> None:
        super().__init__()
        self.core = core
        self.net = _mlp([core.obs_dim + core.n_actors + core.m, *core.config.critic_hidden, 1])

    def forward(
        self, observation: torch.Tensor, region: torch.Tensor, action: torch.Tensor
    ) -> torch.Tensor:
        c = self.core
        onehot = nn.functional.one_hot(region, c.n_actors).to(observation.dtype)
        z = torch.cat(
            [(observation - c.obs_loc) / c.obs_scale, onehot, (action - c.act_loc) / c.act_scale],
            -1,
        )
        return float(c.value_scale[0]) * self.net(z)


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _flat(params: list[torch.Tensor], learners: range) -> list[torch.Tensor]:
    """The tensors of ``learners`` in module order (learner by learner, layer by layer)."""
    return [p[j] for j in learners for p in params]


@torch.no_grad()
def _load_td(td, tensors: list[torch.Tensor]) -> None:
    keys = [k for k in td.keys(True, True) if k[-1] in ("weight", "bias")]
    assert len(keys) == len(tensors)
    for key, value in zip(keys, tensors, strict=True):
        td.get(key).data.copy_(value)


def _batch(core: MADDPG, n: int = 48, gamma: float = 1.0):
    g = torch.Generator().manual_seed(7)
    lo, hi = core.u_low, core.u_high
    obs = torch.randn(n, core.obs_dim, generator=g)
    nxt = torch.randn(n, core.obs_dim, generator=g)
    region = torch.randint(core.n_actors, (n,), generator=g)
    next_region = torch.randint(core.n_actors, (n,), generator=g)
    act = lo + (hi - lo) * torch.rand(n, core.m, generator=g)
    rew = -torch.rand(n, 1, generator=g)
    term = torch.rand(n, 1, generator=g) < 0.25
    mine = {
        "obs": obs,
        "action": act,
        "reward": rew,
        "next_obs": nxt,
        "live": gamma * (~term).to(obs.dtype),
        "region": next_region.reshape(-1, 1).to(obs.dtype),
        "obs_region": region.reshape(-1, 1).to(obs.dtype),
    }
    theirs = TensorDict(
        {
            "observation": obs,
            "region": region,
            "action": act,
            "next": {
                "observation": nxt,
                "region": next_region,
                "reward": rew,
                "done": term,
                "terminated": term,
            },
        },
        batch_size=[n],
    )
    return {k: v[None] for k, v in mine.items()}, theirs


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_losses_equal_torchrl_ddpg_loss(float64, gamma):
    """The critic and actor losses are TorchRL's DDPGLoss with the composite actor and
    the centralised critic as its networks (targets distinct from the online networks,
    samples from every region, the target actor picked by the next state's region)."""
    from torchrl.objectives import DDPGLoss, ValueEstimators

    system = load_system("MR-v0")
    core = MADDPG(system, MADDPGConfig(**TINY, gamma=gamma, value_max=math.inf), seed=0)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in [*core.actor_target, *core.critic_targets[0]]:
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    actor = TensorDictModule(
        CompositeActor(core), in_keys=["observation", "region"], out_keys=["action"]
    )
    value = TensorDictModule(
        CentralCritic(core),
        in_keys=["observation", "region", "action"],
        out_keys=["state_action_value"],
    )
    loss = DDPGLoss(actor, value, delay_actor=True, delay_value=True, loss_function="l2")
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    actors = range(core.n_actors)
    _load_td(loss.actor_network_params, _flat(core.actor, actors))
    _load_td(loss.target_actor_network_params, _flat(core.actor_target, actors))
    _load_td(loss.value_network_params, _flat(core.critics[0], range(1)))
    _load_td(loss.target_value_network_params, _flat(core.critic_targets[0], range(1)))
    mine, theirs = _batch(core, gamma=gamma)
    assert len(set(theirs["region"].tolist())) == core.n_actors > 1
    out = loss(theirs).detach()
    index = torch.zeros(1, dtype=torch.int64)
    y = core.target(index, mine)
    value_loss = float(core.critic_loss(core.critics, index, mine, y)[0])
    actor_loss = float(
        core.actor_loss(core.actor, core.critics[0], index, mine["obs"], mine["obs_region"])[0]
    )
    assert actor_loss == pytest.approx(float(out["loss_actor"]), abs=1e-6, rel=1e-6)
    assert value_loss == pytest.approx(float(out["loss_value"]), abs=1e-6, rel=1e-6)


def test_each_actor_moves_only_with_its_regions_samples():
    """An update changes the actor of a region with samples in the minibatch, and leaves
    the others' parameters as they were (Adam with no gradient yet does not move them)."""
    system = load_system("MR-v0")
    core = MADDPG(system, MADDPGConfig(**TINY), seed=0)
    n = 64
    obs = torch.randn(n, core.obs_dim)
    fields = {
        "obs": obs,
        "action": torch.zeros(n, core.m),
        "reward": -torch.ones(n, 1),
        "next_obs": obs,
        "live": torch.ones(n, 1),
        "region": torch.ones(n, 1),
        "obs_region": torch.ones(n, 1),  # every sample in region 1
    }
    core.replay.extend(torch.zeros(n, dtype=torch.int64), fields)
    before = core.actor[0].clone()
    core.update(None)
    moved = [not torch.equal(core.actor[0][a], before[a]) for a in range(core.n_actors)]
    assert moved == [a == 1 for a in range(core.n_actors)]


# ---- configuration, preset and search space --------------------------------------------
@pytest.mark.parametrize(
    "field, value",
    [("critics", 2), ("bootstrap", "own"), ("transitions", "own_turn"), ("target_noise", 0.2)],
)
def test_fixed_fields_are_refused(field, value):
    with pytest.raises(ValueError, match=f"MADDPG: {field} must be"):
        MADDPGConfig(**{field: value})


def test_registered_with_its_config_class():
    assert registry.get_algorithm("maddpg") is MADDPG
    assert registry.get_config_class("maddpg") is MADDPG.config_class is MADDPGConfig


def test_paper_preset_is_smaddpgs_column_on_ddpgs_knobs():
    """On FO-v0, MR-v0 and a card no preset names, every field DDPG has resolves to
    SMADDPG's value (Table I's SMADDPG column, generic defaults, the deviations), and the
    training config is SMADDPG's (the card's x0)."""
    ddpg_fields = {f.name for f in dataclasses.fields(DDPGConfig)}
    for env_id in ("FO-v0", "MR-v0", "EX1-v0"):
        ours, our_train = resolve(MADDPGConfig, env_id, default_preset_path("maddpg"))
        theirs, their_train = resolve(SMADDPGConfig, env_id, default_preset_path("smaddpg"))
        # agents, transitions and bootstrap make the algorithm what it is (fixed by MADDPG);
        # MADDPG keeps TD3's loss order (its results), DDPG takes DDPGLoss's
        assert (ours.loss_order, theirs.loss_order) == ("critic_first", "joint")
        shared = {f.name for f in dataclasses.fields(ours)} & ddpg_fields - IDENTITY
        shared -= {"loss_order"}
        assert shared >= {"actor_hidden", "critic_hidden", "batch_size", "actor_lr", "noise"}
        assert {n: getattr(ours, n) for n in shared} == {n: getattr(theirs, n) for n in shared}
        assert dataclasses.asdict(our_train) == dataclasses.asdict(their_train), env_id


def test_search_space_is_the_common_one():
    from switched_marl.algorithms.base import TrainConfig
    from switched_marl.tune.space import load_search_space, search_space_path

    space = load_search_space(search_space_path("maddpg"))
    common = load_search_space(search_space_path("maddpg").with_name("common.toml"))
    assert space.names() == common.names()
    space.check_fields(MADDPGConfig, TrainConfig)


# ---- resume ----------------------------------------------------------------------------
class Killed(BaseException):
    """Stands for the process being killed (not caught by the loop)."""


class KillAt(Callbacks):
    def __init__(self, episode: int | None) -> None:
        self.episode = episode

    def on_evaluated(self, slot: int, row: dict) -> None:
        if self.episode is not None and row["episode"] >= self.episode:
            raise Killed


def test_a_killed_group_resumes_bitwise(tmp_path):
    """Rows with their own rates and schedules, batches ending mid-episode: killed after
    a checkpoint, resumed, the same curves, counts and parameters as uninterrupted."""
    rows = [Row(0, {"actor_lr": 1e-4}), Row(1, {"actor_lr": 3e-4})]
    kw = {
        "overrides": {**TINY, "frames_per_batch": 150, "noise_schedule": "linear"},
        "train_overrides": {"episodes": 6, "eval_every": 2},
    }
    plain = train_rows("FO-v0", "maddpg", rows, callbacks=KillAt(None), **kw)
    ckpt = tmp_path / "group.pt"
    with pytest.raises(Killed):
        train_rows("FO-v0", "maddpg", rows, checkpoint=ckpt, callbacks=KillAt(4), **kw)
    assert ckpt.is_file()
    torch.load(ckpt, weights_only=True)
    resumed = train_rows("FO-v0", "maddpg", rows, checkpoint=ckpt, callbacks=KillAt(None), **kw)
    for a, b in zip(plain, resumed, strict=True):
        assert [c["J"] for c in a.curve] == [c["J"] for c in b.curve]
        assert a.algorithm.agent_stats() == b.algorithm.agent_stats()
        pa, pb = _params(a), _params(b)
        for key in pa:
            assert torch.equal(pa[key], pb[key]), key

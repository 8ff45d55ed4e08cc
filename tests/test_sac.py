"""SAC, SMASAC and ISAC on the row-native core: each loss is TorchRL's ``SACLoss`` (v2), R
stacked rows are R single runs (resume: ``tests/test_checkpoint.py``; a NaN row stops alone:
``tests/test_offpolicy.py``)."""

from __future__ import annotations

import dataclasses
import math

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn

from switched_marl.algorithms import registry
from switched_marl.algorithms.offpolicy.sac import ISAC, SAC, SMASAC
from switched_marl.algorithms.offpolicy.sac_config import SACConfig
from switched_marl.catalogue import load_system
from switched_marl.training import Row

TINY = {"actor_hidden": [16, 16], "critic_hidden": [16, 16], "batch_size": 16}


def _params(result) -> dict[str, torch.Tensor]:
    return {
        f"{net}/{k}": v for net, sd in result.algorithm.state_dicts().items() for k, v in sd.items()
    }


# ---- the losses are TorchRL's SACLoss --------------------------------------------------
class Normalise(nn.Module):
    """``(x - loc) / scale``: the core's fixed input map."""

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("loc", loc.clone())
        self.register_buffer("scale", scale.clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.loc) / self.scale


class Critic(nn.Module):
    """``Q(x, u)``: an MLP on the normalised ``[x, u]``, linear output times the scale."""

    def __init__(self, core: SAC) -> None:
        super().__init__()
        self.obs = Normalise(core.obs_loc, core.obs_scale)
        self.act = Normalise(core.act_loc, core.act_scale)
        self.net = _mlp([core.obs_dim + core.m, *core.config.critic_hidden, 1])
        self.scale = float(core.value_scale[0])

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.scale * self.net(torch.cat([self.obs(observation), self.act(action)], -1))


def _mlp(sizes: list[int]) -> nn.Module:
    """TorchRL's MLP (ReLU hidden layers, linear output) of these widths."""
    from torchrl.modules import MLP

    return MLP(
        in_features=sizes[0],
        out_features=sizes[-1],
        num_cells=sizes[1:-1],
        activation_class=nn.ReLU,
    )


def _torchrl_loss(core: SAC, gamma: float):
    """TorchRL's SAC v2 (``SACLoss`` without a value net) on TorchRL's sota actor: a
    TanhNormal on the control box, the scale from ``biased_softplus`` and ``scale_lb``."""
    from torchrl.data import Bounded
    from torchrl.modules import ProbabilisticActor, TanhNormal
    from torchrl.objectives import SACLoss, ValueEstimators

    cfg, system = core.config, core.system
    net = nn.Sequential(
        Normalise(core.obs_loc, core.obs_scale),
        _mlp([core.obs_dim, *cfg.actor_hidden, 2 * core.m]),
        NormalParamExtractor(
            scale_mapping=f"biased_softplus_{cfg.policy_scale_init}",
            scale_lb=cfg.policy_scale_min,
        ),
    )
    low, high = system.u_low.tolist(), system.u_high.tolist()
    spec = Bounded(low=low, high=high, shape=(core.m,))
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
    )
    critic = TensorDictModule(
        Critic(core), in_keys=["observation", "action"], out_keys=["state_action_value"]
    )
    loss = SACLoss(
        actor,
        critic,
        num_qvalue_nets=cfg.critics,
        loss_function="l2",
        delay_actor=False,
        delay_qvalue=True,
        alpha_init=cfg.alpha_init,
        fixed_alpha=cfg.fixed_alpha,
        target_entropy=cfg.target_entropy * core.m,
        action_spec=spec,
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    return loss


@torch.no_grad()
def _load_td(td, params: list[torch.Tensor]) -> None:
    keys = [k for k in td.keys(True, True) if k[-1] in ("weight", "bias")]
    assert len(keys) == len(params)
    for key, p in zip(keys, params, strict=True):
        td.get(key).data.copy_(p if p.shape == td.get(key).shape else p[0])


def _stack(critics: list[list[torch.Tensor]]) -> list[torch.Tensor]:
    return [torch.cat([c[k] for c in critics]) for k in range(len(critics[0]))]


def _batch(core: SAC, gamma: float, n: int = 32):
    """A minibatch drawn from the core's own replay, filled with random transitions (a
    quarter terminal), in the core's layout and in TorchRL's."""
    g = torch.Generator().manual_seed(7)
    lo, hi = torch.as_tensor(core.system.u_low), torch.as_tensor(core.system.u_high)
    terminal = torch.rand(4 * n, 1, generator=g) < 0.25
    fields = {
        "obs": 2 * torch.randn(4 * n, core.obs_dim, generator=g),
        "action": lo + (hi - lo) * torch.rand(4 * n, core.m, generator=g),
        "reward": -torch.rand(4 * n, 1, generator=g),
        "next_obs": 2 * torch.randn(4 * n, core.obs_dim, generator=g),
        "live": gamma * (~terminal).double(),
        "region": torch.zeros(4 * n, 1),
    }
    core.replay.extend(torch.zeros(4 * n, dtype=torch.int64), fields)
    mine = core.replay.sample(torch.zeros(1, dtype=torch.int64), n, [g])
    done = mine["live"][0] == 0
    nxt = {"observation": mine["next_obs"][0], "reward": mine["reward"][0]}
    theirs = TensorDict(
        {
            "observation": mine["obs"][0],
            "action": mine["action"][0],
            "next": {**nxt, "done": done, "terminated": done},
        },
        batch_size=[n],
    )
    return mine, theirs


@pytest.mark.parametrize(
    ("gamma", "extra"),
    [
        (1.0, {}),
        (0.9, {"alpha_init": 0.3}),
        (1.0, {"fixed_alpha": True, "alpha_init": 2.0, "critics": 1}),
    ],
)
def test_losses_equal_torchrl_sac_loss(float64, gamma, extra):
    """On the same batch, parameters (targets distinct from the critics) and
    reparameterisation draws, the actor, critic and temperature losses are TorchRL's
    ``SACLoss`` (v2), to 1e-6."""
    system = load_system("MR-v0")
    config = SACConfig(**TINY, gamma=gamma, value_max=math.inf, **extra)
    core = SAC(system, config, seed=0)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():  # targets apart from the online critics, a wider policy
        for p in (p for c in core.critic_targets for p in c):
            p.add_(0.05 * torch.randn(p.shape, generator=g))
        core.actor[-1].add_(0.5 * torch.randn(core.actor[-1].shape, generator=g))
    loss = _torchrl_loss(core, gamma)
    _load_td(loss.actor_network_params, core.actor)
    _load_td(loss.qvalue_network_params, _stack(core.critics))
    _load_td(loss.target_qvalue_network_params, _stack(core.critic_targets))
    assert float(loss.log_alpha.detach()) == pytest.approx(float(core.log_alpha[0, 0]), abs=1e-12)
    mine, theirs = _batch(core, gamma)
    torch.manual_seed(11)  # TorchRL draws from the global generator: target, then actor
    out = loss(theirs)
    core.generators[0].manual_seed(11)  # the core from the row's, in the same order
    index = torch.zeros(1, dtype=torch.int64)
    ours = core.losses(index, mine, core.actor, core.critics, core.log_alpha)
    for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
        assert float(ours[key][0]) == pytest.approx(float(out[key]), abs=1e-6, rel=1e-6), key
    # log alpha = 0 at the default alpha_init = 1, which zeroes the temperature loss
    assert (float(out["loss_alpha"]) != 0.0) == ("alpha_init" in extra)


def test_the_temperature_moves_towards_the_target_entropy():
    """One update lowers ``alpha`` when the policy's entropy is above the target and keeps
    it with ``fixed_alpha``; evaluation acts with the squashed mean."""
    system = load_system("FO-v0")
    for fixed in (False, True):
        # a very low target: the initial policy's entropy is above it
        core = SAC(system, SACConfig(**TINY, target_entropy=-50.0, fixed_alpha=fixed))
        obs = _batch(core, 1.0)[0]["obs"][0]  # fills the replay
        core.update(None)
        alpha = core.alpha_row(0)[0]
        assert alpha == 1.0 if fixed else alpha < 1.0
    loc, _ = core.policy(core.actor, obs[None])
    mean = core.u_center + core.u_half * torch.tanh(loc[0])
    assert torch.equal(core.act(obs, torch.zeros(len(obs), dtype=torch.int64)), mean)


@pytest.mark.parametrize("field", ["noise", "target_noise", "policy_delay", "alpha_init"])
def test_fields_sac_fixes_or_bounds_are_refused(field):
    value = {"noise": 0.1, "target_noise": 0.2, "policy_delay": 2, "alpha_init": 0.0}[field]
    with pytest.raises(ValueError, match=field):
        SACConfig(**{field: value})


def test_registered_with_their_config_classes():
    for name, cls in {"sac": SAC, "smasac": SMASAC, "isac": ISAC}.items():
        assert registry.get_algorithm(name) is cls
        assert registry.get_config_class(name) is cls.config_class


# ---- R rows are R single runs ----------------------------------------------------------
@pytest.mark.parametrize("algo", ["sac", "smasac", "isac"])
def test_rows_equal_single_runs(float64, rows_are_single_runs, algo):
    """Each row of a stacked group (one with its own temperature and rates) is bitwise the
    run of its seed alone (float64): curves, counts and every parameter."""
    rows = [Row(0), Row(1, {"alpha_init": 0.2, "alpha_lr": 1e-3, "actor_lr": 3e-4}), Row(2)]
    kw = {
        "preset": None,
        "overrides": {**TINY, "frames_per_batch": 10},
        "train_overrides": {"episodes": 2, "eval_every": 1},
    }
    stacked = rows_are_single_runs("MR-v0", algo, rows, kw)
    core = stacked[0].algorithm.core
    assert int(core.counts["updates"].sum()) > 0
    assert core.alpha_row(0) != core.alpha_row(1)
    key = "all/actor/0.weight" if algo == "sac" else "R1/actor/0.weight"
    assert not torch.equal(_params(stacked[0])[key], _params(stacked[2])[key])


def test_config_fields_are_documented():
    doc = SACConfig.__doc__ or ""
    own = {f.name for f in dataclasses.fields(SACConfig)} - {
        f.name for f in dataclasses.fields(SACConfig.__mro__[1])
    }
    for name in own:
        assert f"{name}:" in doc, name


# ---- presets and search spaces ----------------------------------------------------------
@pytest.mark.parametrize("algo", ["sac", "smasac", "isac"])
def test_catalogue_preset_is_sacs_paper_configuration_for_every_card(algo):
    """One configuration for every card: SAC v2's nets, batch and learning rates, its
    temperature defaults, and the project-wide deviations (the dataclass defaults)."""
    from switched_marl.algorithms.presets import resolve
    from switched_marl.bench.protocol import preset_track
    from switched_marl.catalogue import data_dir, env_ids

    path = data_dir("algorithms") / "catalogue" / f"{algo}.toml"
    data = tomllib.loads(path.read_text())
    assert data["track"] == "catalogue" and "envs" not in data
    assert preset_track(path)[0] == "catalogue"
    cls = registry.get_config_class(algo)
    configs = {env: resolve(cls, env, path)[0] for env in env_ids()}
    first = configs["FO-v0"]
    assert all(c == first for c in configs.values())
    assert (first.actor_hidden, first.critic_hidden) == ((256, 256), (256, 256))
    assert (first.batch_size, first.actor_lr, first.critic_lr, first.alpha_lr) == (
        256,
        3e-4,
        3e-4,
        3e-4,
    )
    assert (first.tau, first.gamma, first.updates_per_step) == (0.05, 1.0, 1.0)


@pytest.mark.parametrize("algo", ["sac", "smasac", "isac"])
def test_search_space_is_the_common_one_without_the_noise(algo):
    from switched_marl.algorithms.base import TrainConfig
    from switched_marl.tune.space import load_search_space, search_space_path

    space = load_search_space(search_space_path(algo))
    common = load_search_space(search_space_path(algo).with_name("common.toml"))
    own = {"alpha_init"} | ({"bootstrap"} if algo == "smasac" else set())
    assert set(space.names()) == set(common.names()) - {"noise", "noise_schedule"} | own
    space.check_fields(registry.get_config_class(algo), TrainConfig)


def test_a_space_cannot_drop_what_it_does_not_extend(tmp_path):
    from switched_marl.tune.space import SearchSpaceError, load_search_space

    bad = tmp_path / "bad.toml"
    bad.write_text('extends = "common"\ndrop = ["alpha_init"]\n')
    with pytest.raises(SearchSpaceError, match="drop = 'alpha_init'"):
        load_search_space(bad)

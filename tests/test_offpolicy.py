"""The row-native actor-critic core: R stacked rows are R single runs, its losses are
TorchRL's ``DDPGLoss`` and ``TD3Loss``, its Adam is torch's."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from switched_marl.algorithms.offpolicy import ActorCriticConfig, RowActorCritic, TD3Config
from switched_marl.catalogue import load_system
from switched_marl.training import train, train_lockstep, train_rows
from switched_marl.training.api import Row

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


@pytest.mark.parametrize("algo", ["td3", "smatd3", "itd3"])
def test_rows_equal_single_runs(float64, algo):
    """Each row of a stacked group is bitwise the run of its seed alone (float64):
    curves, counts and every parameter."""
    kw = {
        "preset": None,
        "overrides": {**TINY, "frames_per_batch": 10},
        "train_overrides": {"episodes": 2, "eval_every": 1},
    }
    rows = train_lockstep("MR-v0", algo, seeds=[0, 1, 2], **kw)
    for seed, stacked in zip([0, 1, 2], rows, strict=True):
        alone = train("MR-v0", algo, seed=seed, logger=None, **kw)
        assert [c["J"] for c in stacked.curve] == [c["J"] for c in alone.curve]
        assert stacked.algorithm.agent_stats() == alone.algorithm.agent_stats()
        a, b = _params(stacked), _params(alone)
        assert a.keys() == b.keys()
        for key in a:
            assert torch.equal(a[key], b[key]), key
    # the rows are different runs
    key = "all/actor/0.weight" if algo == "td3" else "R1/actor/0.weight"
    assert not torch.equal(_params(rows[0])[key], _params(rows[1])[key])


def test_rows_with_own_hyperparameters_equal_single_runs(float64):
    """Rows differing in per-row fields (learning rates, tau, noise and its schedule)
    each equal the single run with those values."""
    base = {**TINY, "frames_per_batch": 10}
    own = [
        {"actor_lr": 1e-3, "tau": 0.1},
        {"critic_lr": 1e-3, "noise": 0.2, "noise_schedule": "linear"},
    ]
    kw = {"preset": None, "train_overrides": {"episodes": 2, "eval_every": 0}}
    rows = train_rows("FO-v0", "smatd3", [Row(0, o) for o in own], overrides=base, **kw)
    for extra, stacked in zip(own, rows, strict=True):
        alone = train("FO-v0", "smatd3", seed=0, overrides={**base, **extra}, logger=None, **kw)
        for key, value in _params(alone).items():
            assert torch.equal(_params(stacked)[key], value), (extra, key)


def test_rows_must_share_other_fields():
    with pytest.raises(ValueError, match="batch_size"):
        train_rows(
            "FO-v0",
            "td3",
            [Row(0, {"batch_size": 16}), Row(1, {"batch_size": 32})],
            preset=None,
            train_overrides={"episodes": 1},
        )


# ---- the losses are TorchRL's ----------------------------------------------------------
def _torchrl_networks(core: RowActorCritic, critic: int = 0):
    """TorchRL actor and critic modules (the DDPG networks) holding the core's learner 0."""
    from torchrl_reference import torchrl_networks

    return torchrl_networks(core, critic)


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


@torch.no_grad()
def _load(module: nn.Module, params: list[torch.Tensor], j: int = 0) -> None:
    for k, linear in enumerate(_linears(module)):
        linear.weight.copy_(params[2 * k][j])
        linear.bias.copy_(params[2 * k + 1][j])


def _linear_keys(td) -> list:
    return [k for k in td.keys(True, True) if k[-1] in ("weight", "bias")]


@torch.no_grad()
def _load_td(td, params: list[torch.Tensor], lead: tuple = ()) -> None:
    keys = _linear_keys(td)
    assert len(keys) == len(params)
    for key, p in zip(keys, params, strict=True):
        td.get(key).data.copy_(p[0] if not lead else p)


def _batch(core: RowActorCritic, n: int = 32, gamma: float = 1.0):
    g = torch.Generator().manual_seed(7)
    system = core.system
    lo, hi = torch.as_tensor(system.u_low), torch.as_tensor(system.u_high)
    obs = torch.randn(n, core.obs_dim, generator=g)
    nxt = torch.randn(n, core.obs_dim, generator=g)
    act = lo + (hi - lo) * torch.rand(n, core.m, generator=g)
    rew = -torch.rand(n, 1, generator=g)
    term = torch.rand(n, 1, generator=g) < 0.25
    mine = {
        "obs": obs[None],
        "action": act[None].to(obs.dtype),
        "reward": rew[None],
        "next_obs": nxt[None],
        "live": (gamma * (~term).to(obs.dtype))[None],
        "region": torch.zeros(1, n, 1),
    }
    theirs = TensorDict(
        {
            "observation": obs,
            "action": act.to(obs.dtype),
            "next": {"observation": nxt, "reward": rew, "done": term, "terminated": term},
        },
        batch_size=[n],
    )
    return mine, theirs


def _perturb_targets(core: RowActorCritic) -> None:
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in [*core.actor_target, *(p for c in core.critic_targets for p in c)]:
            p.add_(0.05 * torch.randn(p.shape, generator=g))


def _mine(core: RowActorCritic, batch) -> tuple[float, float]:
    index = torch.zeros(1, dtype=torch.int64)
    y = core.target(index, batch)
    value = core.critic_loss(core.critics, index, batch, y)
    actor = core.actor_loss(core.actor, core.critics[0], index, batch["obs"])
    return float(actor[0]), float(value[0])


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_ddpg_loss_equals_torchrl(float64, gamma):
    """With TD3's tricks off, the core's losses are TorchRL's DDPGLoss on the same batch
    and parameters (targets distinct from the online networks)."""
    from torchrl.objectives import DDPGLoss, ValueEstimators

    system = load_system("FO-v0")
    config = ActorCriticConfig(**TINY, gamma=gamma, value_max=math.inf)
    core = RowActorCritic(system, config, seed=0)
    _perturb_targets(core)
    actor, value = _torchrl_networks(core)
    loss = DDPGLoss(actor, value, delay_actor=True, delay_value=True, loss_function="l2")
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    _load_td(loss.target_actor_network_params, core.actor_target)
    _load_td(loss.target_value_network_params, core.critic_targets[0])
    mine, theirs = _batch(core, gamma=gamma)
    out = loss(theirs)
    actor_loss, value_loss = _mine(core, mine)
    assert actor_loss == pytest.approx(float(out["loss_actor"]), abs=1e-6, rel=1e-6)
    assert value_loss == pytest.approx(float(out["loss_value"]), abs=1e-6, rel=1e-6)


@pytest.mark.parametrize("smoothing", [0.0, 0.2])
def test_td3_loss_equals_torchrl(float64, smoothing):
    """TD3's losses are TorchRL's TD3Loss (twin critics, clipped target smoothing with
    the same draws, the first critic in the actor loss) on the same batch and parameters."""
    from torchrl.data import Bounded
    from torchrl.objectives import TD3Loss, ValueEstimators

    system = load_system("FO-v0")
    config = TD3Config(**TINY, target_noise=smoothing, value_max=math.inf)
    core = RowActorCritic(system, config, seed=0)
    _perturb_targets(core)
    actor, value = _torchrl_networks(core)
    half = float(core.u_half[0])
    spec = Bounded(low=system.u_low.tolist(), high=system.u_high.tolist(), shape=(core.m,))
    loss = TD3Loss(
        actor,
        value,
        action_spec=spec,
        num_qvalue_nets=2,
        policy_noise=smoothing * half,
        noise_clip=config.target_noise_clip * half,
        delay_actor=True,
        delay_qvalue=True,
        loss_function="l2",
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=1.0)
    _load_td(loss.actor_network_params, core.actor)
    _load_td(loss.target_actor_network_params, core.actor_target)
    stacked = [torch.cat([c[k] for c in core.critics]) for k in range(len(core.critics[0]))]
    _load_td(loss.qvalue_network_params, stacked, lead=(2,))
    targets = [
        torch.cat([c[k] for c in core.critic_targets]) for k in range(len(core.critic_targets[0]))
    ]
    _load_td(loss.target_qvalue_network_params, targets, lead=(2,))
    mine, theirs = _batch(core)
    torch.manual_seed(11)  # TorchRL's smoothing draw, from the global generator
    out = loss(theirs)
    core.generators[0].manual_seed(11)  # the core's, from the row's generator
    actor_loss, value_loss = _mine(core, mine)
    assert actor_loss == pytest.approx(float(out["loss_actor"]), abs=1e-6, rel=1e-6)
    assert value_loss == pytest.approx(float(out["loss_qvalue"]), abs=1e-6, rel=1e-6)


def test_row_adam_equals_torch_adam(float64):
    """RowAdam over stacked learners with their own learning rates is torch's (fused)
    Adam per learner, bitwise."""
    from switched_marl.algorithms.offpolicy.stacked import RowAdam

    g = torch.Generator().manual_seed(0)
    params = [torch.randn(3, 4, 5, generator=g), torch.randn(3, 4, generator=g)]
    lrs = torch.tensor([1e-3, 3e-3, 1e-2], dtype=torch.float64)
    refs = [[p[j].clone().requires_grad_() for p in params] for j in range(3)]
    opts = [torch.optim.Adam(r, lr=float(lr), fused=True) for r, lr in zip(refs, lrs, strict=True)]
    adam = RowAdam(params)
    for step in range(5):
        grads = [torch.randn(p.shape, generator=g) for p in params]
        index = None if step % 2 == 0 else torch.tensor([0, 2])
        adam.step(grads if index is None else [gr[index] for gr in grads], lrs, index)
        for j in range(3) if index is None else index.tolist():
            for r, gr in zip(refs[j], grads, strict=True):
                r.grad = gr[j].clone()
            opts[j].step()
    for j in range(3):
        for p, r in zip(params, refs[j], strict=True):
            assert torch.equal(p[j], r.detach())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_row_adam_steps_whole_tensors_as_each_learner_alone(dtype):
    """At one rate and one step count RowAdam steps the tensors whose rows fill whole
    vector registers in one call over every learner; each learner's numbers are still
    bitwise its own fused torch Adam's, also once a subset's steps part the counts."""
    from switched_marl.algorithms.offpolicy.stacked import RowAdam

    g = torch.Generator().manual_seed(0)
    shapes = [(4, 8, 16), (4, 8), (4, 1, 64), (4, 1), (4, 3, 7)]
    params = [torch.randn(s, generator=g, dtype=dtype) for s in shapes]
    lrs = torch.full((4,), 1e-3, dtype=torch.float64)
    refs = [[p[j].clone().requires_grad_() for p in params] for j in range(4)]
    opts = [torch.optim.Adam(r, lr=1e-3, fused=True) for r in refs]
    adam = RowAdam(params)
    assert adam._whole(None, 1) == [0, 2]  # the path this test is about
    for step in range(6):
        grads = [torch.randn(p.shape, generator=g, dtype=dtype) for p in params]
        index = torch.tensor([1, 3]) if step == 2 else None
        adam.step(grads if index is None else [gr[index] for gr in grads], lrs, index)
        for j in range(4) if index is None else index.tolist():
            for r, gr in zip(refs[j], grads, strict=True):
                r.grad = gr[j].clone()
            opts[j].step()
    assert adam._whole(None, 1) == []  # the subset's step parted the counts
    for j in range(4):
        for p, r in zip(params, refs[j], strict=True):
            assert torch.equal(p[j], r.detach())


def test_row_adam_takes_autograd_gradients_of_the_stacked_mlp(float64):
    """The gradients the core passes to RowAdam come from autograd through ``baddbmm``,
    so a weight's gradient is transposed in memory; each learner's step must still be
    torch's Adam on that gradient (the fused kernel alone would read it in the weight's
    layout and update the hidden weights with scrambled gradients)."""
    from switched_marl.algorithms.offpolicy.stacked import RowAdam, init_mlp, mlp_forward

    g = torch.Generator().manual_seed(0)
    params = init_mlp([3, 8, 6, 1], [g], 2)
    refs = [[p[j].clone().requires_grad_() for p in params] for j in range(2)]
    opts = [torch.optim.Adam(r, lr=1e-3) for r in refs]
    adam = RowAdam(params)
    lrs = torch.tensor([1e-3, 1e-3], dtype=torch.float64)
    for _ in range(3):
        x = torch.randn(2, 16, 3, generator=g)
        leaves = [p.detach().requires_grad_() for p in params]
        grads = torch.autograd.grad(mlp_forward(leaves, x).pow(2).mean(), leaves)
        assert not grads[0].is_contiguous()  # the layout this test is about
        adam.step(list(grads), lrs, None)
        for j in range(2):
            for r, gr in zip(refs[j], grads, strict=True):
                r.grad = gr[j].contiguous()
            opts[j].step()
    for j in range(2):
        for p, r in zip(params, refs[j], strict=True):
            torch.testing.assert_close(p[j], r.detach(), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_nan_loss_stops_only_its_row(algo):
    """A row whose loss is not finite stops as ``nan_loss``; the other rows train on."""
    rows = train_rows(
        "FO-v0",
        algo,
        [Row(0, {"critic_lr": 1e-4}), Row(1, {"critic_lr": 1e30})],
        preset=None,
        overrides={**TINY, "frames_per_batch": 10},
        train_overrides={"episodes": 3, "eval_every": 0},
    )
    assert rows[0].summary["status"] == "completed"
    assert rows[1].summary["status"] == "nan_loss"
    assert "non-finite" in rows[1].summary["message"]


def test_td3_delays_the_actor_and_smooths_inside_the_box():
    """policy_delay: the actor moves on every second critic update only; the smoothed
    target action never leaves the control box."""
    system = load_system("FO-v0")
    core = RowActorCritic(system, TD3Config(**TINY, target_noise=5.0, target_noise_clip=5.0))
    n = 64
    obs = torch.randn(n, core.obs_dim)
    fields = {
        "obs": obs,
        "action": torch.zeros(n, core.m),
        "reward": -torch.ones(n, 1),
        "next_obs": obs,
        "live": torch.ones(n, 1),
        "region": torch.zeros(n, 1),
    }
    core.replay.extend(torch.zeros(n, dtype=torch.int64), fields)
    before = core.actor[0].clone()
    core.update(None)
    assert torch.equal(core.actor[0], before)  # first update: critics only
    core.update(None)
    assert not torch.equal(core.actor[0], before)
    seen = []
    forward = core.critic_forward

    def spy(params, scale, o, a):
        seen.append(a)
        return forward(params, scale, o, a)

    core.critic_forward = spy
    batch = {k: v[None] for k, v in fields.items()}
    core.target(torch.zeros(1, dtype=torch.int64), batch)
    action = torch.cat(seen)
    assert bool((action >= core.u_low).all() and (action <= core.u_high).all())
    # the noise (std 5 half-ranges) pushes most target actions onto the box's faces
    on_face = (action == core.u_low) | (action == core.u_high)
    assert float(on_face.double().mean()) > 0.5

"""The DDPG family as configurations of the row-native core: one update is TorchRL's
``DDPGLoss`` followed by Adam and the soft update (both losses from the pre-step
parameters), R stacked rows are R single runs (OU exploration and n-step transitions
included), a killed group resumes bitwise, and ``train()`` runs a model-based algorithm."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from training_helpers import KillAt, Killed
from training_helpers import params as run_params

from switched_marl.algorithms.base import is_row_native
from switched_marl.algorithms.ddpg import DDPG, IDDPG, SMADDPG, DDPGConfig
from switched_marl.algorithms.offpolicy import RowActorCritic, TD3Config
from switched_marl.algorithms.offpolicy.maddpg_config import MADDPGConfig
from switched_marl.catalogue import load_system
from switched_marl.training import Row, train, train_lockstep, train_rows

TINY = {"actor_hidden": [16, 16], "critic_hidden": [16, 16], "batch_size": 16}


def test_the_family_is_the_row_native_core():
    for cls in (DDPG, SMADDPG, IDDPG):
        assert issubclass(cls, RowActorCritic) and is_row_native(cls)
        config = cls.config_class()
        assert (config.critics, config.policy_delay, config.target_noise) == (1, 1, 0.0)
        assert config.loss_order == "joint"
    assert TD3Config().loss_order == "critic_first"  # TD3 keeps its order
    for field, value in (("exploration", "ou"), ("n_steps", 3), ("loss_order", "joint")):
        with pytest.raises(ValueError, match=f"MADDPG: {field}"):
            MADDPGConfig(**{field: value})
    with pytest.raises(ValueError, match="loss_order"):
        DDPGConfig(loss_order="actor_first")


# ---- one update is TorchRL's DDPG ---------------------------------------------------------
def _filled_core(loss_order: str) -> RowActorCritic:
    system = load_system("FO-v0")
    config = DDPGConfig(**TINY, value_max=math.inf, tau=0.1, loss_order=loss_order)
    core = DDPG(system, config, seed=0)
    g = torch.Generator().manual_seed(5)
    n = 40
    obs, nxt = torch.randn(n, core.obs_dim, generator=g), torch.randn(n, core.obs_dim, generator=g)
    fields = {
        "obs": obs,
        "action": 10 * (2 * torch.rand(n, core.m, generator=g) - 1),
        "reward": -torch.rand(n, 1, generator=g),
        "next_obs": nxt,
        "live": (torch.rand(n, 1, generator=g) > 0.25).to(obs.dtype),
        "region": torch.zeros(n, 1),
    }
    core.replay.extend(torch.zeros(n, dtype=torch.int64), fields)
    with torch.no_grad():  # targets distinct from the online networks
        for p in [*core.actor_target, *core.critic_targets[0]]:
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return core


def _torchrl_update(core: RowActorCritic) -> dict[str, list[torch.Tensor]]:
    """The sota ``ddpg.py`` update on the minibatch the core draws next: ``DDPGLoss`` once,
    each loss's backward, an Adam step of each network, then ``SoftUpdate``."""
    from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators
    from torchrl_reference import torchrl_networks

    actor, value = torchrl_networks(core)
    loss = DDPGLoss(actor, value, delay_actor=True, delay_value=True, loss_function="l2")
    loss.make_value_estimator(ValueEstimators.TD0, gamma=1.0)
    updater = SoftUpdate(loss, tau=core.config.tau)  # before the targets are set
    for td, params in (
        (loss.target_actor_network_params, core.actor_target),
        (loss.target_value_network_params, core.critic_targets[0]),
    ):
        keys = [k for k in td.keys(True, True) if k[-1] in ("weight", "bias")]
        for key, p in zip(keys, params, strict=True):
            td.get(key).data.copy_(p[0])
    pick = torch.Generator().set_state(core.generators[0].get_state())
    rows = core.replay.data[0, torch.randint(int(core.replay.size[0]), (16,), generator=pick)]
    b = {k: rows[:, sl] for k, sl in core.replay.slices.items()}
    done = b["live"] == 0
    batch = TensorDict(
        {
            "observation": b["obs"],
            "action": b["action"],
            "next": {"observation": b["next_obs"], "reward": b["reward"], "done": done},
        },
        batch_size=[16],
    )
    batch["next", "terminated"] = done
    opt_actor = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-4, fused=True)
    opt_value = torch.optim.Adam(loss.value_network_params.values(True, True), lr=2e-4, fused=True)
    out = loss(batch)
    out["loss_value"].backward()
    out["loss_actor"].backward()
    opt_value.step()
    opt_actor.step()
    updater.step()

    def linear(td) -> list[torch.Tensor]:
        return [td.get(k).data for k in td.keys(True, True) if k[-1] in ("weight", "bias")]

    return {
        "actor": linear(loss.actor_network_params),
        "critic": linear(loss.value_network_params),
        "actor_target": linear(loss.target_actor_network_params),
        "critic_target": linear(loss.target_value_network_params),
    }


def test_one_ddpg_update_is_torchrl_ddpgloss_adam_and_soft_update(float64):
    """DDPG's update (``loss_order = "joint"``) is TorchRL's: both losses from the same
    pre-step parameters; TD3's order (the actor on the stepped critic) is another update."""
    core = _filled_core("joint")
    theirs = _torchrl_update(core)
    core.update(None)
    mine = {
        "actor": core.actor,
        "critic": core.critics[0],
        "actor_target": core.actor_target,
        "critic_target": core.critic_targets[0],
    }
    for name, params in mine.items():
        for p, q in zip(params, theirs[name], strict=True):
            torch.testing.assert_close(p[0], q, rtol=1e-10, atol=1e-12, msg=name)
    other = _filled_core("critic_first")
    other.update(None)
    torch.testing.assert_close(other.critics[0][0], core.critics[0][0], rtol=0, atol=0)
    assert not torch.allclose(other.actor[0], core.actor[0], rtol=1e-10, atol=1e-12)


# ---- OU noise is TorchRL's process --------------------------------------------------------
def test_ou_noise_is_torchrls_process(float64):
    """Step for step (same draws, restarts where an episode starts) the OU values are
    those of TorchRL's ``OrnsteinUhlenbeckProcessModule`` process."""
    from torchrl.modules.tensordict_module.exploration import _OrnsteinUhlenbeckProcess

    from switched_marl.algorithms.offpolicy.exploration import OUNoise

    sigma, theta, dt, copies = 0.7, 0.15, 0.01, 3
    mine = OUNoise(torch.full((1, 1), sigma), theta, dt, n_agents=1)
    theirs = _OrnsteinUhlenbeckProcess(theta=theta, sigma=sigma, dt=dt)
    td = TensorDict({"action": torch.zeros(copies, 1)}, batch_size=[copies])
    gen = torch.Generator()
    for k in range(12):
        start = torch.tensor([k == 0, k in (0, 5), k in (0, 9)])
        td.set("action", torch.zeros(copies, 1))
        td.set("is_init", start.reshape(copies, 1))
        torch.manual_seed(100 + k)
        td = theirs.add_sample(td)
        gen.manual_seed(100 + k)
        noise = mine.step(0, gen, torch.zeros(copies, dtype=torch.int64), start, torch.float64)
        torch.testing.assert_close(noise, td["action"], rtol=1e-12, atol=1e-12)


# ---- rows are single runs; resume ---------------------------------------------------------
@pytest.mark.parametrize(
    ("algo", "extra"),
    [
        ("ddpg", {"n_steps": 3, "exploration": "ou"}),
        ("smaddpg", {"exploration": "ou", "noise": 0.1}),
        pytest.param("iddpg", {}, marks=pytest.mark.slow),
        pytest.param("smaddpg", {"bootstrap": "next_region"}, marks=pytest.mark.slow),
    ],
)
def test_rows_equal_single_runs(float64, algo, extra):
    """Each row of a stacked group is bitwise the run of its seed alone (float64)."""
    kw = {
        "preset": None,
        "overrides": {**TINY, "frames_per_batch": 30, **extra},
        "train_overrides": {"episodes": 2, "eval_every": 1, "num_envs": 2},
    }
    rows = train_lockstep("MR-v0", algo, seeds=[0, 1], **kw)
    for seed, stacked in zip([0, 1], rows, strict=True):
        alone = train("MR-v0", algo, seed=seed, logger=None, **kw)
        assert [c["J"] for c in stacked.curve] == [c["J"] for c in alone.curve]
        assert stacked.algorithm.agent_stats() == alone.algorithm.agent_stats()
        a, b = run_params(stacked), run_params(alone)
        assert a.keys() == b.keys()
        for key in a:
            assert torch.equal(a[key], b[key]), key


@pytest.mark.parametrize(
    ("algo", "extra"),
    [("smaddpg", {"exploration": "ou", "n_steps": 4}), ("iddpg", {"noise_schedule": "linear"})],
)
def test_a_killed_group_resumes_bitwise(tmp_path, algo, extra):
    """Killed after a checkpoint (batches ending mid-episode: open own turns, n-step
    windows and OU processes carried over), resumed: the uninterrupted run, bitwise."""
    rows = [Row(0, {"actor_lr": 1e-4}), Row(1, {"actor_lr": 3e-4})]
    kw = {
        "overrides": {**TINY, "frames_per_batch": 150, **extra},
        "train_overrides": {"episodes": 6, "eval_every": 2},
    }
    plain = train_rows("FO-v0", algo, rows, callbacks=KillAt(None), **kw)
    ckpt = tmp_path / "group.pt"
    with pytest.raises(Killed):
        train_rows("FO-v0", algo, rows, checkpoint=ckpt, callbacks=KillAt(4), **kw)
    assert ckpt.is_file()
    torch.load(ckpt, weights_only=True)
    resumed = train_rows("FO-v0", algo, rows, checkpoint=ckpt, callbacks=KillAt(None), **kw)
    for a, b in zip(plain, resumed, strict=True):
        assert [c["J"] for c in a.curve] == [c["J"] for c in b.curve]
        assert a.algorithm.agent_stats() == b.algorithm.agent_stats()
        pa, pb = run_params(a), run_params(b)
        for key in pa:
            assert torch.equal(pa[key], pb[key]), key


def test_rows_need_a_row_native_algorithm():
    with pytest.raises(ValueError, match="not row-native"):
        train_lockstep("FO-v0", "zero", seeds=[0, 1])


# ---- train() runs a model-based algorithm -----------------------------------------------
def test_train_runs_a_model_based_algorithm(tmp_path):
    """``train`` of a model-based reference runs its one evaluation episode (no training)."""
    system = load_system("FO-v0")
    result = train("FO-v0", "zero", seed=0, out=tmp_path / "zero")
    assert result.summary["kind"] == "model-based"
    assert result.summary["episodes"] == 0 and result.summary["status"] == "completed"
    assert result.summary["final"]["J"] == system.zero_control_cost()
    assert len(result.curve) == 1 and (tmp_path / "zero" / "summary.json").is_file()
